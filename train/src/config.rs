//! Training configuration (sonic-reference F.1): every hyper-parameter, with the paper's values
//! in [`TrainConfig::paper`] and the defaults tuned for 2 CPU cores in [`TrainConfig::default`].

use serde::{Deserialize, Serialize};
use sonic_models::cost::CostConfig;
use sonic_sim::oracle::OracleRobot;
use sonic_sim::policy::{OrcaRobot, RobotPolicy};
use sonic_sim::sonic_env::SonicEnvConfig;

use crate::net::NetConfig;

/// A configuration value that is not allowed: names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid training config `{field}`: {value} (expected {expected})")]
pub struct ConfigError {
    /// Dotted field name.
    pub field: &'static str,
    /// The value given.
    pub value: String,
    /// What is allowed.
    pub expected: String,
}

pub(crate) fn bad(
    field: &'static str,
    value: impl ToString,
    expected: impl Into<String>,
) -> ConfigError {
    ConfigError {
        field,
        value: value.to_string(),
        expected: expected.into(),
    }
}

/// The paper's ablations (Table I) as training variants.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// RL without ACI inputs: DtACI score slots are 0; no cost, no constraint.
    RlNoAci,
    /// RL with ACI inputs; no cost, no constraint.
    RlAci,
    /// RL with ACI inputs and the intrusion cost as a fixed reward penalty (`penalty_coef`).
    RlAciPenalty,
    /// PPO-Lagrangian constraining collisions: the cost is 1 at a collision, ACI inputs on.
    CrlCollision,
    /// SoNIC: ACI inputs and PPO-Lagrangian on the spatial-relaxation intrusion cost (C.2).
    Sonic,
}

impl Variant {
    /// Name in files and metadata.
    pub fn name(self) -> &'static str {
        match self {
            Variant::RlNoAci => "rl-no-aci",
            Variant::RlAci => "rl-aci",
            Variant::RlAciPenalty => "rl-aci-penalty",
            Variant::CrlCollision => "crl-collision",
            Variant::Sonic => "sonic",
        }
    }

    /// Parses a name.
    pub fn from_name(name: &str) -> Option<Self> {
        [
            Variant::RlNoAci,
            Variant::RlAci,
            Variant::RlAciPenalty,
            Variant::CrlCollision,
            Variant::Sonic,
        ]
        .into_iter()
        .find(|v| v.name() == name)
    }

    /// The policy sees the DtACI radii.
    pub fn aci_inputs(self) -> bool {
        self != Variant::RlNoAci
    }

    /// The Lagrange multiplier is learned (constrained RL).
    pub fn constrained(self) -> bool {
        matches!(self, Variant::CrlCollision | Variant::Sonic)
    }
}

/// PPO-Lagrangian hyper-parameters (F.1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Parallel environments (F.1: 128).
    pub num_envs: usize,
    /// Rollout length per update (F.1: 30).
    pub rollout_len: usize,
    /// PPO epochs per update (F.1: 5).
    pub epochs: usize,
    /// Mini-batches per epoch, each a group of whole env sequences (F.1: 32).
    pub minibatches: usize,
    /// Actor-critic learning rate (F.1: 3e-5).
    pub lr: f64,
    /// Actor-critic learning rate at the run's last step (or at the imitation handover), reached
    /// linearly from `lr` (absent: `lr` throughout, as in F.1).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lr_final: Option<f64>,
    /// Cost critic learning rate (F.1: 1.5e-5).
    pub cost_lr: f64,
    /// Adam epsilon (F.1: 1e-5).
    pub adam_eps: f64,
    /// Clip range of the ratio and of the value (F.1: 0.08).
    pub clip: f64,
    /// Value loss coefficient (F.1: 0.5).
    pub value_coef: f64,
    /// Cost value loss coefficient (F.1: 1).
    pub cost_value_coef: f64,
    /// Global gradient-norm clip of the actor-critic (F.1: 0.5).
    pub max_grad_norm: f64,
    /// Global gradient-norm clip of the cost critic (the reference does not clip it, J.15; 0 = off).
    pub cost_max_grad_norm: f64,
    /// Discount (F.1: 0.99).
    pub gamma: f64,
    /// GAE lambda (F.1: 0.95).
    pub gae_lambda: f64,
    /// Constant action standard deviation (E: 1).
    pub action_std: f64,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self::paper()
    }
}

