//! Checkpoints: a run's whole state in `checkpoint.toml` and `weights.bin`, a bit-exact resume,
//! and a new run started from another run's weights.

use std::collections::VecDeque;
use std::path::Path;

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};
use sonic_models::config::{self, ConfigError, Layer, Validate};

use crate::config::{RENAMED_IN_CHECKPOINT, TrainConfig, old_expert_name, within};
use crate::ppo::Lagrange;
use crate::trainer::envs::{RngState, SlotState};
use crate::trainer::error::TrainError;
use crate::trainer::state::Trainer;
use crate::trainer::stats::{CurveRow, EpisodeStat};

/// The checkpoint's metadata file in a run directory (the weights are in `weights.bin`).
pub const CHECKPOINT_FILE: &str = "checkpoint.toml";

fn ckpt_err(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::Checkpoint {
        path: path.to_owned(),
        message: e.to_string(),
    }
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

impl Validate for CheckpointMeta {
    /// The config's ranges, its fields named from the file's root (`config.`...).
    fn validate(&self) -> Result<(), ConfigError> {
        self.config.validate().map_err(|e| within("config", e))
    }
}

/// A checkpoint's metadata, its tensors and a warning for each deprecated name its config uses.
type ReadCheckpoint = (CheckpointMeta, Vec<Vec<f32>>, Vec<String>);

impl Trainer {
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

    /// Reads the checkpoint in `dir`: its metadata (through [`config::load`], so that an error
    /// names the line and the field, and an old name in its config loads with a warning), its
    /// tensors in the order `save` wrote them, and the warnings.
    fn read_checkpoint(dir: &Path) -> Result<ReadCheckpoint, TrainError> {
        let m = dir.join(CHECKPOINT_FILE);
        let w = dir.join("weights.bin");
        let legacy = dir.join("checkpoint.json");
        let (meta, warnings): (CheckpointMeta, _) = if !m.exists() && legacy.exists() {
            // Early runs wrote JSON; its float parsing may be off by an ulp, so such a resume
            // continues the run but is not bit-exact.
            let text = std::fs::read(&legacy).map_err(|e| ckpt_err(&legacy, e))?;
            let meta = serde_json::from_slice(&text).map_err(|e| ckpt_err(&legacy, e))?;
            (meta, Vec::new())
        } else {
            let text = std::fs::read_to_string(&m).map_err(|e| ckpt_err(&m, e))?;
            let origin = m.display().to_string();
            let layer = Layer {
                origin: &origin,
                text: &text,
            };
            let mut loaded = config::load(layer, &[], RENAMED_IN_CHECKPOINT)?;
            loaded
                .warnings
                .extend(old_expert_name(layer, "config.imitation.expert"));
            (loaded.config, loaded.warnings)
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
        Ok((meta, tensors, warnings))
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

    /// A new run of `cfg` whose networks start from the checkpoint in `dir` (fine-tuning; the
    /// network config must be the same): the actor-critic it exports (the mean over its averaged
    /// updates, if any) and its cost critic. Optimisers, lambda, RNGs, statistics and episodes
    /// start fresh, as in [`Trainer::new`].
    pub fn init_from(cfg: &TrainConfig, dir: &Path) -> Result<Self, TrainError> {
        let (meta, mut tensors, warnings) = Self::read_checkpoint(dir)?;
        if meta.config.net != cfg.net {
            return Err(ckpt_err(
                dir,
                "its network config differs from this run's ([net])",
            ));
        }
        let mut t = Self::new(cfg)?;
        let (na, nc) = (t.ac_params.len(), t.cost_params.len());
        if meta.averaged > 0 && tensors.len() == 3 * (na + nc) + na {
            let k = meta.averaged as f32;
            let sums = tensors.split_off(3 * (na + nc));
            for (p, s) in tensors.iter_mut().zip(sums) {
                *p = s.into_iter().map(|v| v / k).collect();
            }
        }
        tensors.truncate(na + nc);
        t.load_params(&dir.join("weights.bin"), tensors)?;
        t.warnings = warnings;
        Ok(t)
    }

    /// Resumes the run saved in `dir`: the networks, optimisers, lambda, RNGs, statistics and every
    /// env's episode (replayed from its seed and actions) are as they were.
    pub fn resume(dir: &Path) -> Result<Self, TrainError> {
        let m = dir.join(CHECKPOINT_FILE);
        let w = dir.join("weights.bin");
        let (meta, mut tensors, warnings) = Self::read_checkpoint(dir)?;
        let mut t = Self::new(&meta.config)?;
        t.warnings = warnings;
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

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use super::*;
    use crate::config::Expert;

    /// The repository's checkpoints.
    fn shipped() -> Vec<PathBuf> {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
        [
            "assets/sonic-cv.checkpoint",
            "assets/sonic-gst.checkpoint",
            "checkpoints/sonic-gst-handover",
        ]
        .iter()
        .map(|d| root.join(d))
        .collect()
    }

    #[test]
    fn the_shipped_checkpoints_load_without_warnings() {
        for dir in shipped() {
            let (meta, tensors, warnings) =
                Trainer::read_checkpoint(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
            assert!(warnings.is_empty(), "{}: {warnings:?}", dir.display());
            assert_eq!(meta.config.imitation.expert, Expert::Mpc);
            assert_eq!(tensors.len(), meta.tensor_sizes.len());
        }
    }

    #[test]
    fn a_checkpoint_with_the_old_names_loads_the_same_with_warnings_naming_its_lines() {
        let from = &shipped()[2];
        let dir =
            std::env::temp_dir().join(format!("sonic-train-old-names-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::copy(from.join("weights.bin"), dir.join("weights.bin")).unwrap();
        let text = std::fs::read_to_string(from.join(CHECKPOINT_FILE)).unwrap();
        let old = text
            .replace("expert = \"mpc\"", "expert = \"cv-teacher\"")
            .replace(
                "\n\n[config.phases.handover]\nstart_steps = ",
                "\nhandover_steps = ",
            )
            .replace("\nimitation_coef = ", "\nhandover_coef = ");
        assert_ne!(old, text);
        std::fs::write(dir.join(CHECKPOINT_FILE), &old).unwrap();
        let (meta, _, warnings) = Trainer::read_checkpoint(&dir).unwrap();
        let (new, _, _) = Trainer::read_checkpoint(from).unwrap();
        assert_eq!(meta.config, new.config);
        assert_eq!(warnings.len(), 3, "{warnings:?}");
        let file = dir.join(CHECKPOINT_FILE).display().to_string();
        assert!(
            warnings
                .iter()
                .all(|w| w.contains(&file) && w.contains(" line ")),
            "{warnings:?}"
        );
        assert!(
            warnings
                .iter()
                .any(|w| w.contains("`config.phases.handover.start_steps`")),
            "{warnings:?}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
