//! Ensembles of exported policies: one ONNX file that runs several students side by side on the
//! same observation and drives with the mean of their actions.
//!
//! Each member keeps its own GRU state: the file's state is the members' states concatenated, so
//! [`sonic_models::policy::OnnxPolicy`] and the daemon run an ensemble as they run any policy
//! (`sonic.hidden` is the sum). Students trained alike collide in mostly different episodes
//! (docs/training.md), and the mean of their actions averages such errors of fit out.

use std::collections::BTreeMap;
use std::path::Path;

use prost::Message;
use sonic_models::observation::OBS_LEN;
use sonic_models::policy::keys;
use tract_onnx::pb;

use crate::export::{Graph, attr_int, model_proto};

/// Metadata key listing the members (each one's own metadata, as JSON).
pub const MEMBERS_KEY: &str = "sonic.ensemble";

/// Metadata keys whose values every member must share: the observation the members read and the
/// predictor that makes it.
const SHARED_KEYS: [&str; 4] = [
    keys::LAYOUT_VERSION,
    keys::DT_S,
    keys::VARIANT,
    keys::PREDICTOR,
];

/// Why an ensemble could not be made.
#[derive(Debug, thiserror::Error)]
pub enum EnsembleError {
    /// Fewer than two members.
    #[error("ensemble: needs at least two member policies, got {0}")]
    TooFew(usize),
    /// A member file could not be read or decoded.
    #[error("ensemble: reading {path}: {message}")]
    Read {
        /// The member file.
        path: String,
        /// The cause.
        message: String,
    },
    /// A member is not an exported policy, or disagrees with the first on what it reads.
    #[error("ensemble: member {path}: `{key}` is {found:?}, expected {expected}")]
    Member {
        /// The member file.
        path: String,
        /// The metadata key or graph part.
        key: String,
        /// What the member has.
        found: Option<String>,
        /// What was expected.
        expected: String,
    },
    /// The ensemble could not be written.
    #[error("ensemble: writing {path}: {source}")]
    Write {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
}

/// One member: its file (for errors and the metadata) and its model.
pub struct Member {
    /// Where it was read from.
    pub path: String,
    /// The exported policy.
    pub model: pb::ModelProto,
}

impl Member {
    /// Reads the exported policy at `path`.
    pub fn read(path: &Path) -> Result<Self, EnsembleError> {
        let read_err = |message: String| EnsembleError::Read {
            path: path.display().to_string(),
            message,
        };
        let bytes = std::fs::read(path).map_err(|e| read_err(e.to_string()))?;
        let model =
            pb::ModelProto::decode(bytes.as_slice()).map_err(|e| read_err(e.to_string()))?;
        Ok(Self {
            path: path.display().to_string(),
            model,
        })
    }

    /// The member's metadata; a file that names no predictor was trained with constant velocity.
    fn meta(&self) -> BTreeMap<String, String> {
        let mut meta: BTreeMap<String, String> = self
            .model
            .metadata_props
            .iter()
            .map(|e| (e.key.clone(), e.value.clone()))
            .collect();
        meta.entry(keys::PREDICTOR.to_owned())
            .or_insert_with(|| sonic_models::predict::CONSTANT_VELOCITY_ID.to_owned());
        meta
    }

    fn err(&self, key: &str, found: Option<String>, expected: impl Into<String>) -> EnsembleError {
        EnsembleError::Member {
            path: self.path.clone(),
            key: key.to_owned(),
            found,
            expected: expected.into(),
        }
    }

