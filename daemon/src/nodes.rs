//! The node cores: each wraps pipeline stages of `sonic-models` between `sonic-ipc` messages. They
//! do no I/O and read no clock (time is in the messages), so the live daemon, the lockstep
//! simulation and `sonicd replay` run exactly the same code.

use nalgebra::Vector2;
use sonic_ipc as ipc;
use sonic_models::Body;
use sonic_models::detect::{DetectionSet, Detector, GeometricDetector};
use sonic_models::dtaci::{DtAci, PersonRadii, RadiusSet};
use sonic_models::mpc::{Ego, plan_constant_velocity};
use sonic_models::observation::{
    Observation, ObservationBuilder, ObservationConfig, ObservationInput, RobotState,
};
use sonic_models::orca::{Decider, Orca, OrcaConfig};
use sonic_models::pipeline::PerceptionConfig;
use sonic_models::policy::{OnnxPolicy, PolicyInput, PolicyOutput};
use sonic_models::predict::{PersonPrediction, PredictionSet, Predictor};
use sonic_models::predictors::PredictorStage;
use sonic_models::track::{Track, TrackSet, Tracker};
use sonic_models::{Pose2, Scan};

use crate::config::{APPROACH_TOLERANCE_MPS, Config, PersonStop};
use crate::mode::{ModeState, Target};

/// Nanoseconds to seconds.
pub fn secs(ns: u64) -> f64 {
    ns as f64 * 1e-9
}

/// Writes `scan` into the `sonic/scan` message `out` under `header` (points beyond the message's
/// capacity are left out).
pub fn scan_message(header: ipc::Header, scan: &Scan, out: &mut ipc::Scan) {
    out.header = header;
    out.count = scan.points.len().min(ipc::MAX_SCAN_POINTS) as u32;
    for (d, p) in out.points.iter_mut().zip(&scan.points) {
        *d = ipc::ScanPoint {
            angle_rad: p.angle_rad,
            range_m: p.range_m,
            quality: u32::from(p.quality),
        };
    }
}

fn v2(a: [f32; 2]) -> Vector2<f64> {
    Vector2::new(f64::from(a[0]), f64::from(a[1]))
}

fn f2(v: Vector2<f64>) -> [f32; 2] {
    [v.x as f32, v.y as f32]
}

/// The header of a message derived from `from`.
fn derived(from: &ipc::Header, seq: u64, stamp_ns: u64) -> ipc::Header {
    ipc::Header {
        seq,
        stamp_ns,
        source_stamp_ns: from.source_stamp_ns,
        epoch: from.epoch,
        reserved: 0,
    }
}

/// Detect and track (the perception node).
pub struct PerceptionCore {
    detector: GeometricDetector,
    tracker: Tracker,
    scan: Scan,
    laser: DetectionSet,
    world: DetectionSet,
    tracks: TrackSet,
    epoch: u32,
    seq: u64,
}

impl PerceptionCore {
    /// Builds the detector and tracker.
    pub fn new(cfg: &PerceptionConfig) -> Result<Self, sonic_models::Error> {
        Ok(Self {
            detector: GeometricDetector::new(&cfg.detector)?,
            tracker: Tracker::new(&cfg.tracker)?,
            scan: Scan::default(),
            laser: DetectionSet::default(),
            world: DetectionSet::default(),
            tracks: TrackSet::default(),
            epoch: 0,
            seq: 0,
        })
    }

    /// One scan, with the robot's odometry at that time.
    pub fn step(
        &mut self,
        scan: &ipc::Scan,
        odom: &ipc::Odometry,
        dets: &mut ipc::Detections,
        tracks: &mut ipc::Tracks,
    ) {
        self.scan.stamp_s = secs(scan.header.stamp_ns);
        self.scan.points.clear();
        for p in scan.points() {
            let _ = self.scan.points.push(sonic_models::ScanPoint {
                angle_rad: p.angle_rad,
                range_m: p.range_m,
                quality: p.quality.min(255) as u8,
            });
        }
        let laser_pose = Pose2 {
            pos: v2(odom.pos_m),
            yaw_rad: f64::from(odom.yaw_rad),
        };
        self.detector.step(&self.scan, &mut self.laser);
        self.laser.transform(&laser_pose, &mut self.world);
        self.track(&scan.header, dets, tracks);
    }

