//! The training environment in the daemon's world: the world of `sonicd --sim` ([`SimWorld`])
//! stepped through the daemon's own cores ([`Stack`]), with a learner's action where the decision
//! node's planner would be. Each part of that world is a switch of [`StackConfig`]: the robot's
//! dynamics (speed and acceleration limits and the smoothing at the control rate), perception in
//! the loop (the simulated RPLIDAR through detector, tracker, predictor and DtACI) and the
//! supervisor's person-too-close stop. The reward, the intrusion cost and the metrics stay on the
//! truth: the cost is that of [`GroundTruthPerception`], as in [`sonic_sim::sonic_env::SonicEnv`].

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};
use sonic_ipc as ipc;
use sonic_models::config::ConfigError;
use sonic_models::cost::CostConfig;
use sonic_models::observation::{HUMAN_POSITION_FEATURES, Observation};
use sonic_sim::lidar::LidarConfig;
use sonic_sim::sonic_env::{EnvError, EnvStep, GroundTruthPerception, SonicEnvConfig, dtaci_seed};
use sonic_sim::world::World;

use crate::config::{Config, RobotConfig};
use crate::nodes::{Observed, Planner};
use crate::stack::{Perception, SimWorld, Stack};

/// Which parts of the daemon's world a training run learns in (`[stack]` of a training config).
/// With every switch off the run learns in [`sonic_sim::sonic_env::SonicEnv`]: the paper's exact
/// states and a robot that changes velocity at once.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StackConfig {
    /// The robot's dynamics of `robot`: its speed limit, its acceleration limit and the
    /// smoothing at the control rate, as the actuation node applies them (off: the action is
    /// the velocity of the whole step).
    pub dynamics: bool,
    /// Observations from the simulated RPLIDAR through the detector, the tracker, the predictor
    /// and DtACI, as the decision node gets them (off: the people in sensor range as they are).
    pub perception: bool,
    /// The supervisor's stop while a tracked person is within the robot's radius plus
    /// `robot.person_margin_m` (of the motion `robot.person_stop` says).
    pub person_stop: bool,
    /// The robot, as `[robot]` of `config/sonicd.toml` (whose values are the defaults).
    pub robot: RobotConfig,
}

impl Default for StackConfig {
    fn default() -> Self {
        Self {
            dynamics: false,
            perception: false,
            person_stop: false,
            robot: Config::default_robot(),
        }
    }
}

impl StackConfig {
    /// Whether any part of the daemon's world is on (else the run learns in `SonicEnv`).
    pub fn any(&self) -> bool {
        self.dynamics || self.perception || self.person_stop
    }

    /// The daemon config the cores are built from: the embedded defaults with this `robot`.
    fn daemon_config(&self) -> Result<Config, ConfigError> {
        let mut cfg = Config::embedded()?;
        cfg.robot = self.robot.clone();
        cfg.validate()?;
        Ok(cfg)
    }
}

/// The world of `sonicd --sim` through the daemon's cores, a learner deciding: `reset`, then
/// `step` until `done`. Each episode starts on fresh cores, so that an episode depends on its
/// seed and its actions alone (the trainer rebuilds an env from them).
pub struct StackEnv {
    config: StackConfig,
    daemon: Config,
    env: SonicEnvConfig,
    stack: Box<Stack>,
    sim: Box<SimWorld>,
    truth: GroundTruthPerception,
    seen: Option<Observed>,
    observation: Observation,
}

impl StackEnv {
    /// The daemon's world under `config`, with the world, the perception's settings (DtACI, the
    /// intrusion cost, whether the policy sees the radii) and the predictor of `env`.
    pub fn new(config: &StackConfig, env: &SonicEnvConfig) -> Result<Self, EnvError> {
        let daemon = stack_daemon_config(config, env)?;
        let (stack, sim) = cores(&daemon, env).map_err(|e| {
            EnvError::World(ConfigError::range(
                "stack",
                format!("{e:#}"),
                "a valid daemon world",
            ))
        })?;
        let mut me = Self {
            config: config.clone(),
            daemon,
            env: env.clone(),
            stack,
            sim,
            truth: GroundTruthPerception::new(&env.perception)?,
            seen: None,
            observation: Observation::default(),
        };
        me.reset(0)?;
        Ok(me)
    }