impl PpoConfig {
    /// The actor-critic learning rate after `steps` of a run of `total_steps`.
    pub fn lr_at(&self, steps: u64, total_steps: u64) -> f64 {
        let done = (steps as f64 / total_steps.max(1) as f64).min(1.0);
        self.lr_final
            .map_or(self.lr, |last| self.lr + (last - self.lr) * done)
    }

    /// The reference's values (F.1).
    pub fn paper() -> Self {
        Self {
            num_envs: 128,
            rollout_len: 30,
            epochs: 5,
            minibatches: 32,
            lr: 3e-5,
            lr_final: None,
            cost_lr: 1.5e-5,
            adam_eps: 1e-5,
            clip: 0.08,
            value_coef: 0.5,
            cost_value_coef: 1.0,
            max_grad_norm: 0.5,
            cost_max_grad_norm: 0.0,
            gamma: 0.99,
            gae_lambda: 0.95,
            action_std: 1.0,
        }
    }
}

/// Lagrange multiplier settings (F.3, Part 1a "CRL").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LagrangeConfig {
    /// Initial multiplier (0.1).
    pub init: f64,
    /// Adam learning rate of the multiplier (1.6e-3).
    pub lr: f64,
    /// Cost limit d_C per episode (0.4).
    pub cost_limit: f64,
    /// Episodes whose mean cost J_c drives the update (the reference's 32-deque).
    pub window: usize,
}

impl Default for LagrangeConfig {
    fn default() -> Self {
        Self {
            init: 0.1,
            lr: 1.6e-3,
            cost_limit: 0.4,
            window: 32,
        }
    }
}

/// The expert that labels the visited states.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Expert {
    /// No guidance (the paper).
    None,
    /// The ORCA robot on the true current crowd (`sonic_sim::policy::OrcaRobot`).
    Orca,
    /// The privileged teacher, which plans on the crowd's true future and prefers ORCA's velocity
    /// where that is safe (`sonic_sim::oracle::OracleRobot::teacher`).
    Oracle,
    /// The same teacher planning on the constant-velocity future of the visible humans: labels
    /// that depend only on what the student observes
    /// (`sonic_sim::oracle::OracleRobot::constant_velocity_teacher`).
    CvTeacher,
}

impl Expert {
    /// The expert's robot policy (none without an expert).
    pub fn robot(self) -> Option<Box<dyn RobotPolicy>> {
        match self {
            Expert::None => None,
            Expert::Orca => Some(Box::new(OrcaRobot::default())),
            Expert::Oracle => Some(Box::new(OracleRobot::teacher())),
            Expert::CvTeacher => Some(Box::new(OracleRobot::constant_velocity_teacher())),
        }
    }
}