    /// The member's GRU state size, checked against its graph's `h` input and `h_out` output.
    fn hidden(&self) -> Result<usize, EnsembleError> {
        let meta = self.meta();
        let found = meta.get(keys::HIDDEN).cloned();
        let hidden = found
            .as_deref()
            .and_then(|v| v.parse::<usize>().ok())
            .filter(|&h| h > 0)
            .ok_or_else(|| self.err(keys::HIDDEN, found.clone(), "a positive integer"))?;
        let graph = self.model.graph.as_ref();
        let names = |io: fn(&pb::GraphProto) -> &Vec<pb::ValueInfoProto>| {
            graph.map_or(Vec::new(), |g| {
                io(g).iter().map(|v| v.name.clone()).collect::<Vec<_>>()
            })
        };
        let (inputs, outputs) = (names(|g| &g.input), names(|g| &g.output));
        if inputs != ["obs", "h"] || outputs != ["action", "h_out"] {
            return Err(self.err(
                "graph inputs and outputs",
                Some(format!("{inputs:?} -> {outputs:?}")),
                "[\"obs\", \"h\"] -> [\"action\", \"h_out\"] (a file of sonic-train export)",
            ));
        }
        Ok(hidden)
    }
}

/// The ensemble of `members`: their actions averaged, their states concatenated in order. Every
/// member must read the same observation (layout version, time step, variant and predictor).
pub fn ensemble(members: &[Member]) -> Result<pb::ModelProto, EnsembleError> {
    let [first, ..] = members else {
        return Err(EnsembleError::TooFew(0));
    };
    if members.len() < 2 {
        return Err(EnsembleError::TooFew(members.len()));
    }
    let shared = first.meta();
    let mut g = Graph::default();
    let (mut actions, mut states, mut listed) = (Vec::new(), Vec::new(), Vec::new());
    let mut offset = 0;
    for (k, m) in members.iter().enumerate() {
        let hidden = m.hidden()?;
        let meta = m.meta();
        for key in SHARED_KEYS {
            if meta.get(key) != shared.get(key) {
                return Err(m.err(
                    key,
                    meta.get(key).cloned(),
                    format!("{:?}, as in {}", shared.get(key), first.path),
                ));
            }
        }
        let h = g.slice("h", 1, offset, offset + hidden);
        offset += hidden;
        let prefix = format!("m{k}/");
        let rename = |name: &str| match name {
            "" | "obs" => name.to_owned(),
            "h" => h.clone(),
            _ => format!("{prefix}{name}"),
        };
        let graph = m.model.graph.clone().unwrap_or_default();
        g.absorb(graph, rename);
        actions.push(format!("{prefix}action"));
        states.push(format!("{prefix}h_out"));
        listed.push(meta);
    }
    let actions: Vec<&str> = actions.iter().map(String::as_str).collect();
    let states: Vec<&str> = states.iter().map(String::as_str).collect();
    g.op_named("Mean", &actions, vec![], "action");
    g.op_named("Concat", &states, vec![attr_int("axis", 1)], "h_out");
    let steps: u64 = listed
        .iter()
        .filter_map(|m| m.get(keys::STEPS)?.parse::<u64>().ok())
        .sum();
    let mut meta: Vec<(&str, String)> = shared
        .iter()
        .filter(|(k, _)| k.as_str() != MEMBERS_KEY)
        .map(|(k, v)| (k.as_str(), v.clone()))
        .collect();
    for (key, value) in [
        (keys::HIDDEN, offset.to_string()),
        (keys::STEPS, steps.to_string()),
    ] {
        if let Some(entry) = meta.iter_mut().find(|(k, _)| *k == key) {
            entry.1 = value;
        }
    }
    meta.push((
        MEMBERS_KEY,
        serde_json::to_string(&listed).unwrap_or_default(),
    ));
    let hidden = offset as i64;
    Ok(model_proto(
        g,
        "sonic_policy_ensemble",
        &[("obs", &[1, OBS_LEN as i64]), ("h", &[1, hidden])],
        &[("action", &[1, 2]), ("h_out", &[1, hidden])],
        &meta,
    ))
}

/// Writes the ensemble of the policies at `paths` to `out`.
pub fn write(paths: &[&Path], out: &Path) -> Result<(), EnsembleError> {
    let members = paths
        .iter()
        .map(|p| Member::read(p))
        .collect::<Result<Vec<_>, _>>()?;
    let model = ensemble(&members)?;
    std::fs::write(out, model.encode_to_vec()).map_err(|source| EnsembleError::Write {
        path: out.display().to_string(),
        source,
    })
}