    /// Starts an episode from `seed` on fresh cores and observes its first state.
    pub fn reset(&mut self, seed: u64) -> Result<(), sonic_models::Error> {
        let (stack, sim) =
            cores(&self.daemon, &self.env).map_err(|e| sonic_models::Error::Run {
                stage: "stack env",
                message: format!("{e:#}"),
            })?;
        (self.stack, self.sim) = (stack, sim);
        let goal = self.sim.start_episode_from(seed);
        let odom = self.sim.odom();
        self.stack.command(&goal, &odom);
        self.truth.reset(dtaci_seed(seed));
        self.truth.perceive(self.sim.world())?;
        self.perceive()
    }

    /// The cores on the scan at the start of the step: perception, prediction, and the decision
    /// core's observation.
    fn perceive(&mut self) -> Result<(), sonic_models::Error> {
        let perception = if self.config.perception {
            Perception::Lidar
        } else {
            Perception::TrueTracks
        };
        let odom = self.sim.odom();
        let (scan, truth) = self.sim.scan_and_truth();
        let stamp_ns = scan.header.stamp_ns;
        self.stack.perceive_as(perception, scan, &odom, &truth);
        self.stack.predict()?;
        self.seen = Some(self.stack.observe(stamp_ns, &odom));
        self.observation = *self.stack.decision.observation();
        if !self.env.perception.aci_inputs {
            for row in self.observation.humans.iter_mut() {
                row[HUMAN_POSITION_FEATURES..].fill(0.0);
            }
        }
        Ok(())
    }

    /// Applies `action` (world-frame velocity) for one step: the decision, then the step's
    /// control periods through the supervisor and (with `dynamics`) the actuation core.
    pub fn step(&mut self, action: Vector2<f64>) -> Result<EnvStep, sonic_models::Error> {
        if let Some(seen) = self.seen.take() {
            self.stack.decide_with(&seen, action);
        }
        for _ in 0..self.sim.ticks_per_step() {
            let odom = self.sim.odom();
            self.stack.supervisor.on_odom(&odom);
            let faults = self.faults();
            if self.config.dynamics {
                let now_ns = self.sim.now_ns();
                let cmd = self
                    .stack
                    .actuation
                    .tick(now_ns, &self.stack.decided, faults, &odom);
                self.sim.drive(&cmd);
            } else {
                // The decision's velocity for the whole step (the world clips it to its speed).
                let d = self.stack.decided.vel_mps;
                let v = Vector2::new(f64::from(d[0]), f64::from(d[1]));
                self.sim
                    .advance(if faults == 0 { v } else { Vector2::zeros() });
            }
        }
        self.sim.finish_step();
        let out = self.sim.outcome();
        self.truth.perceive(self.sim.world())?;
        let done = out.event.is_terminal();
        if !done {
            self.perceive()?;
        }
        Ok(EnvStep {
            event: out.event,
            reward: out.reward,
            cost: self.truth.cost(),
            done,
        })
    }

    /// The supervisor's faults now, the person-too-close stop left out without `person_stop`.
    fn faults(&self) -> u32 {
        let faults = self.stack.supervisor.faults(self.sim.now_ns());
        if self.config.person_stop {
            faults
        } else {
            faults & !(ipc::Fault::PersonTooClose as u32)
        }
    }

    /// Replaces the intrusion cost's settings, from the next step on.
    pub fn set_cost(&mut self, config: &CostConfig) -> Result<(), EnvError> {
        self.env.perception.cost = *config;
        self.truth.set_cost(config)
    }

    /// The observation of the current state, as the decision node builds it.
    pub fn observation(&self) -> &Observation {
        &self.observation
    }

    /// The world (the truth).
    pub fn world(&self) -> &World {
        self.sim.world()
    }
}

/// The daemon config of `config` with the perception stages of `env` (the predictor the policy
/// learns beside, DtACI's settings).
fn stack_daemon_config(config: &StackConfig, env: &SonicEnvConfig) -> Result<Config, EnvError> {
    let mut daemon = config.daemon_config()?;
    daemon.perception.predictor = env.perception.predictor.clone();
    daemon.perception.dtaci = env.perception.dtaci;
    daemon.perception.observation = env.perception.observation;
    Ok(daemon)
}

/// Fresh cores and simulator for one episode.
fn cores(daemon: &Config, env: &SonicEnvConfig) -> anyhow::Result<(Box<Stack>, Box<SimWorld>)> {
    // The planner never runs: the learner's action is the decision (`Stack::decide_with`).
    let planner = Planner::Orca(Default::default());
    let stack = Box::new(Stack::new(daemon, planner, env.world.dt_s)?);
    let sim = Box::new(SimWorld::new(
        &env.world,
        &LidarConfig::default(),
        daemon,
        0,
    )?);
    Ok((stack, sim))
}