/// Guidance by an expert (our addition to the paper, off in its preset): at every state the
/// policy visits, the expert's velocity labels it, and `coef x |mean - expert|^2` joins the PPO
/// loss with a weight falling linearly to 0 at `decay_steps`. The rollouts stay on-policy, so PPO
/// and the Lagrangian are unchanged (labels on visited states, as DAgger collects them); the
/// expert only shortens the search that 2e7 steps do in the reference.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImitationConfig {
    /// Expert policy.
    pub expert: Expert,
    /// Initial weight of the imitation loss.
    pub coef: f64,
    /// Environment steps after which the weight is 0.
    pub decay_steps: u64,
    /// Extra weight of a state's imitation term where a visible person is close: the term is
    /// scaled by 1 + `near_weight` x (1 - d / `near_m`) for the nearest surface distance d below
    /// `near_m` (most labelled states are open ground, where any fit drives well).
    pub near_weight: f64,
    /// Surface distance below which a person raises the weight.
    pub near_m: f64,
    /// Arrival steps within which the expert's second choice, another way round a person, is a
    /// label too (`sonic_sim::oracle::constant_velocity_choices`; 0: the first choice only). A
    /// state's imitation term is the distance to the nearer of the two.
    pub second_choice_steps: f64,
    /// Environment steps after which imitation hands the run over to PPO-Lagrangian (0: no
    /// handover; a multiple of the steps per update): from there on the imitation weight is
    /// `handover_coef`, the actor-critic's learning-rate schedule has ended (it reaches
    /// `ppo.lr_final` here instead of at the run's last step, then holds) and its Adam moments
    /// restart, as a fine-tune's do, since its loss has changed scale. Lambda goes on.
    pub handover_steps: u64,
    /// Imitation weight after the handover.
    pub handover_coef: f64,
    /// Environment steps after which the imitation weight is 0 (0: never; a multiple of the
    /// steps per update after the handover): PPO-Lagrangian alone from there on, with the
    /// optimisers and the learning rate going on as they were.
    pub release_steps: u64,
    /// PPO epochs per update from `release_steps` on (0: `ppo.epochs`). PPO-Lagrangian's steps
    /// are smaller with fewer.
    pub release_epochs: usize,
    /// Predicted steps the intrusion cost considers from `release_steps` on (absent: the env's
    /// `perception.cost.considered_steps` throughout).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub release_cost_steps: Option<usize>,
    /// Seed of the training episodes that start from `release_steps` on (absent: `seed`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub release_seed: Option<u64>,
}

impl Default for ImitationConfig {
    fn default() -> Self {
        Self {
            expert: Expert::None,
            coef: 0.0,
            decay_steps: 0,
            near_weight: 0.0,
            near_m: 1.0,
            second_choice_steps: 0.0,
            handover_steps: 0,
            handover_coef: 0.0,
            release_steps: 0,
            release_epochs: 0,
            release_cost_steps: None,
            release_seed: None,
        }
    }
}

impl ImitationConfig {
    /// The weight of the imitation loss after `steps` environment steps (0 without an expert).
    pub fn weight(&self, steps: u64) -> f64 {
        if self.expert == Expert::None || self.released(steps) {
            0.0
        } else if self.handover_steps > 0 && steps >= self.handover_steps {
            self.handover_coef
        } else if steps >= self.decay_steps {
            0.0
        } else {
            self.coef * (1.0 - steps as f64 / self.decay_steps as f64)
        }
    }

    /// Whether the run has been released to PPO-Lagrangian alone after `steps` environment steps.
    pub fn released(&self, steps: u64) -> bool {
        self.release_steps > 0 && steps >= self.release_steps
    }

    /// The weight of one state's imitation term, the nearest visible person `surface_m` away.
    pub fn state_weight(&self, surface_m: f64) -> f64 {
        1.0 + self.near_weight * (1.0 - surface_m / self.near_m).clamp(0.0, 1.0)
    }
}

/// A whole training run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Network preset name (`paper` or `compact`); `net` holds its sizes.
    pub preset: String,
    /// Layer sizes.
    pub net: NetConfig,
    /// Ablation variant.
    pub variant: Variant,
    /// Seed of the network init, the action noise and the training episodes.
    pub seed: u64,
    /// Environment steps to train (F.1: 2e7).
    pub total_steps: u64,
    /// Fixed reward penalty per unit of cost for `rl-aci-penalty`.
    pub penalty_coef: f64,
    /// PPO settings.
    pub ppo: PpoConfig,
    /// Lagrange settings.
    pub lagrange: LagrangeConfig,
    /// Expert guidance (not in the paper; `none` there).
    pub imitation: ImitationConfig,
    /// Save a checkpoint every this many updates (F.1: 200).
    pub checkpoint_every: u64,
    /// The exported policy is the mean of the actor-critic's parameters after each of the run's
    /// last this many updates (all of them in a shorter run; 0: the last update's parameters
    /// alone, as in F). Not in the paper.
    #[serde(default)]
    pub average_updates: u64,
    /// The environment (world + perception). Training uses the training-phase danger test
    /// (`ground_truth_futures = false`, A.8) and seeds below 2^32.
    pub env: SonicEnvConfig,
}

