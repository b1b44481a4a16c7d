//! Training configuration (sonic-reference F.1): every hyper-parameter, with the paper's values
//! in [`TrainConfig::paper`] and the defaults tuned for 2 CPU cores in [`TrainConfig::default`].

use serde::{Deserialize, Serialize};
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

fn bad(field: &'static str, value: impl ToString, expected: impl Into<String>) -> ConfigError {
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
    /// The reference's values (F.1).
    pub fn paper() -> Self {
        Self {
            num_envs: 128,
            rollout_len: 30,
            epochs: 5,
            minibatches: 32,
            lr: 3e-5,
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
    /// Save a checkpoint every this many updates (F.1: 200).
    pub checkpoint_every: u64,
    /// The environment (world + perception). Training uses the training-phase danger test
    /// (`ground_truth_futures = false`, A.8) and seeds below 2^32.
    pub env: SonicEnvConfig,
}

impl Default for TrainConfig {
    /// Tuned for 2 CPU cores (notes/train.md): the compact network, 16 envs x 64 steps, 4 epochs
    /// of 4 mini-batches, lr 3e-4 (10x the paper's, which assumes 2e7 steps), std 0.5.
    fn default() -> Self {
        let mut env = SonicEnvConfig::default();
        env.world.ground_truth_futures = false;
        Self {
            preset: "compact".into(),
            net: NetConfig::COMPACT,
            variant: Variant::Sonic,
            seed: 42,
            total_steps: 2_000_000,
            penalty_coef: 1.0,
            ppo: PpoConfig {
                num_envs: 16,
                rollout_len: 64,
                epochs: 4,
                minibatches: 4,
                lr: 3e-4,
                cost_lr: 3e-4,
                clip: 0.2,
                cost_max_grad_norm: 0.5,
                action_std: 0.5,
                ..PpoConfig::paper()
            },
            lagrange: LagrangeConfig {
                lr: 1e-2,
                ..LagrangeConfig::default()
            },
            checkpoint_every: 20,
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
            checkpoint_every: 200,
            env,
        }
    }

    /// Environment steps per update.
    pub fn steps_per_update(&self) -> u64 {
        (self.ppo.num_envs * self.ppo.rollout_len) as u64
    }

    /// Number of updates for `total_steps`.
    pub fn num_updates(&self) -> u64 {
        self.total_steps / self.steps_per_update().max(1)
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
        if p.minibatches == 0 || p.num_envs % p.minibatches != 0 {
            return Err(bad(
                "ppo.minibatches",
                p.minibatches,
                format!("a divisor of num_envs {}", p.num_envs),
            ));
        }
        for (field, v, lo, hi) in [
            ("ppo.lr", p.lr, 0.0, 1.0),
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
        ] {
            if !(v.is_finite() && v >= lo && v <= hi) {
                return Err(bad(field, v, format!("a finite number in [{lo}, {hi}]")));
            }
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