    /// The tracker on `people` (world frame) instead of the detector's output, for the scan of
    /// `scan_header`: a perfect detector (the `true-detections` ablation of `sonic-ablate`).
    pub fn step_on_detections(
        &mut self,
        scan_header: &ipc::Header,
        people: impl IntoIterator<Item = Vector2<f64>>,
        dets: &mut ipc::Detections,
        tracks: &mut ipc::Tracks,
    ) {
        self.world.stamp_s = secs(scan_header.stamp_ns);
        self.world.detections.clear();
        for pos in people {
            let _ = self.world.detections.push(sonic_models::detect::Detection {
                pos,
                confidence: 1.0,
            });
        }
        self.track(scan_header, dets, tracks);
    }

    /// The tracker on the world-frame detections of the scan of `scan_header`; both as messages.
    fn track(
        &mut self,
        scan_header: &ipc::Header,
        dets: &mut ipc::Detections,
        tracks: &mut ipc::Tracks,
    ) {
        if scan_header.epoch != self.epoch {
            self.epoch = scan_header.epoch;
            self.tracker.reset();
        }
        self.tracker.step(&self.world, &mut self.tracks);
        self.seq += 1;
        let header = derived(scan_header, self.seq, scan_header.stamp_ns);
        dets.header = header;
        dets.count = self.world.detections.len().min(ipc::MAX_PEOPLE) as u32;
        for (d, w) in dets.items.iter_mut().zip(&self.world.detections) {
            *d = ipc::Detection {
                pos_m: f2(w.pos),
                confidence: w.confidence as f32,
            };
        }
        tracks.header = header;
        tracks.count = self.tracks.tracks.len().min(ipc::MAX_PEOPLE) as u32;
        for (t, k) in tracks.items.iter_mut().zip(&self.tracks.tracks) {
            *t = ipc::Track {
                id: k.id,
                pos_m: f2(k.pos),
                vel_mps: f2(k.vel),
                radius_m: k.radius_m as f32,
                observed: u32::from(k.observed),
                reported: u32::from(k.reported),
                reserved: 0,
            };
        }
    }
}

/// Predict and size the uncertainty (the prediction node).
pub struct PredictionCore {
    predictor: PredictorStage,
    dtaci: DtAci,
    tracks: TrackSet,
    predictions: PredictionSet,
    radii: RadiusSet,
    seed: u64,
    epoch: u32,
    seq: u64,
}

impl PredictionCore {
    /// Builds the predictor and DtACI.
    pub fn new(cfg: &PerceptionConfig) -> Result<Self, sonic_models::Error> {
        Ok(Self {
            predictor: PredictorStage::new(&cfg.predictor)?,
            dtaci: DtAci::new(&cfg.dtaci)?,
            tracks: TrackSet::default(),
            predictions: PredictionSet::default(),
            radii: RadiusSet::default(),
            seed: cfg.dtaci.seed,
            epoch: 0,
            seq: 0,
        })
    }

    /// The predictor's identity (what a policy must have been trained with).
    pub fn predictor_id(&self) -> &str {
        self.predictor.id()
    }

    /// One set of tracks. A learned predictor's failure is the error, and `out` is left as it was:
    /// nothing is to be published, so that the supervisor stops the robot on stale predictions.
    pub fn step(
        &mut self,
        tracks: &ipc::Tracks,
        out: &mut ipc::Predictions,
    ) -> Result<(), sonic_models::Error> {
        if tracks.header.epoch != self.epoch {
            self.epoch = tracks.header.epoch;
            self.predictor.reset();
            self.dtaci
                .reset(self.seed.wrapping_add(u64::from(self.epoch)));
        }
        self.tracks.stamp_s = secs(tracks.header.stamp_ns);
        self.tracks.tracks.clear();
        for t in &tracks.items[..(tracks.count as usize).min(ipc::MAX_PEOPLE)] {
            let _ = self.tracks.tracks.push(Track {
                id: t.id,
                pos: v2(t.pos_m),
                vel: v2(t.vel_mps),
                radius_m: f64::from(t.radius_m),
                observed: t.observed != 0,
                reported: t.reported != 0,
            });
        }
        self.predictor.step(&self.tracks, &mut self.predictions)?;
        self.dtaci.step(&self.predictions, &mut self.radii);
        self.seq += 1;
        out.header = derived(&tracks.header, self.seq, tracks.header.stamp_ns);
        out.count = self.predictions.people.len().min(ipc::MAX_PEOPLE) as u32;
        for (o, p) in out.items.iter_mut().zip(&self.predictions.people) {
            let radii = self
                .radii
                .people
                .iter()
                .find(|r| r.id == p.id)
                .map_or([0.0; 5], |r| r.radii_m);
            *o = ipc::Prediction {
                id: p.id,
                pos_m: f2(p.pos),
                radius_m: p.radius_m as f32,
                reported: u32::from(p.reported),
                future_m: p.future.map(f2),
                uncertainty_m: radii.map(|r| r as f32),
            };
        }
        Ok(())
    }
}