impl Default for TrainConfig {
    /// Tuned for 2 CPU cores (docs/training.md): the compact network, 64 envs x 64 steps (learning
    /// is bound by the per-op cost of small batches: 64 envs give 2.4x the steps/s of 16), 8 epochs
    /// of 4 mini-batches at lr 1e-3 falling linearly to 1e-4 over 1,474,560 steps, std 0.1, the
    /// reference's lambda learning rate, and cloning the constant-velocity teacher: imitation
    /// weight 1000, held, so that the imitation term leads the shared trunk while the value heads,
    /// the cost critic and lambda learn as in PPO-Lagrangian (session 4's recipe in one run, with
    /// session 5's lr schedule, and session 6's action std 0.1 and imitation weighted up to 5x
    /// within 1 m of a person). docs/training.md says why.
    fn default() -> Self {
        let mut env = SonicEnvConfig::default();
        env.world.ground_truth_futures = false;
        Self {
            preset: "compact".into(),
            net: NetConfig::COMPACT,
            variant: Variant::Sonic,
            seed: 42,
            total_steps: 1_474_560,
            penalty_coef: 1.0,
            ppo: PpoConfig {
                num_envs: 64,
                rollout_len: 64,
                epochs: 8,
                minibatches: 4,
                lr: 1e-3,
                lr_final: Some(1e-4),
                cost_lr: 3e-4,
                clip: 0.2,
                cost_max_grad_norm: 0.5,
                action_std: 0.1,
                ..PpoConfig::paper()
            },
            lagrange: LagrangeConfig::default(),
            imitation: ImitationConfig {
                expert: Expert::CvTeacher,
                coef: 1000.0,
                decay_steps: 1_000_000_000,
                near_weight: 4.0,
                near_m: 1.0,
                second_choice_steps: 1.0,
                ..ImitationConfig::default()
            },
            checkpoint_every: 20,
            average_updates: 80,
            env,
        }
    }
}

impl TrainConfig {
    /// The paper's run (F.1, E) with the `paper` network.
    pub fn paper() -> Self {
        let mut env = SonicEnvConfig::default();
        env.world.ground_truth_futures = false;
        Self {
            preset: "paper".into(),
            net: NetConfig::PAPER,
            variant: Variant::Sonic,
            seed: 42,
            total_steps: 20_000_000,
            penalty_coef: 1.0,
            ppo: PpoConfig::paper(),
            lagrange: LagrangeConfig::default(),
            imitation: ImitationConfig::default(),
            checkpoint_every: 200,
            average_updates: 0,
            env,
        }
    }

    /// This config with the fields of a TOML text overriding it, at every depth: what the text
    /// leaves out keeps this config's value (a partial `[ppo]` table does not fall back to other
    /// defaults).
    pub fn overlay(&self, text: &str) -> Result<Self, toml::de::Error> {
        let over: toml::Table = text.parse()?;
        let mut table = toml::Table::try_from(self).map_err(serde::de::Error::custom)?;
        sonic_sim::config::merge(&mut table, over);
        table.try_into()
    }

    /// Environment steps per update.
    pub fn steps_per_update(&self) -> u64 {
        (self.ppo.num_envs * self.ppo.rollout_len) as u64
    }

    /// Environment steps over which the actor-critic's learning rate falls from `ppo.lr` to
    /// `ppo.lr_final`: the whole run, or the steps before the handover.
    pub fn lr_schedule_steps(&self) -> u64 {
        match self.imitation.handover_steps {
            0 => self.total_steps,
            h => h,
        }
    }

