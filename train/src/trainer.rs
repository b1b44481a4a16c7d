//! The PPO-Lagrangian training loop (sonic-reference F.2) over vectorised [`SonicEnv`]s.
//!
//! Determinism: every env has its own episode seeds and its own action-noise RNG, the envs step in
//! parallel on rayon's pool and their results are gathered in env order, and the mini-batch order
//! comes from the trainer's RNG. The same config gives the same run whatever the thread count.
//!
//! Part 1b fixes: the world never auto-resets, so the terminal transition's cost and the episode's
//! last observation are the true ones; the episode stats feed lambda only once an episode has
//! finished; lambda is projected to >= 0.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use nalgebra::Vector2;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sonic_models::observation::OBS_LEN;
use sonic_sim::policy::RobotPolicy;
use sonic_sim::sonic_env::{EnvError, SonicEnv};
use sonic_sim::world::{Event, World};

use crate::config::{ConfigError, TrainConfig, Variant, bad};
use crate::fastnet::{self, CpuClock};
use crate::learn::{self, Learner, LossCoefs, MiniBatch};
use crate::net::{self, ActorCritic, CostCritic};
use crate::ppo::{self, Adam, Lagrange};

/// What can stop training.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The configuration is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The environment could not be built.
    #[error("environment: {0}")]
    Env(#[from] EnvError),
    /// The perception failed while running (a learned predictor's error or non-finite output).
    #[error("perception: {0}")]
    Perception(#[from] sonic_models::Error),
    /// A checkpoint file could not be read or written.
    #[error("checkpoint {path}: {message}")]
    Checkpoint {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The loss or the parameters became non-finite.
    #[error("update {update}: {what} is not finite")]
    NonFinite {
        /// Update index.
        update: u64,
        /// Which quantity.
        what: &'static str,
    },
}

fn ckpt_err(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::Checkpoint {
        path: path.to_owned(),
        message: e.to_string(),
    }
}

/// A ChaCha8 generator's full state as plain data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RngState {
    seed: [u8; 32],
    stream: u64,
    /// u128 as a decimal string (JSON numbers are not u128).
    word_pos: String,
}

impl RngState {
    fn of(rng: &ChaCha8Rng) -> Self {
        Self {
            seed: rng.get_seed(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    fn restore(&self) -> Result<ChaCha8Rng, String> {
        let mut rng = ChaCha8Rng::from_seed(self.seed);
        rng.set_stream(self.stream);
        let pos: u128 = self
            .word_pos
            .parse()
            .map_err(|_| format!("rng word_pos {:?} is not an integer", self.word_pos))?;
        rng.set_word_pos(pos);
        Ok(rng)
    }
}

/// How an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Outcome {
    /// Reached the goal.
    Success,
    /// Hit a human.
    Collision,
    /// Ran out of time.
    Timeout,
}

/// A finished training episode.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStat {
    /// Sum of rewards (as trained on, penalty included).
    pub reward: f64,
    /// Sum of costs (the constrained cost of the variant).
    pub cost: f64,
    /// Sum of intrusion costs (C.2), whatever the variant.
    pub intrusion: f64,
    /// Steps.
    pub length: u32,
    /// Final event.
    pub outcome: Outcome,
}

/// One env's bookkeeping; enough to rebuild it exactly from a checkpoint (the episode is replayed
/// from its seed and actions).
#[derive(Clone, Debug, Serialize, Deserialize)]
struct SlotState {
    episode_seed: u64,
    episodes_started: u64,
    actions: Vec<[f64; 2]>,
    reward: f64,
    cost: f64,
    intrusion: f64,
    hidden: Vec<f32>,
    mask: f32,
    rng: RngState,
}

struct Slot {
    env: SonicEnv,
    expert: Option<Box<dyn RobotPolicy>>,
    rng: ChaCha8Rng,
    state: SlotState,
}

/// The seed of env `env`'s `k`-th training episode: below 2^32, so never a test seed
/// (sonic_sim::eval::episode_seed).
pub fn training_seed(seed: u64, num_envs: usize, env: usize, k: u64) -> u64 {
    seed.wrapping_mul(1_000_003)
        .wrapping_add(env as u64)
        .wrapping_add(num_envs as u64 * k)
        & 0xFFFF_FFFF
}

/// One row of the training curves.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CurveRow {
    /// Update index (1-based).
    pub update: u64,
    /// Environment steps so far.
    pub steps: u64,
    /// Wall time of this process's training so far.
    pub wall_s: f64,
    /// Mean episode reward of the last 100 episodes.
    pub reward: f64,
    /// Mean episode cost of the last 100 episodes.
    pub cost: f64,
    /// Mean episode intrusion cost (C.2) of the last 100 episodes.
    pub intrusion: f64,
    /// Cost limit.
    pub cost_limit: f64,
    /// Lagrange multiplier after this update.
    pub lambda: f64,
    /// Success rate of the last 100 episodes.
    pub sr: f64,
    /// Collision rate of the last 100 episodes.
    pub cr: f64,
    /// Timeout rate of the last 100 episodes.
    pub tr: f64,
    /// Episodes finished so far.
    pub episodes: u64,
    /// Mean PPO policy loss.
    pub policy_loss: f64,
    /// Mean value loss.
    pub value_loss: f64,
    /// Mean cost value loss.
    pub cost_value_loss: f64,
    /// Mean actor-critic gradient norm before clipping.
    pub grad_norm: f64,
    /// Mean approximate KL(old || new).
    pub approx_kl: f64,
    /// Mean imitation loss |mean - expert|^2 (0 once the expert's weight is 0).
    #[serde(default)]
    pub imitation_loss: f64,
    /// Environment steps per second in this update.
    pub steps_per_s: f64,
    /// Seconds stepping the environments (simulation and perception).
    pub sim_s: f64,
    /// Seconds of policy inference during the rollout.
    pub act_s: f64,
    /// Seconds of learning (GAE and PPO epochs).
    pub learn_s: f64,
    /// Flops of the PPO epochs' forward and backward passes, in units of 1e9
    /// ([`fastnet::learn_flops`]).
    #[serde(default)]
    pub learn_gflop: f64,
    /// CPU seconds of the learning, all threads together.
    #[serde(default)]
    pub learn_cpu_s: f64,
    /// Mean [policy, value, cost value] loss of the first PPO epoch of this update.
    #[serde(default)]
    pub first_epoch: [f64; 3],
    /// The same for the last epoch: on the same data, each should be below the first.
    #[serde(default)]
    pub last_epoch: [f64; 3],
    /// Mean imitation loss of the first and the last PPO epoch of this update (same data).
    #[serde(default)]
    pub imitation_fit: [f64; 2],
}

/// Checkpoint metadata (the weights are in a binary file beside it).
#[derive(Clone, Debug, Serialize, Deserialize)]
struct CheckpointMeta {
    config: TrainConfig,
    update: u64,
    steps: u64,
    lagrange: Lagrange,
    rng: RngState,
    slots: Vec<SlotState>,
    episodes: VecDeque<EpisodeStat>,
    episodes_total: u64,
    curves: Vec<CurveRow>,
    ac_adam_t: u64,
    cost_adam_t: u64,
    /// Sizes of the tensors in weights.bin, in order: actor-critic params, cost critic params,
    /// actor-critic Adam m and v, cost critic Adam m and v, then the sums of the actor-critic's
    /// params over the averaged updates when there are any.
    tensor_sizes: Vec<usize>,
    /// Updates summed into the average (`average_updates`).
    #[serde(default)]
    averaged: u64,
}

/// Mean [policy, value, cost value, imitation] loss of one PPO epoch.
type EpochLoss = [f64; 4];

/// Rollout storage for one update, time-major (index t * E + e).
struct Rollout {
    obs: Vec<[f32; OBS_LEN]>,
    masks: Vec<f32>,
    actions: Vec<[f64; 2]>,
    logp: Vec<f64>,
    values: Vec<f64>,
    cvalues: Vec<f64>,
    rewards: Vec<f64>,
    costs: Vec<f64>,
    dones: Vec<bool>,
    /// The expert's first and second choices at each state (zeros without an expert).
    expert: Vec<[[f64; 2]; 2]>,
    /// The weight of each state's imitation term (1 without an expert).
    expert_weight: Vec<f64>,
    h0: Vec<f32>,
}

/// The trainer: networks, optimisers, envs and statistics.
pub struct Trainer {
    cfg: TrainConfig,
    device: Device,
    ac: ActorCritic,
    cost: CostCritic,
    ac_params: Vec<Vec<f32>>,
    cost_params: Vec<Vec<f32>>,
    ac_adam: Adam,
    cost_adam: Adam,
    lagrange: Lagrange,
    rng: ChaCha8Rng,
    slots: Vec<Slot>,
    episodes: VecDeque<EpisodeStat>,
    episodes_total: u64,
    update: u64,
    steps: u64,
    curves: Vec<CurveRow>,
    started: Instant,
    wall_offset_s: f64,
    learner: Learner,
    /// The actor-critic's parameters summed over the last `average_updates` updates so far, and
    /// how many.
    average: (Vec<Vec<f32>>, u64),
}

/// The checkpoint's metadata file in a run directory (the weights are in `weights.bin`).
pub const CHECKPOINT_FILE: &str = "checkpoint.toml";

/// Episodes kept for the statistics (the reference logs the last 100 rewards).
const STATS_WINDOW: usize = 100;

impl Trainer {
    /// A fresh run of `cfg`.
    pub fn new(cfg: &TrainConfig) -> Result<Self, TrainError> {
        cfg.validate()?;
        let mut cfg = cfg.clone();
        cfg.env.perception.aci_inputs = cfg.variant.aci_inputs();
        let device = Device::flex().autodiff();
        let mut init_rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let ac = ActorCritic::new(&cfg.net, &mut init_rng, &device);
        let cost = CostCritic::new(&cfg.net, &mut init_rng, &device);
        let ac_params: Vec<Vec<f32>> = net::flatten(&ac).into_iter().map(|p| p.values).collect();
        let cost_params: Vec<Vec<f32>> =
            net::flatten(&cost).into_iter().map(|p| p.values).collect();
        let sizes = |p: &[Vec<f32>]| p.iter().map(Vec::len).collect::<Vec<_>>();
        let ac_adam = Adam::new(cfg.ppo.lr, cfg.ppo.adam_eps, &sizes(&ac_params));
        let cost_adam = Adam::new(cfg.ppo.cost_lr, cfg.ppo.adam_eps, &sizes(&cost_params));
        let lagrange = Lagrange::new(
            if cfg.variant.constrained() {
                cfg.lagrange.init
            } else {
                0.0
            },
            cfg.lagrange.lr,
        );
        let template = SonicEnv::new(&cfg.env)?;
        let n = cfg.ppo.num_envs;
        let slots = (0..n)
            .map(|i| {
                let rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ (0xac7 << 32 | i as u64));
                let mut slot = Slot {
                    env: template.clone(),
                    expert: cfg.imitation.expert.robot(),
                    state: SlotState {
                        episode_seed: 0,
                        episodes_started: 0,
                        actions: Vec::new(),
                        reward: 0.0,
                        cost: 0.0,
                        intrusion: 0.0,
                        hidden: vec![0.0; cfg.net.gru],
                        mask: 0.0,
                        rng: RngState::of(&rng),
                    },
                    rng,
                };
                start_episode(&mut slot, &cfg, i, cfg.seed)?;
                Ok(slot)
            })
            .collect::<Result<_, TrainError>>()?;
        Ok(Self {
            rng: ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5eed_ba7c),
            cfg,
            device,
            ac,
            cost,
            ac_params,
            cost_params,
            ac_adam,
            cost_adam,
            lagrange,
            slots,
            episodes: VecDeque::new(),
            episodes_total: 0,
            update: 0,
            steps: 0,
            curves: Vec::new(),
            started: Instant::now(),
            wall_offset_s: 0.0,
            learner: Learner::default(),
            average: (Vec::new(), 0),
        })
    }

    /// The configuration in force (with the variant's perception settings applied).
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// Chooses the implementation of the gradients and the rollout's inference (the bench
    /// compares them; a run's results are those of one learner throughout).
    pub fn set_learner(&mut self, learner: Learner) {
        self.learner = learner;
    }

    /// Changes the run's length (a resumed run may be extended). The export averages the run's
    /// last `average_updates` updates: sums gathered for the old end are dropped when none of the
    /// updates done falls in the new window (the run then exports what an uninterrupted run of
    /// the new length does, where the learning rate does not depend on the length: after a
    /// handover, or constant), and a length whose window would mix the two is refused.
    pub fn set_total_steps(&mut self, steps: u64) -> Result<(), TrainError> {
        let mut cfg = self.cfg.clone();
        cfg.total_steps = steps;
        cfg.validate()?;
        if self.average.1 > 0 && cfg.average_start() != self.cfg.average_start() {
            if cfg.average_start() < self.update {
                return Err(bad(
                    "total_steps",
                    steps,
                    format!(
                        "a length whose last {} updates all come after update {} (or the run's own {})",
                        cfg.average_updates, self.update, self.cfg.total_steps
                    ),
                )
                .into());
            }
            self.average = (Vec::new(), 0);
        }
        self.cfg = cfg;
        Ok(())
    }

    /// Updates done.
    pub fn updates_done(&self) -> u64 {
        self.update
    }

    /// Environment steps done.
    pub fn steps_done(&self) -> u64 {
        self.steps
    }

    /// The Lagrange multiplier.
    pub fn lambda(&self) -> f64 {
        self.lagrange.value
    }

    /// The training curves so far.
    pub fn curves(&self) -> &[CurveRow] {
        &self.curves
    }

    /// The actor-critic network.
    pub fn actor_critic(&self) -> &ActorCritic {
        &self.ac
    }

    /// Actor-critic parameters (flat, visiting order).
    pub fn actor_params(&self) -> &[Vec<f32>] {
        &self.ac_params
    }

    /// The actor-critic to export: the mean of its parameters over the averaged updates
    /// (`average_updates`), or the current network before the first of them.
    pub fn policy_net(&self) -> ActorCritic {
        let (sums, count) = &self.average;
        if *count == 0 {
            return self.ac.clone();
        }
        let k = *count as f32;
        let mean: Vec<Vec<f32>> = sums
            .iter()
            .map(|s| s.iter().map(|v| v / k).collect())
            .collect();
        net::load(self.ac.clone(), &mean)
    }

    /// Cost critic parameters (flat, visiting order).
    pub fn cost_params(&self) -> &[Vec<f32>] {
        &self.cost_params
    }

    /// Finished episodes, most recent last (at most 100).
    pub fn recent_episodes(&self) -> &VecDeque<EpisodeStat> {
        &self.episodes
    }

    fn mean_cost_window(&self) -> Option<f64> {
        let w = self.cfg.lagrange.window.min(self.episodes.len());
        if w == 0 {
            return None;
        }
        Some(
            self.episodes
                .iter()
                .rev()
                .take(w)
                .map(|e| e.cost)
                .sum::<f64>()
                / w as f64,
        )
    }

    /// One update: a rollout of `rollout_len` steps in every env, then lambda, then the PPO epochs.
    pub fn update(&mut self) -> Result<CurveRow, TrainError> {
        let t_start = Instant::now();
        let cost = self.cfg.cost_at(self.steps);
        for slot in &mut self.slots {
            slot.env.set_cost(&cost)?;
        }
        let (rollout, last_obs, sim_s, act_s) = self.rollout()?;
        let t_learn = Instant::now();
        let cpu_learn = fastnet::cpu_seconds(CpuClock::Process);
        let e = self.cfg.ppo.num_envs;
        let t_len = self.cfg.ppo.rollout_len;
        // Bootstrap values V(s_T), V_c(s_T) with the state after the last step.
        let h_last: Vec<f32> = self
            .slots
            .iter()
            .flat_map(|s| s.state.hidden.iter().copied())
            .collect();
        let masks_last: Vec<f32> = self.slots.iter().map(|s| s.state.mask).collect();
        let (_, last_v, last_cv, _) = self.act_batch(&last_obs, &h_last, &masks_last);
        // GAE per env, reward and cost (F.2 step 3).
        let n = e * t_len;
        let (mut adv_r, mut ret_r) = (vec![0.0; n], vec![0.0; n]);
        let (mut adv_c, mut ret_c) = (vec![0.0; n], vec![0.0; n]);
        let p = &self.cfg.ppo;
        for env in 0..e {
            let col = |v: &[f64]| (0..t_len).map(|t| v[t * e + env]).collect::<Vec<f64>>();
            let dones: Vec<bool> = (0..t_len).map(|t| rollout.dones[t * e + env]).collect();
            let (mut a, mut r) = (vec![0.0; t_len], vec![0.0; t_len]);
            ppo::gae(
                &col(&rollout.rewards),
                &col(&rollout.values),
                &dones,
                last_v[env],
                p.gamma,
                p.gae_lambda,
                &mut a,
                &mut r,
            );
            let (mut ac, mut rc) = (vec![0.0; t_len], vec![0.0; t_len]);
            ppo::gae(
                &col(&rollout.costs),
                &col(&rollout.cvalues),
                &dones,
                last_cv[env],
                p.gamma,
                p.gae_lambda,
                &mut ac,
                &mut rc,
            );
            for t in 0..t_len {
                adv_r[t * e + env] = a[t];
                ret_r[t * e + env] = r[t];
                adv_c[t * e + env] = ac[t];
                ret_c[t * e + env] = rc[t];
            }
        }
        // Lambda first (F.2 step 5.1), on the mean cost of recent finished episodes.
        if self.cfg.variant.constrained() {
            let jc = self.mean_cost_window();
            self.lagrange.update(jc, self.cfg.lagrange.cost_limit);
        }
        ppo::normalise(&mut adv_r);
        ppo::normalise(&mut adv_c);
        let lambda = self.lagrange.value;
        let adv: Vec<f64> = adv_r
            .iter()
            .zip(&adv_c)
            .map(|(&r, &c)| ppo::combined_advantage(r, c, lambda))
            .collect();
        let epochs = self.cfg.epochs_at(self.steps);
        let (losses, first_epoch, last_epoch) =
            self.ppo_epochs(epochs, &rollout, &adv, &ret_r, &ret_c)?;
        let learn_s = t_learn.elapsed().as_secs_f64();
        let learn_cpu_s = fastnet::cpu_seconds(CpuClock::Process) - cpu_learn;
        self.update += 1;
        self.steps += n as u64;
        if self.update > self.cfg.average_start() {
            let (sums, count) = &mut self.average;
            if *count == 0 {
                *sums = self.ac_params.clone();
            } else {
                for (s, p) in sums.iter_mut().zip(&self.ac_params) {
                    s.iter_mut().zip(p).for_each(|(s, p)| *s += p);
                }
            }
            *count += 1;
        }
        let mut row = self.curve_row(
            losses,
            n as f64 / t_start.elapsed().as_secs_f64(),
            sim_s,
            act_s,
            learn_s,
        );
        row.first_epoch = [first_epoch[0], first_epoch[1], first_epoch[2]];
        row.last_epoch = [last_epoch[0], last_epoch[1], last_epoch[2]];
        row.imitation_fit = [first_epoch[3], last_epoch[3]];
        row.learn_cpu_s = learn_cpu_s;
        row.learn_gflop = epochs as f64
            * fastnet::learn_flops(&self.cfg.net, &rollout.obs, self.learner == Learner::Burn)
            / 1e9;
        self.curves.push(row.clone());
        Ok(row)
    }

    fn curve_row(
        &self,
        losses: [f64; 6],
        steps_per_s: f64,
        sim_s: f64,
        act_s: f64,
        learn_s: f64,
    ) -> CurveRow {
        let k = self.episodes.len().max(1) as f64;
        let frac = |o: Outcome| self.episodes.iter().filter(|e| e.outcome == o).count() as f64 / k;
        let mean = |f: fn(&EpisodeStat) -> f64| self.episodes.iter().map(f).sum::<f64>() / k;
        CurveRow {
            update: self.update,
            steps: self.steps,
            wall_s: self.wall_offset_s + self.started.elapsed().as_secs_f64(),
            reward: mean(|e| e.reward),
            cost: mean(|e| e.cost),
            intrusion: mean(|e| e.intrusion),
            cost_limit: self.cfg.lagrange.cost_limit,
            lambda: self.lagrange.value,
            sr: frac(Outcome::Success),
            cr: frac(Outcome::Collision),
            tr: frac(Outcome::Timeout),
            episodes: self.episodes_total,
            policy_loss: losses[0],
            value_loss: losses[1],
            cost_value_loss: losses[2],
            grad_norm: losses[3],
            approx_kl: losses[4],
            imitation_loss: losses[5],
            steps_per_s,
            sim_s,
            act_s,
            learn_s,
            learn_gflop: 0.0,
            learn_cpu_s: 0.0,
            first_epoch: [0.0; 3],
            last_epoch: [0.0; 3],
            imitation_fit: [0.0; 2],
        }
    }

    /// Policy inference for a batch of envs: returns (means, values, cost values, next states).
    fn act_batch(
        &self,
        obs: &[[f32; OBS_LEN]],
        hidden: &[f32],
        masks: &[f32],
    ) -> (Vec<[f64; 2]>, Vec<f64>, Vec<f64>, Vec<f32>) {
        let b = obs.len();
        let cfg = &self.cfg.net;
        let (mean, values, cvalues, h_next) = match self.learner {
            Learner::Fast => {
                fastnet::act(&self.ac_params, &self.cost_params, cfg, obs, hidden, masks)
            }
            Learner::Burn => self.burn_act(obs, hidden, masks),
        };
        let means = (0..b)
            .map(|i| [f64::from(mean[2 * i]), f64::from(mean[2 * i + 1])])
            .collect();
        let widen = |v: Vec<f32>| v.into_iter().map(f64::from).collect();
        (means, widen(values), widen(cvalues), h_next)
    }

    /// [`Self::act_batch`] by burn: (means, values, cost values, next states) as f32.
    fn burn_act(
        &self,
        obs: &[[f32; OBS_LEN]],
        hidden: &[f32],
        masks: &[f32],
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
        let b = obs.len();
        let ac = self.ac.valid();
        let cost = self.cost.valid();
        let device = Device::flex();
        let cfg = &self.cfg.net;
        let o = net::obs_tensor(obs, &device);
        let h = Tensor::<2>::from_data(TensorData::new(hidden.to_vec(), [b, cfg.gru]), &device);
        let m = Tensor::<2>::from_data(TensorData::new(masks.to_vec(), [b, 1]), &device);
        let h = h * m;
        let x = ac.trunk.features(cfg, o.clone());
        let h_next = ac.trunk.gru(cfg, x, h.clone());
        let heads = ac.heads(h_next.clone());
        // The cost critic runs on the actor's state (E "Cost critic"); its own next state is
        // discarded.
        let xc = cost.trunk.features(cfg, o);
        let hc = cost.trunk.gru(cfg, xc, h);
        let cv = cost.value(hc);
        let to_vec = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().unwrap_or_default();
        (
            to_vec(heads.mean),
            to_vec(heads.value),
            to_vec(cv),
            to_vec(h_next),
        )
    }

    fn rollout(&mut self) -> Result<RolloutOut, TrainError> {
        let e = self.cfg.ppo.num_envs;
        let t_len = self.cfg.ppo.rollout_len;
        let g = self.cfg.net.gru;
        let std = self.cfg.ppo.action_std;
        let mut ro = Rollout {
            obs: Vec::with_capacity(e * t_len),
            masks: Vec::with_capacity(e * t_len),
            actions: Vec::with_capacity(e * t_len),
            logp: Vec::with_capacity(e * t_len),
            values: Vec::with_capacity(e * t_len),
            cvalues: Vec::with_capacity(e * t_len),
            rewards: Vec::with_capacity(e * t_len),
            costs: Vec::with_capacity(e * t_len),
            dones: Vec::with_capacity(e * t_len),
            expert: Vec::with_capacity(e * t_len),
            expert_weight: Vec::with_capacity(e * t_len),
            h0: self
                .slots
                .iter()
                .flat_map(|s| s.state.hidden.iter().copied())
                .collect(),
        };
        let (mut sim_s, mut act_s) = (0.0, 0.0);
        let cfg = self.cfg.clone();
        let label = cfg.imitation.weight(self.steps) > 0.0;
        let seed = cfg.seed_at(self.steps);
        for _ in 0..t_len {
            let t0 = Instant::now();
            let obs: Vec<[f32; OBS_LEN]> = self
                .slots
                .iter()
                .map(|s| s.env.observation().as_flat())
                .collect();
            let hidden: Vec<f32> = self
                .slots
                .iter()
                .flat_map(|s| s.state.hidden.iter().copied())
                .collect();
            let masks: Vec<f32> = self.slots.iter().map(|s| s.state.mask).collect();
            let (means, values, cvalues, h_next) = self.act_batch(&obs, &hidden, &masks);
            act_s += t0.elapsed().as_secs_f64();
            let t1 = Instant::now();
            let results: Vec<StepResult> = self
                .slots
                .par_iter_mut()
                .enumerate()
                .map(|(i, slot)| {
                    slot.state
                        .hidden
                        .copy_from_slice(&h_next[i * g..(i + 1) * g]);
                    step_slot(slot, &cfg, i, means[i], std, label, seed)
                })
                .collect::<Result<_, _>>()?;
            sim_s += t1.elapsed().as_secs_f64();
            for (i, r) in results.into_iter().enumerate() {
                ro.obs.push(obs[i]);
                ro.masks.push(masks[i]);
                ro.actions.push(r.action);
                ro.logp.push(r.logp);
                ro.values.push(values[i]);
                ro.cvalues.push(cvalues[i]);
                ro.rewards.push(r.reward);
                ro.costs.push(r.cost);
                ro.dones.push(r.finished.is_some());
                ro.expert.push(r.expert);
                ro.expert_weight.push(r.expert_weight);
                if let Some(stat) = r.finished {
                    self.episodes.push_back(stat);
                    self.episodes_total += 1;
                    if self.episodes.len() > STATS_WINDOW {
                        self.episodes.pop_front();
                    }
                }
            }
        }
        let last_obs = self
            .slots
            .iter()
            .map(|s| s.env.observation().as_flat())
            .collect();
        Ok((ro, last_obs, sim_s, act_s))
    }

    /// `epochs` PPO epochs (F.2 step 5). Returns mean [policy loss, value loss, cost value loss,
    /// grad norm, approx KL, imitation loss], and the first and last epochs' mean [policy, value,
    /// cost value, imitation] loss.
    fn ppo_epochs(
        &mut self,
        epochs: usize,
        ro: &Rollout,
        adv: &[f64],
        ret_r: &[f64],
        ret_c: &[f64],
    ) -> Result<([f64; 6], EpochLoss, EpochLoss), TrainError> {
        let p = self.cfg.ppo.clone();
        let net_cfg = self.cfg.net;
        let e = p.num_envs;
        let t_len = p.rollout_len;
        let per = e / p.minibatches;
        let g = net_cfg.gru;
        let mut sums = [0.0f64; 6];
        let coefs = LossCoefs {
            clip: p.clip as f32,
            value_coef: p.value_coef as f32,
            cost_value_coef: p.cost_value_coef as f32,
            action_std: p.action_std as f32,
            imitation: self.cfg.imitation.weight(self.steps) as f32,
        };
        let handover = self.cfg.imitation.handover_steps;
        if handover > 0 && handover == self.steps {
            self.ac_adam.restart();
        }
        self.ac_adam.lr = p.lr_at(self.steps, self.cfg.lr_schedule_steps());
        let mut count = 0.0f64;
        let mut order: Vec<usize> = (0..e).collect();
        let mut epoch_means = Vec::with_capacity(epochs);
        for _ in 0..epochs {
            let mut epoch = [0.0f64; 4];
            order.shuffle(&mut self.rng);
            for mb in order.chunks(per) {
                let idx: Vec<usize> = (0..t_len)
                    .flat_map(|t| mb.iter().map(move |&env| t * e + env))
                    .collect();
                let f32s = |v: &[f64]| idx.iter().map(|&i| v[i] as f32).collect::<Vec<_>>();
                let pairs = |v: &[[f64; 2]]| {
                    idx.iter()
                        .map(|&i| [v[i][0] as f32, v[i][1] as f32])
                        .collect::<Vec<_>>()
                };
                let batch = MiniBatch {
                    obs: idx.iter().map(|&i| ro.obs[i]).collect(),
                    h0: mb
                        .iter()
                        .flat_map(|&env| ro.h0[env * g..(env + 1) * g].iter().copied())
                        .collect(),
                    masks: idx.iter().map(|&i| ro.masks[i]).collect(),
                    steps: t_len,
                    actions: pairs(&ro.actions),
                    old_logp: f32s(&ro.logp),
                    old_values: f32s(&ro.values),
                    advantages: f32s(adv),
                    returns: f32s(ret_r),
                    cost_returns: f32s(ret_c),
                    expert: idx
                        .iter()
                        .map(|&i| ro.expert[i].map(|v| v.map(|x| x as f32)))
                        .collect(),
                    expert_weight: f32s(&ro.expert_weight),
                };
                let mut out = match self.learner {
                    Learner::Fast => learn::fast_step(
                        &self.ac_params,
                        &self.cost_params,
                        &net_cfg,
                        &batch,
                        &coefs,
                    ),
                    Learner::Burn => learn::burn_step(
                        &self.ac,
                        &self.cost,
                        &net_cfg,
                        &batch,
                        &coefs,
                        &self.device,
                    ),
                };
                if !out.loss.is_finite() {
                    return Err(TrainError::NonFinite {
                        update: self.update,
                        what: "loss",
                    });
                }
                let norm = ppo::clip_global_norm(&mut out.ac_grads, p.max_grad_norm);
                ppo::clip_global_norm(&mut out.cost_grads, p.cost_max_grad_norm);
                if !norm.is_finite() {
                    return Err(TrainError::NonFinite {
                        update: self.update,
                        what: "gradient norm",
                    });
                }
                self.ac_adam.step(&mut self.ac_params, &out.ac_grads);
                self.cost_adam.step(&mut self.cost_params, &out.cost_grads);
                if self.learner == Learner::Burn {
                    self.load_modules();
                }
                let l = [out.policy, out.value, out.cost_value, out.imitation];
                for k in 0..4 {
                    epoch[k] += l[k] / p.minibatches as f64;
                }
                // [policy, value, cost value, grad norm, KL, imitation]
                for (sum, v) in sums.iter_mut().zip([l[0], l[1], l[2], norm, out.kl, l[3]]) {
                    *sum += v;
                }
                count += 1.0;
            }
            epoch_means.push(epoch);
        }
        if self.learner == Learner::Fast {
            self.load_modules();
        }
        let first = epoch_means.first().copied().unwrap_or_default();
        let last = epoch_means.last().copied().unwrap_or_default();
        Ok((sums.map(|s| s / count.max(1.0)), first, last))
    }

    /// Copies the flat parameters into the burn modules (the export's and burn's learner's).
    fn load_modules(&mut self) {
        self.ac = net::load(self.ac.clone(), &self.ac_params);
        self.cost = net::load(self.cost.clone(), &self.cost_params);
    }

    /// Writes a checkpoint into `dir` (`checkpoint.toml` + `weights.bin`, replaced atomically).
    /// TOML, because its float parsing is exact: a resumed run must get every bit back.
    pub fn save(&self, dir: &Path) -> Result<(), TrainError> {
        std::fs::create_dir_all(dir).map_err(|e| ckpt_err(dir, e))?;
        let tensors: Vec<&Vec<f32>> = self
            .ac_params
            .iter()
            .chain(&self.cost_params)
            .chain(&self.ac_adam.m)
            .chain(&self.ac_adam.v)
            .chain(&self.cost_adam.m)
            .chain(&self.cost_adam.v)
            .chain(&self.average.0)
            .collect();
        let meta = CheckpointMeta {
            config: self.cfg.clone(),
            update: self.update,
            steps: self.steps,
            lagrange: self.lagrange.clone(),
            rng: RngState::of(&self.rng),
            slots: self
                .slots
                .iter()
                .map(|s| SlotState {
                    rng: RngState::of(&s.rng),
                    ..s.state.clone()
                })
                .collect(),
            episodes: self.episodes.clone(),
            episodes_total: self.episodes_total,
            curves: self.curves.clone(),
            ac_adam_t: self.ac_adam.t,
            cost_adam_t: self.cost_adam.t,
            tensor_sizes: tensors.iter().map(|t| t.len()).collect(),
            averaged: self.average.1,
        };
        let mut bytes = Vec::with_capacity(tensors.iter().map(|t| t.len() * 4).sum());
        for t in tensors {
            for v in t {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        let w = dir.join("weights.bin");
        let m = dir.join(CHECKPOINT_FILE);
        let text = toml::to_string(&meta).map_err(|e| ckpt_err(&m, e))?;
        write_atomic(&w, &bytes)?;
        write_atomic(&m, text.as_bytes())?;
        Ok(())
    }

    /// Reads the checkpoint in `dir`: its metadata and its tensors, in the order `save` wrote them.
    fn read_checkpoint(dir: &Path) -> Result<(CheckpointMeta, Vec<Vec<f32>>), TrainError> {
        let m = dir.join(CHECKPOINT_FILE);
        let w = dir.join("weights.bin");
        let legacy = dir.join("checkpoint.json");
        let meta: CheckpointMeta = if !m.exists() && legacy.exists() {
            // Early runs wrote JSON; its float parsing may be off by an ulp, so such a resume
            // continues the run but is not bit-exact.
            let text = std::fs::read(&legacy).map_err(|e| ckpt_err(&legacy, e))?;
            serde_json::from_slice(&text).map_err(|e| ckpt_err(&legacy, e))?
        } else {
            let text = std::fs::read_to_string(&m).map_err(|e| ckpt_err(&m, e))?;
            toml::from_str(&text).map_err(|e| ckpt_err(&m, e))?
        };
        let bytes = std::fs::read(&w).map_err(|e| ckpt_err(&w, e))?;
        let total: usize = meta.tensor_sizes.iter().sum();
        if bytes.len() != total * 4 {
            return Err(ckpt_err(
                &w,
                format!("{} bytes, expected {}", bytes.len(), total * 4),
            ));
        }
        let mut tensors = Vec::with_capacity(meta.tensor_sizes.len());
        let mut at = 0;
        for &n in &meta.tensor_sizes {
            let v: Vec<f32> = bytes[at..at + 4 * n]
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            at += 4 * n;
            tensors.push(v);
        }
        Ok((meta, tensors))
    }

    /// Loads the networks' parameters, actor-critic then cost critic, into this trainer.
    fn load_params(&mut self, w: &Path, params: Vec<Vec<f32>>) -> Result<(), TrainError> {
        let sizes = |v: &[Vec<f32>]| v.iter().map(Vec::len).collect::<Vec<_>>();
        let mut expected = sizes(&self.ac_params);
        expected.extend(sizes(&self.cost_params));
        if sizes(&params) != expected {
            return Err(ckpt_err(w, "tensor sizes do not match the network"));
        }
        let mut params = params;
        self.cost_params = params.split_off(self.ac_params.len());
        self.ac_params = params;
        self.load_modules();
        Ok(())
    }

    /// A new run of `cfg` whose networks start from the weights of the checkpoint in `dir`
    /// (fine-tuning; the network config must be the same). Optimisers, lambda, RNGs, statistics
    /// and episodes start fresh, as in [`Trainer::new`].
    pub fn init_from(cfg: &TrainConfig, dir: &Path) -> Result<Self, TrainError> {
        let (meta, mut tensors) = Self::read_checkpoint(dir)?;
        if meta.config.net != cfg.net {
            return Err(ckpt_err(
                dir,
                "its network config differs from this run's ([net])",
            ));
        }
        let mut t = Self::new(cfg)?;
        tensors.truncate(t.ac_params.len() + t.cost_params.len());
        t.load_params(&dir.join("weights.bin"), tensors)?;
        Ok(t)
    }

    /// Resumes the run saved in `dir`: the networks, optimisers, lambda, RNGs, statistics and every
    /// env's episode (replayed from its seed and actions) are as they were.
    pub fn resume(dir: &Path) -> Result<Self, TrainError> {
        let m = dir.join(CHECKPOINT_FILE);
        let w = dir.join("weights.bin");
        let (meta, mut tensors) = Self::read_checkpoint(dir)?;
        let mut t = Self::new(&meta.config)?;
        let (na, nc) = (t.ac_params.len(), t.cost_params.len());
        let expected = 3 * (na + nc) + if meta.averaged > 0 { na } else { 0 };
        if tensors.len() != expected {
            return Err(ckpt_err(
                &w,
                format!(
                    "{} tensors, expected {expected} for this network",
                    tensors.len()
                ),
            ));
        }
        let mut moments = tensors.split_off(na + nc).into_iter();
        t.load_params(&w, tensors)?;
        let mut take = |k: usize| (&mut moments).take(k).collect::<Vec<_>>();
        t.ac_adam.m = take(na);
        t.ac_adam.v = take(na);
        t.cost_adam.m = take(nc);
        t.cost_adam.v = take(nc);
        t.average = (take(na), meta.averaged);
        t.ac_adam.t = meta.ac_adam_t;
        t.cost_adam.t = meta.cost_adam_t;
        t.update = meta.update;
        t.steps = meta.steps;
        t.lagrange = meta.lagrange;
        t.rng = meta.rng.restore().map_err(|e| ckpt_err(&m, e))?;
        t.episodes = meta.episodes;
        t.episodes_total = meta.episodes_total;
        t.wall_offset_s = meta.curves.last().map_or(0.0, |c| c.wall_s);
        t.curves = meta.curves;
        if meta.slots.len() != t.slots.len() {
            return Err(ckpt_err(&m, "env count does not match the config"));
        }
        for (slot, state) in t.slots.iter_mut().zip(meta.slots) {
            slot.rng = state.rng.restore().map_err(|e| ckpt_err(&m, e))?;
            slot.env.reset(state.episode_seed)?;
            for a in &state.actions {
                slot.env.step(Vector2::new(a[0], a[1]))?;
            }
            slot.state = state;
        }
        Ok(t)
    }
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(|e| ckpt_err(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| ckpt_err(path, e))
}

/// A rollout, the observations after its last step, and its sim and act seconds.
type RolloutOut = (Rollout, Vec<[f32; OBS_LEN]>, f64, f64);

struct StepResult {
    action: [f64; 2],
    expert: [[f64; 2]; 2],
    expert_weight: f64,
    logp: f64,
    reward: f64,
    cost: f64,
    finished: Option<EpisodeStat>,
}

/// Starts env `env`'s next episode, drawn from `seed` ([`training_seed`]).
fn start_episode(
    slot: &mut Slot,
    cfg: &TrainConfig,
    env: usize,
    seed: u64,
) -> Result<(), sonic_models::Error> {
    let k = slot.state.episodes_started;
    slot.state.episode_seed = training_seed(seed, cfg.ppo.num_envs, env, k);
    slot.state.episodes_started += 1;
    slot.state.actions.clear();
    slot.state.reward = 0.0;
    slot.state.cost = 0.0;
    slot.state.intrusion = 0.0;
    slot.state.mask = 0.0;
    slot.env.reset(slot.state.episode_seed)?;
    if let Some(e) = slot.expert.as_mut() {
        e.reset();
    }
    Ok(())
}

/// The surface distance from the robot to the nearest visible human (infinite with none).
fn nearest_surface_m(world: &World) -> f64 {
    let robot = world.robot();
    world
        .humans()
        .iter()
        .filter(|h| h.visible)
        .map(|h| (h.pos - robot.pos).norm() - h.radius_m - robot.radius_m)
        .fold(f64::INFINITY, f64::min)
}

/// Samples an action around `mean`, steps the env, and resets it when the episode ends; with
/// `label`, the expert's two choices at the state before the step and its imitation weight come
/// back too.
fn step_slot(
    slot: &mut Slot,
    cfg: &TrainConfig,
    env: usize,
    mean: [f64; 2],
    std: f64,
    label: bool,
    seed: u64,
) -> Result<StepResult, sonic_models::Error> {
    let noise: [f64; 2] = [
        StandardNormal.sample(&mut slot.rng),
        StandardNormal.sample(&mut slot.rng),
    ];
    let action = [mean[0] + std * noise[0], mean[1] + std * noise[1]];
    // The log-prob is that of the unclipped sample (E "Action distribution"); the world clips.
    let logp = ppo::gaussian_log_prob(&action, &mean, std);
    let (expert, expert_weight) = match slot.expert.as_mut().filter(|_| label) {
        Some(e) => {
            let world = slot.env.world();
            let choices = e.choices(world, cfg.imitation.second_choice_steps);
            let weight = cfg.imitation.state_weight(nearest_surface_m(world));
            (choices.map(|v| [v.x, v.y]), weight)
        }
        None => ([[0.0; 2]; 2], 1.0),
    };
    let out = slot.env.step(Vector2::new(action[0], action[1]))?;
    slot.state.actions.push(action);
    slot.state.mask = 1.0;
    let intrusion = out.cost;
    let cost = match cfg.variant {
        Variant::CrlCollision => {
            if out.event == Event::Collision {
                1.0
            } else {
                0.0
            }
        }
        _ => intrusion,
    };
    let reward = match cfg.variant {
        Variant::RlAciPenalty => out.reward - cfg.penalty_coef * intrusion,
        _ => out.reward,
    };
    slot.state.reward += reward;
    slot.state.cost += cost;
    slot.state.intrusion += intrusion;
    let finished = out.done.then(|| {
        let outcome = match out.event {
            Event::Collision => Outcome::Collision,
            Event::ReachGoal => Outcome::Success,
            _ => Outcome::Timeout,
        };
        EpisodeStat {
            reward: slot.state.reward,
            cost: slot.state.cost,
            intrusion: slot.state.intrusion,
            length: slot.state.actions.len() as u32,
            outcome,
        }
    });
    if finished.is_some() {
        start_episode(slot, cfg, env, seed)?;
    }
    Ok(StepResult {
        action,
        expert,
        expert_weight,
        logp,
        reward,
        cost,
        finished,
    })
}