/// How the decision node turns the observation into a velocity.
// One per decision node, built once and never moved in the loop: ORCA's fixed buffers may be big.
#[allow(clippy::large_enum_variant)]
pub enum Planner {
    /// The exported SoNIC policy.
    Onnx(Box<OnnxPolicy>),
    /// ORCA on the predicted people (each person's current position and its first
    /// `policy.orca_predicted_steps` predicted positions are agents, the predicted ones grown by
    /// their DtACI radii): a stand-in while no trained policy is configured.
    Orca(Orca),
    /// The constant-velocity planner (`sonic_models::mpc::plan_constant_velocity`, the trainer's
    /// teacher) on the reported people, each at least `policy.planner_person_radius_m` wide and
    /// walking on at its predicted velocity; it prefers the ORCA planner's velocity where that is
    /// safe and hardly slower. The other stand-in.
    Mpc(Orca),
}

/// What the stand-in planners need of the robot and the config.
struct Planning {
    max_speed_mps: f64,
    robot_radius_m: f64,
    /// Every person is planned around with at least this radius.
    person_radius_m: f64,
    /// Predicted positions of each person that are ORCA agents besides the current one.
    predicted_steps: usize,
    dt_s: f64,
}

impl Planning {
    /// Person `p` now, at least `person_radius_m` wide, moving at its constant-velocity
    /// prediction's velocity.
    fn body(&self, p: &PersonPrediction) -> Body {
        Body {
            pos: p.pos,
            vel: (p.future[0] - p.pos) / self.dt_s,
            radius_m: p.radius_m.max(self.person_radius_m),
        }
    }

    /// The ORCA planner's velocity for `robot` among the reported people of `predictions`.
    fn orca_velocity(
        &self,
        orca: &mut Orca,
        predictions: &PredictionSet,
        radii: &RadiusSet,
        robot: RobotState,
    ) -> Vector2<f64> {
        let steps = self.predicted_steps;
        let agents = predictions
            .people
            .iter()
            .zip(&radii.people)
            .filter(|(p, _)| p.reported)
            .flat_map(move |(p, r)| {
                // Each future slice moves at the prediction's velocity, as in the reference
                // baseline.
                let now = self.body(p);
                let vel = now.vel;
                let ahead = p
                    .future
                    .iter()
                    .zip(r.radii_m)
                    .take(steps)
                    .map(move |(f, u)| Body {
                        pos: *f,
                        vel,
                        radius_m: now.radius_m + u.clamp(0.0, 1.0),
                    });
                std::iter::once(now).chain(ahead)
            });
        let me = Decider {
            body: Body {
                pos: robot.pos,
                vel: robot.vel,
                radius_m: self.robot_radius_m,
            },
            goal: robot.goal,
            pref_speed_mps: self.max_speed_mps,
            max_speed_mps: self.max_speed_mps,
            neighbor_dist_m: 10.0,
        };
        orca.crowdnav_velocity(&me, agents, &OrcaConfig::default(), self.dt_s)
    }
}

/// What the decision core saw at one decision ([`DecisionCore::observe`]).
#[derive(Clone, Copy, Debug)]
pub struct Observed {
    /// The predictions' header.
    pub header: ipc::Header,
    /// When the decision is made.
    pub now_ns: u64,
    /// The robot, with the goal in force (its own position when there is none).
    pub robot: RobotState,
    /// What the mode asks for.
    pub target: Target,
    /// The goal or the mode changed, or a new episode began: a policy's memory starts afresh.
    pub episode_start: bool,
}