    /// Seed of the training episodes that start in the update that starts after `steps`
    /// environment steps ([`crate::trainer::training_seed`]).
    pub fn seed_at(&self, steps: u64) -> u64 {
        match self.imitation.release_seed {
            Some(s) if self.imitation.released(steps) => s,
            _ => self.seed,
        }
    }

    /// The intrusion cost's settings in the update that starts after `steps` environment steps.
    pub fn cost_at(&self, steps: u64) -> CostConfig {
        let mut cost = self.env.perception.cost;
        if let Some(k) = self.imitation.release_cost_steps
            && self.imitation.released(steps)
        {
            cost.considered_steps = k;
        }
        cost
    }

    /// PPO epochs of the update that starts after `steps` environment steps.
    pub fn epochs_at(&self, steps: u64) -> usize {
        let im = &self.imitation;
        if im.released(steps) && im.release_epochs > 0 {
            im.release_epochs
        } else {
            self.ppo.epochs
        }
    }

    /// Number of updates for `total_steps`.
    pub fn num_updates(&self) -> u64 {
        self.total_steps / self.steps_per_update().max(1)
    }

    /// The update after which the exported weight average begins: it sums the updates after this
    /// one, the run's last `average_updates`.
    pub fn average_start(&self) -> u64 {
        self.num_updates().saturating_sub(self.average_updates)
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.net
            .validate()
            .map_err(|e| bad("net", format!("{:?}", self.net), e))?;
        let p = &self.ppo;
        if p.num_envs == 0 || p.num_envs > 4096 {
            return Err(bad("ppo.num_envs", p.num_envs, "1..=4096"));
        }
        if p.rollout_len == 0 || p.rollout_len > 1000 {
            return Err(bad("ppo.rollout_len", p.rollout_len, "1..=1000"));
        }
        if p.epochs == 0 {
            return Err(bad("ppo.epochs", p.epochs, "at least 1"));
        }
        if p.minibatches == 0 || !p.num_envs.is_multiple_of(p.minibatches) {
            return Err(bad(
                "ppo.minibatches",
                p.minibatches,
                format!("a divisor of num_envs {}", p.num_envs),
            ));
        }
        for (field, v, lo, hi) in [
            ("ppo.lr", p.lr, 0.0, 1.0),
            ("ppo.lr_final", p.lr_final.unwrap_or(p.lr), 0.0, 1.0),
            ("ppo.cost_lr", p.cost_lr, 0.0, 1.0),
            ("ppo.adam_eps", p.adam_eps, 1e-12, 1.0),
            ("ppo.clip", p.clip, 1e-4, 1.0),
            ("ppo.value_coef", p.value_coef, 0.0, 100.0),
            ("ppo.cost_value_coef", p.cost_value_coef, 0.0, 100.0),
            ("ppo.max_grad_norm", p.max_grad_norm, 0.0, 1e6),
            ("ppo.cost_max_grad_norm", p.cost_max_grad_norm, 0.0, 1e6),
            ("ppo.gamma", p.gamma, 0.0, 1.0),
            ("ppo.gae_lambda", p.gae_lambda, 0.0, 1.0),
            ("ppo.action_std", p.action_std, 1e-3, 10.0),
            ("lagrange.init", self.lagrange.init, 0.0, 1e6),
            ("lagrange.lr", self.lagrange.lr, 0.0, 10.0),
            ("lagrange.cost_limit", self.lagrange.cost_limit, 0.0, 1e6),
            ("penalty_coef", self.penalty_coef, 0.0, 1e6),
            ("imitation.coef", self.imitation.coef, 0.0, 1e6),
            (
                "imitation.handover_coef",
                self.imitation.handover_coef,
                0.0,
                1e6,
            ),
            (
                "imitation.near_weight",
                self.imitation.near_weight,
                0.0,
                1e6,
            ),
            ("imitation.near_m", self.imitation.near_m, 1e-3, 100.0),
            (
                "imitation.second_choice_steps",
                self.imitation.second_choice_steps,
                0.0,
                100.0,
            ),
        ] {
            if !(v.is_finite() && v >= lo && v <= hi) {
                return Err(bad(field, v, format!("a finite number in [{lo}, {hi}]")));
            }
        }
        let per = self.steps_per_update();
        let (h, r) = (self.imitation.handover_steps, self.imitation.release_steps);
        for (field, v, after) in [
            ("imitation.handover_steps", h, 0),
            ("imitation.release_steps", r, h),
        ] {
            if v > 0 && (!v.is_multiple_of(per) || v <= after || v >= self.total_steps) {
                return Err(bad(
                    field,
                    v,
                    format!(
                        "0 or a multiple of the {per} steps per update in ({after}, total_steps {})",
                        self.total_steps
                    ),
                ));
            }
        }
        let im = &self.imitation;
        if im.release_steps == 0 {
            let set = [
                (
                    "imitation.release_epochs",
                    (im.release_epochs > 0).then(|| im.release_epochs.to_string()),
                ),
                (
                    "imitation.release_cost_steps",
                    im.release_cost_steps.map(|k| k.to_string()),
                ),
                (
                    "imitation.release_seed",
                    im.release_seed.map(|s| s.to_string()),
                ),
            ];
            if let Some((field, Some(value))) = set.into_iter().find(|(_, v)| v.is_some()) {
                return Err(bad(
                    field,
                    value,
                    "0 or absent without a release (imitation.release_steps = 0)",
                ));
            }
        }
        if let Some(k) = im.release_cost_steps
            && let Err(e) = self.cost_at(im.release_steps).validate()
        {
            return Err(bad("imitation.release_cost_steps", k, e.to_string()));
        }
        if self.lagrange.window == 0 {
            return Err(bad("lagrange.window", 0, "at least 1"));
        }
        if self.checkpoint_every == 0 {
            return Err(bad("checkpoint_every", 0, "at least 1"));
        }
        self.env
            .world
            .validate()
            .map_err(|e| bad("env.world", e.field.clone(), e.to_string()))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_learning_rate_falls_linearly_to_its_final_value_or_holds() {
        let mut p = PpoConfig {
            lr: 1e-3,
            ..PpoConfig::paper()
        };
        assert_eq!(p.lr_at(500, 1_000), 1e-3);
        p.lr_final = Some(2e-4);
        assert_eq!(p.lr_at(0, 1_000), 1e-3);
        assert!((p.lr_at(500, 1_000) - 6e-4).abs() < 1e-12);
        assert!((p.lr_at(1_000, 1_000) - 2e-4).abs() < 1e-12);
        assert_eq!(p.lr_at(5_000, 1_000), p.lr_at(1_000, 1_000));
    }

    #[test]
    fn imitation_weight_falls_linearly_to_zero() {
        let c = ImitationConfig {
            expert: Expert::Orca,
            coef: 2.0,
            decay_steps: 100,
            ..ImitationConfig::default()
        };
        assert_eq!(c.weight(0), 2.0);
        assert_eq!(c.weight(50), 1.0);
        assert_eq!(c.weight(100), 0.0);
        assert_eq!(c.weight(1_000), 0.0);
        let none = ImitationConfig {
            expert: Expert::None,
            ..c
        };
        assert_eq!(none.weight(0), 0.0);
    }

    #[test]
    fn the_handover_and_the_release_change_the_imitation_weight_and_the_lr_schedule() {
        let mut cfg = TrainConfig::default();
        let per = cfg.steps_per_update();
        cfg.total_steps = 10 * per;
        assert_eq!(cfg.lr_schedule_steps(), 10 * per);
        cfg.imitation.handover_steps = 6 * per;
        cfg.imitation.handover_coef = 10.0;
        cfg.validate().unwrap();
        let im = &cfg.imitation;
        assert_eq!(
            im.weight(6 * per - 1),
            1000.0 * (1.0 - (6 * per - 1) as f64 / 1e9)
        );
        assert_eq!(im.weight(6 * per), 10.0);
        assert_eq!(im.weight(9 * per), 10.0);
        assert_eq!(cfg.lr_schedule_steps(), 6 * per);
        for steps in [6 * per, 9 * per] {
            let lr = cfg.ppo.lr_at(steps, cfg.lr_schedule_steps());
            assert!((lr - 1e-4).abs() < 1e-15, "{lr}");
        }
        for bad_steps in [6 * per + 1, 10 * per] {
            cfg.imitation.handover_steps = bad_steps;
            let err = cfg.validate().unwrap_err();
            assert_eq!(err.field, "imitation.handover_steps", "{err}");
        }
        cfg.imitation.handover_steps = 6 * per;
        // Released at 8 updates: PPO-Lagrangian alone, the learning rate still held.
        cfg.imitation.release_steps = 8 * per;
        cfg.validate().unwrap();
        assert_eq!(cfg.imitation.weight(8 * per - 1), 10.0);
        assert_eq!(cfg.imitation.weight(8 * per), 0.0);
        assert_eq!(cfg.lr_schedule_steps(), 6 * per);
        // And with fewer PPO epochs from there on.
        assert_eq!(cfg.epochs_at(8 * per), cfg.ppo.epochs);
        cfg.imitation.release_epochs = 4;
        cfg.validate().unwrap();
        assert_eq!(cfg.epochs_at(8 * per - 1), cfg.ppo.epochs);
        assert_eq!(cfg.epochs_at(8 * per), 4);
        // And with the intrusion cost looking further ahead from there on.
        let steps = cfg.env.perception.cost.considered_steps;
        assert_eq!(cfg.cost_at(8 * per).considered_steps, steps);
        cfg.imitation.release_cost_steps = Some(5);
        cfg.validate().unwrap();
        assert_eq!(cfg.cost_at(8 * per - 1).considered_steps, steps);
        assert_eq!(cfg.cost_at(8 * per).considered_steps, 5);
        cfg.imitation.release_cost_steps = Some(6);
        let err = cfg.validate().unwrap_err();
        assert_eq!(err.field, "imitation.release_cost_steps", "{err}");
        cfg.imitation.release_cost_steps = Some(5);
        // And with training episodes drawn from another seed from there on.
        assert_eq!(cfg.seed_at(8 * per), cfg.seed);
        cfg.imitation.release_seed = Some(1);
        cfg.validate().unwrap();
        assert_eq!(cfg.seed_at(8 * per - 1), cfg.seed);
        assert_eq!(cfg.seed_at(8 * per), 1);
        for bad_steps in [6 * per, 8 * per + 1, 10 * per] {
            cfg.imitation.release_steps = bad_steps;
            let err = cfg.validate().unwrap_err();
            assert_eq!(err.field, "imitation.release_steps", "{err}");
        }
        cfg.imitation.release_steps = 0;
        assert_eq!(
            cfg.validate().unwrap_err().field,
            "imitation.release_epochs"
        );
        cfg.imitation.release_epochs = 0;
        assert_eq!(
            cfg.validate().unwrap_err().field,
            "imitation.release_cost_steps"
        );
        cfg.imitation.release_cost_steps = None;
        assert_eq!(cfg.validate().unwrap_err().field, "imitation.release_seed");
        cfg.imitation.release_seed = None;
        cfg.imitation.handover_coef = f64::NAN;
        assert_eq!(cfg.validate().unwrap_err().field, "imitation.handover_coef");
    }

    #[test]
    fn a_close_person_raises_a_states_imitation_weight_linearly() {
        let mut c = ImitationConfig::default();
        assert_eq!(c.state_weight(0.0), 1.0);
        c.near_weight = 4.0;
        c.near_m = 1.0;
        assert_eq!(c.state_weight(-0.1), 5.0);
        assert_eq!(c.state_weight(0.0), 5.0);
        assert!((c.state_weight(0.75) - 2.0).abs() < 1e-12);
        assert_eq!(c.state_weight(1.0), 1.0);
        assert_eq!(c.state_weight(f64::INFINITY), 1.0);
    }

    #[test]
    fn lambda_keeps_the_reward_in_charge_over_a_whole_default_run() {
        // Adam moves lambda by about its learning rate per update whatever the violation: with the
        // old default (1e-2) a cost stuck above the limit made lambda 5 after 2e6 steps, and the
        // combined advantage (A_R - lambda A_C) / (1 + lambda) mostly cost (the robot froze).
        let cfg = TrainConfig::default();
        let mut lambda = crate::ppo::Lagrange::new(cfg.lagrange.init, cfg.lagrange.lr);
        for _ in 0..2_000_000 / cfg.steps_per_update() {
            lambda.update(
                Some(10.0 * cfg.lagrange.cost_limit),
                cfg.lagrange.cost_limit,
            );
        }
        assert!(
            lambda.value < 1.0,
            "lambda {} after 2e6 steps",
            lambda.value
        );
    }

    #[test]
    fn a_partial_table_keeps_the_base_values_around_it() {
        let base = TrainConfig::default();
        let cfg = base
            .overlay("[ppo]\naction_std = 0.3\n[env.world.robot]\nv_pref_mps = 0.7\n")
            .unwrap();
        assert_eq!(cfg.ppo.action_std, 0.3);
        assert_eq!(cfg.ppo.num_envs, base.ppo.num_envs);
        assert_eq!(cfg.ppo.lr, base.ppo.lr);
        assert_eq!(cfg.env.world.robot.v_pref_mps, 0.7);
        assert!(!cfg.env.world.ground_truth_futures);
        let paper = TrainConfig::paper().overlay("seed = 7\n").unwrap();
        assert_eq!(paper.ppo, PpoConfig::paper());
        assert_eq!(paper.seed, 7);
        let err = base.overlay("[ppo]\nepochz = 3\n").unwrap_err();
        assert!(err.to_string().contains("epochz"), "{err}");
    }

    #[test]
    fn unknown_expert_is_refused_by_name() {
        let err = TrainConfig::default()
            .overlay("[imitation]\nexpert = \"human\"\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("expert") && err.contains("human"), "{err}");
    }

    #[test]
    fn the_recipes_in_the_repository_are_valid_overlays_of_the_defaults() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let mut recipes = Vec::new();
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") && !path.ends_with("Cargo.toml") {
                let text = std::fs::read_to_string(&path).unwrap();
                let cfg = TrainConfig::default()
                    .overlay(&text)
                    .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                cfg.validate()
                    .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                recipes.push((path.file_name().unwrap().to_owned(), cfg));
            }
        }
        let (_, cv) = recipes
            .iter()
            .find(|(name, _)| name == "sonic-cv.toml")
            .expect("train/sonic-cv.toml");
        assert_eq!(cv.env.world.scenario, sonic_sim::world::Scenario::Rushing);
        assert_eq!(
            cv.imitation.handover_steps,
            TrainConfig::default().total_steps
        );
        // The exported average is of updates after the release, which follows the handover.
        let after = (cv.total_steps - cv.imitation.release_steps) / cv.steps_per_update();
        assert!(
            cv.imitation.release_steps > cv.imitation.handover_steps && cv.average_updates <= after,
            "{after} updates after the release"
        );
        // train/gst.toml is laid over it: the same recipe with the learned predictor.
        let gst = std::fs::read_to_string(dir.join("gst.toml")).unwrap();
        let both = cv.overlay(&gst).unwrap();
        assert_eq!(both.imitation, cv.imitation);
        assert_eq!(both.env.world, cv.env.world);
        assert_ne!(both.env.perception, cv.env.perception);
        assert!(recipes.len() >= 2, "{recipes:?}");
    }
}