/// Observation and policy (the decision node).
pub struct DecisionCore {
    /// Mode state (goals, teleop).
    pub modes: ModeState,
    planner: Planner,
    builder: ObservationBuilder,
    predictions: PredictionSet,
    radii: RadiusSet,
    observation: Observation,
    planning: Planning,
    epoch: u32,
    seq: u64,
}

impl DecisionCore {
    /// Builds the observation stage and the planner.
    pub fn new(cfg: &Config, planner: Planner, dt_s: f64) -> anyhow::Result<Self> {
        let obs = ObservationConfig {
            robot_radius_m: cfg.robot.radius_m,
            ..cfg.perception.observation
        };
        Ok(Self {
            modes: ModeState::new(&cfg.modes),
            planner,
            builder: ObservationBuilder::new(&obs)?,
            predictions: PredictionSet::default(),
            radii: RadiusSet::default(),
            observation: Observation::default(),
            planning: Planning {
                max_speed_mps: cfg.robot.max_speed_mps,
                robot_radius_m: cfg.robot.radius_m,
                person_radius_m: cfg.policy.planner_person_radius_m,
                predicted_steps: cfg.policy.orca_predicted_steps as usize,
                dt_s,
            },
            epoch: 0,
            seq: 0,
        })
    }

    /// The decision period.
    pub fn dt_s(&self) -> f64 {
        self.planning.dt_s
    }

    /// Applies an operator command.
    pub fn command(&mut self, cmd: &ipc::Command, odom: &ipc::Odometry) {
        self.modes
            .apply(cmd, secs(cmd.header.stamp_ns), v2(odom.pos_m));
    }

    /// One decision at `now_ns` on the newest predictions and odometry.
    pub fn step(
        &mut self,
        now_ns: u64,
        preds: &ipc::Predictions,
        odom: &ipc::Odometry,
    ) -> ipc::Decision {
        let seen = self.observe(now_ns, preds, odom);
        let planned = match seen.target {
            Target::Goal(_) => self.plan(seen.robot, seen.episode_start),
            Target::Stop | Target::Velocity(_) => (Vector2::zeros(), true),
        };
        self.decide(&seen, planned)
    }

    /// The first half of [`Self::step`]: the mode's target and the observation
    /// ([`Self::observation`]) at `now_ns` on the newest predictions and odometry.
    pub fn observe(
        &mut self,
        now_ns: u64,
        preds: &ipc::Predictions,
        odom: &ipc::Odometry,
    ) -> Observed {
        let mut episode_start = self.modes.take_changed();
        if preds.header.epoch != self.epoch {
            self.epoch = preds.header.epoch;
            episode_start = true;
        }
        self.predictions.stamp_s = secs(preds.header.stamp_ns);
        self.predictions.people.clear();
        self.radii.people.clear();
        for p in &preds.items[..(preds.count as usize).min(ipc::MAX_PEOPLE)] {
            let _ = self.predictions.people.push(PersonPrediction {
                id: p.id,
                pos: v2(p.pos_m),
                radius_m: f64::from(p.radius_m),
                observed: true,
                reported: p.reported != 0,
                future: p.future_m.map(v2),
            });
            let _ = self.radii.people.push(PersonRadii {
                id: p.id,
                radii_m: p.uncertainty_m.map(f64::from),
            });
        }
        let pos = v2(odom.pos_m);
        let target = self.modes.target(secs(now_ns), pos);
        let goal = match target {
            Target::Goal(g) => g,
            _ => pos,
        };
        let robot = RobotState {
            pos,
            vel: v2(odom.vel_mps),
            goal,
        };
        self.builder.step(
            &ObservationInput {
                robot,
                predictions: &self.predictions,
                radii: &self.radii,
            },
            &mut self.observation,
        );
        Observed {
            header: preds.header,
            now_ns,
            robot,
            target,
            episode_start,
        }
    }

    /// The observation of the last [`Self::observe`].
    pub fn observation(&self) -> &Observation {
        &self.observation
    }

    /// The second half of [`Self::step`]: the decision on `seen`, with `planned` (a velocity, and
    /// whether it is fit to drive) as the velocity in goal mode.
    pub fn decide(&mut self, seen: &Observed, planned: (Vector2<f64>, bool)) -> ipc::Decision {
        let (vel, ok) = match seen.target {
            Target::Stop => (Vector2::zeros(), true),
            Target::Velocity(v) => (v, true),
            Target::Goal(_) => planned,
        };
        self.seq += 1;
        ipc::Decision {
            header: derived(&seen.header, self.seq, seen.now_ns),
            mode: self.modes.mode() as u32,
            vel_mps: f2(vel),
            goal_m: f2(seen.robot.goal),
            people: self.observation.detected_human_num as u32,
            policy_ok: u32::from(ok),
        }
    }

    /// The planner's velocity; an error or a non-finite output is reported as not ok (and the
    /// supervisor stops the robot).
    fn plan(&mut self, robot: RobotState, episode_start: bool) -> (Vector2<f64>, bool) {
        let v = match &mut self.planner {
            Planner::Onnx(policy) => {
                let mut out = PolicyOutput::default();
                match policy.step(
                    &PolicyInput {
                        observation: &self.observation,
                        episode_start,
                    },
                    &mut out,
                ) {
                    Ok(()) => Vector2::new(f64::from(out.action[0]), f64::from(out.action[1])),
                    Err(e) => {
                        tracing::warn!(error = %e, "policy failed");
                        return (Vector2::zeros(), false);
                    }
                }
            }
            Planner::Orca(orca) => {
                self.planning
                    .orca_velocity(orca, &self.predictions, &self.radii, robot)
            }
            Planner::Mpc(orca) => {
                let preferred =
                    self.planning
                        .orca_velocity(orca, &self.predictions, &self.radii, robot);
                let planning = &self.planning;
                let people = self
                    .predictions
                    .people
                    .iter()
                    .filter(|p| p.reported)
                    .map(move |p| planning.body(p));
                let ego = Ego {
                    pos: robot.pos,
                    vel: robot.vel,
                    goal: robot.goal,
                    radius_m: self.planning.robot_radius_m,
                    max_speed_mps: self.planning.max_speed_mps,
                    dt_s: self.planning.dt_s,
                };
                plan_constant_velocity(&ego, people, Some(preferred))
            }
        };
        let ok = v.x.is_finite() && v.y.is_finite() && v.norm() < 10.0;
        (if ok { v } else { Vector2::zeros() }, ok)
    }
}

/// Watches data ages and the operator's estop, and decides the faults (the supervisor node).
pub struct SupervisorCore {
    stale_scan_ns: u64,
    stale_predictions_ns: u64,
    stale_decision_ns: u64,
    motor_timeout_ns: u64,
    too_close_m: f64,
    person_stop: PersonStop,
    last_scan_ns: Option<u64>,
    last_predictions_ns: Option<u64>,
    last_decision_ns: Option<u64>,
    last_odom_ns: Option<u64>,
    bad_policy: bool,
    /// Unit vectors from the robot towards each reported person within the margin (a person
    /// on the robot's centre has none and is in `contact`).
    too_close: heapless::Vec<Vector2<f64>, { ipc::MAX_PEOPLE }>,
    contact: bool,
    estop: bool,
    robot: Vector2<f64>,
    /// The base's measured velocity and the last decision's.
    base_vel: Vector2<f64>,
    decided_vel: Vector2<f64>,
    mode: u32,
    people: u32,
    seq: u64,
}

/// Time elapsed from `then` to `now`; data never seen counts as infinitely old.
fn age(now_ns: u64, then: Option<u64>) -> u64 {
    then.map_or(u64::MAX, |t| now_ns.saturating_sub(t))
}

impl SupervisorCore {
    /// Thresholds from the config (the scan period from the expected scan rate).
    pub fn new(cfg: &Config) -> Self {
        let ns = |s: f64| (s * 1e9) as u64;
        let s = &cfg.supervisor;
        Self {
            stale_scan_ns: ns(cfg.stale_scan_s()),
            stale_predictions_ns: ns(s.stale_predictions_s),
            stale_decision_ns: ns(s.stale_decision_s),
            motor_timeout_ns: ns(s.motor_timeout_s),
            too_close_m: cfg.robot.radius_m + cfg.robot.person_margin_m,
            person_stop: cfg.robot.person_stop,
            last_scan_ns: None,
            last_predictions_ns: None,
            last_decision_ns: None,
            last_odom_ns: None,
            bad_policy: false,
            too_close: heapless::Vec::new(),
            contact: false,
            estop: false,
            robot: Vector2::zeros(),
            base_vel: Vector2::zeros(),
            decided_vel: Vector2::zeros(),
            mode: 0,
            people: 0,
            seq: 0,
        }
    }

    /// A scan arrived.
    pub fn on_scan(&mut self, scan: &ipc::Scan) {
        self.last_scan_ns = Some(scan.header.stamp_ns);
    }

    /// Odometry arrived (the motor board is alive).
    pub fn on_odom(&mut self, odom: &ipc::Odometry) {
        self.last_odom_ns = Some(odom.header.stamp_ns);
        self.robot = v2(odom.pos_m);
        self.base_vel = v2(odom.vel_mps);
    }

    /// Tracks arrived: who is inside the robot's radius plus the margin, and in which direction?
    pub fn on_tracks(&mut self, tracks: &ipc::Tracks) {
        let robot = self.robot;
        let reported = || {
            tracks.items[..(tracks.count as usize).min(ipc::MAX_PEOPLE)]
                .iter()
                .filter(|t| t.reported != 0)
        };
        self.too_close.clear();
        self.contact = false;
        for t in reported() {
            let offset = v2(t.pos_m) - robot;
            let dist = offset.norm();
            if dist - f64::from(t.radius_m) < self.too_close_m {
                match offset.try_normalize(1e-9) {
                    // At most MAX_PEOPLE reported tracks, so there is room.
                    Some(dir) => {
                        let _ = self.too_close.push(dir);
                    }
                    None => self.contact = true,
                }
            }
        }
        self.people = reported().count() as u32;
    }

    /// The person-too-close stop: somebody is within the margin and, unless the config stops
    /// any motion, the decided or the measured velocity closes on one of them (or one stands on
    /// the robot's centre, where no direction is away). A NaN velocity counts as closing.
    fn person_too_close(&self) -> bool {
        let closes = |dir: &Vector2<f64>| {
            [self.decided_vel, self.base_vel].iter().any(|v| {
                let speed = v.dot(dir);
                speed > APPROACH_TOLERANCE_MPS || speed.is_nan()
            })
        };
        match self.person_stop {
            PersonStop::Always => self.contact || !self.too_close.is_empty(),
            PersonStop::Approaching => self.contact || self.too_close.iter().any(closes),
        }
    }

    /// Predictions arrived.
    pub fn on_predictions(&mut self, p: &ipc::Predictions) {
        self.last_predictions_ns = Some(p.header.stamp_ns);
    }

    /// A decision arrived.
    pub fn on_decision(&mut self, d: &ipc::Decision) {
        self.last_decision_ns = Some(d.header.stamp_ns);
        self.bad_policy = d.policy_ok == 0;
        self.decided_vel = v2(d.vel_mps);
        self.mode = d.mode;
    }

    /// An operator command: estop latches until reset.
    pub fn on_command(&mut self, c: &ipc::Command) {
        match ipc::CommandKind::from_u32(c.kind) {
            Some(ipc::CommandKind::Estop) => self.estop = true,
            Some(ipc::CommandKind::Reset) => self.estop = false,
            _ => {}
        }
    }

    /// The faults at `now_ns`.
    pub fn faults(&self, now_ns: u64) -> u32 {
        use ipc::Fault::*;
        [
            (
                StaleScan,
                age(now_ns, self.last_scan_ns) > self.stale_scan_ns,
            ),
            (
                StalePredictions,
                age(now_ns, self.last_predictions_ns) > self.stale_predictions_ns,
            ),
            (
                StaleDecision,
                age(now_ns, self.last_decision_ns) > self.stale_decision_ns,
            ),
            (
                MotorTimeout,
                age(now_ns, self.last_odom_ns) > self.motor_timeout_ns,
            ),
            (BadPolicyOutput, self.bad_policy),
            (PersonTooClose, self.person_too_close()),
            (Estop, self.estop),
        ]
        .into_iter()
        .filter(|(_, on)| *on)
        .fold(0, |bits, (f, _)| bits | f as u32)
    }

    /// The verdict for the control period of `tick` (a simulated clock tick, or a header stamped
    /// with the supervisor's own clock): the faults at its time, with the mode of the last
    /// decision and the people reported in the last tracks. Its `seq` counts the verdicts.
    pub fn verdict(&mut self, tick: &ipc::Header) -> ipc::Health {
        self.seq += 1;
        ipc::Health {
            header: ipc::Header {
                seq: self.seq,
                ..*tick
            },
            node: ipc::NodeId::Supervisor as u32,
            mode: self.mode,
            faults: self.faults(tick.stamp_ns),
            people: self.people,
            ..ipc::Health::default()
        }
    }
}

/// One axis's velocity one control period after `cur` on the way to `target`: a change that
/// slows the axis towards rest by at most `down`, one that speeds it up by at most `up`; a
/// reversal spends the period's first part braking to rest and the rest speeding up. With
/// `down == up`, the change clamped to `up` (as before `max_decel_mps2` existed, bit for bit).
pub fn comfort_step(cur: f64, target: f64, up: f64, down: f64) -> f64 {
    let change = target - cur;
    if cur * change >= 0.0 || down == up {
        return cur + change.clamp(-up, up);
    }
    let to_rest = cur.abs();
    if change.abs() <= to_rest || to_rest >= down {
        return cur - cur.signum() * change.abs().min(down);
    }
    let left = up - to_rest * (up / down);
    target.clamp(-left, left)
}

/// Clipping, smoothing and Mecanum kinematics towards the base (the actuation node).
pub struct ActuationCore {
    actuator: sonic_models::actuation::Actuator,
    comfort_step_mps: f64,
    decel_step_mps: f64,
    smoothed: Vector2<f64>,
    out: sonic_models::actuation::ActuatorOutput,
    seq: u64,
}

impl ActuationCore {
    /// From the config's limits and geometry.
    pub fn new(cfg: &Config) -> Result<Self, sonic_models::Error> {
        Ok(Self {
            actuator: sonic_models::actuation::Actuator::new(&cfg.actuator())?,
            comfort_step_mps: cfg.robot.max_accel_mps2 * cfg.actuation_period_s(),
            decel_step_mps: cfg.robot.decel_mps2() * cfg.actuation_period_s(),
            smoothed: Vector2::zeros(),
            out: Default::default(),
            seq: 0,
        })
    }

    /// The base came to rest without this core: the motor driver sent zero by itself when the
    /// commands stopped coming (no verdict for longer than its command timeout, or this node
    /// stalled). The next tick ramps from rest, not from the last command, which the wheels no
    /// longer have: a stop braking from it, or a comfort step kept from it, would put a stale
    /// speed back on the wheels.
    pub fn base_at_rest(&mut self) {
        self.actuator.reset();
        self.smoothed = Vector2::zeros();
    }

    /// One control period at `now_ns`: the decision's velocity with the comfort acceleration
    /// limit when `faults` is 0, otherwise a stop at the actuator's braking limit (zero within
    /// `stop_within_s`). Speed and wheel limits apply whatever the decision says.
    pub fn tick(
        &mut self,
        now_ns: u64,
        decision: &ipc::Decision,
        faults: u32,
        odom: &ipc::Odometry,
    ) -> ipc::WheelCommand {
        let target = if faults == 0 {
            v2(decision.vel_mps)
        } else {
            Vector2::zeros()
        };
        let input = if faults == 0 && target.x.is_finite() && target.y.is_finite() {
            let (up, down) = (self.comfort_step_mps, self.decel_step_mps);
            Vector2::new(
                comfort_step(self.smoothed.x, target.x, up, down),
                comfort_step(self.smoothed.y, target.y, up, down),
            )
        } else {
            Vector2::zeros()
        };
        let yaw = f64::from(odom.yaw_rad);
        self.actuator.step(
            &sonic_models::actuation::ActuatorInput {
                cmd_world: input,
                yaw_rad: yaw,
            },
            &mut self.out,
        );
        // The next comfort step starts from what was really commanded (after a braking stop too).
        self.smoothed = self.out.cmd_world;
        self.seq += 1;
        let t = self.out.twist;
        ipc::WheelCommand {
            header: derived(&odom.header, self.seq, now_ns),
            wheels_rad_s: self.out.wheels_radps.map(|w| w as f32),
            base_vel: [t.vx_mps as f32, t.vy_mps as f32, t.wz_radps as f32],
            stop_faults: faults,
        }
    }
}
