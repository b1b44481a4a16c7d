//! `sonicd replay LOG.mcap`: the pipeline re-run on a `--sim` recording, every output compared
//! with the recorded one.
//!
//! A lockstep run is a function of what the simulator fed it. Each control period it published,
//! in this order: the episode's goal (at an episode's start), the odometry, the scan (once per
//! world step), the clock tick; the nodes answered each before it went on. Replay reads those
//! inputs from the log and feeds them in that order to the nodes' own cores, in one thread
//! ([`Stack`]), built from the config the recording carries (or that config with overrides).
//! The nodes are written so that what they compute depends on that order only, not on when their
//! wake-ups come (see `runtime`: each reads the newest stage's topic first). So every output -
//! detections, tracks, predictions, decision, supervisor verdict, wheel command - must come out
//! bit-identical to the recorded one, and the first that does not is named down to the field.
//!
//! Order in the log: under `--sim` the simulator waits for the recorder each control period, so
//! a period is written whole before the next begins and the log is a sequence of periods by
//! stamp (all of a period's messages carry its stamp); within one, replay puts the inputs in the
//! simulator's order. Latency reports on `sonic/health` (wall-clock stamps) are not compared. A
//! recording that ends inside a period (stopped or killed) leaves that period unfinished: its
//! outputs are counted as cut off, not compared.

use std::collections::VecDeque;
use std::fmt;
use std::path::{Path, PathBuf};

use anyhow::Context;
use sonic_ipc::{self as ipc, NodeId};

use crate::config::Config;
use crate::record::node::{RUN_METADATA, RunInfo, model_checksum};
use crate::record::{Kind, LoggedMessage, log_files, read_log, read_metadata};
use crate::stack::Stack;

/// A log replay cannot run on, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// No run description: not written by the recorder node.
    #[error(
        "{}: no `{RUN_METADATA}` metadata record (not a log of the sonicd recorder node)",
        path.display()
    )]
    NoRunInfo {
        /// The file.
        path: PathBuf,
    },
    /// Recorded on the robot, where the nodes run on their own clocks.
    #[error(
        "{}: recorded on the robot; replay re-runs `sonicd --sim` recordings, whose nodes ran in \
         lockstep with the simulator",
        path.display()
    )]
    NotSim {
        /// The file.
        path: PathBuf,
    },
    /// A later file of a rotated recording.
    #[error("{}: a later part of a recording; replay it from {}", path.display(), first.display())]
    LaterPart {
        /// The file given.
        path: PathBuf,
        /// The recording's first file.
        first: PathBuf,
    },
    /// A message older than the control period before it: not a lockstep log.
    #[error(
        "{}: `{topic}` seq {seq} at {stamp_ns} ns comes after the period at {after_ns} ns (only \
         the simulator may feed a replayed run: an operator command, or a recorder the simulator \
         did not wait for?)",
        path.display()
    )]
    OutOfOrder {
        /// The file.
        path: PathBuf,
        /// The message's topic.
        topic: &'static str,
        /// Its sequence number.
        seq: u64,
        /// Its stamp.
        stamp_ns: u64,
        /// The stamp of the period already read.
        after_ns: u64,
    },
    /// Nothing to replay.
    #[error("{}: no clock ticks, so nothing to replay", path.display())]
    NoTicks {
        /// The file.
        path: PathBuf,
    },
}

/// The outputs compared, in pipeline order.
const COMPARED: [Kind; 6] = [
    Kind::Detections,
    Kind::Tracks,
    Kind::Predictions,
    Kind::Decision,
    Kind::Health,
    Kind::Wheels,
];

/// One output's tally.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tally {
    /// The topic.
    pub kind: Kind,
    /// Messages in the log.
    pub recorded: u64,
    /// Messages the replay produced.
    pub replayed: u64,
    /// Pairs that are bit-identical.
    pub identical: u64,
    /// Messages of the unfinished last period, on either side, not compared.
    pub cut_off: u64,
}

/// The first output that differs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Divergence {
    /// Its topic.
    pub topic: &'static str,
    /// Its sequence number (the recorded one's, or the replayed one's when nothing was recorded).
    pub seq: u64,
    /// Its stamp.
    pub stamp_ns: u64,
    /// The field, as the layout names it (`vel_mps[0]`, `items[3].pos_m[1]`).
    pub field: String,
    /// The recorded value.
    pub recorded: String,
    /// The replayed value.
    pub replayed: String,
}

/// What a replay found.
#[derive(Debug, Clone)]
pub struct Report {
    /// The files read, in order.
    pub files: Vec<PathBuf>,
    /// Where the config came from.
    pub config: String,
    /// Inputs fed: commands, odometry, scans, clock ticks.
    pub inputs: [u64; 4],
    /// One per compared output, in pipeline order.
    pub tallies: Vec<Tally>,
    /// The first difference, in the order the outputs were produced.
    pub first: Option<Divergence>,
    /// Things to know about the inputs (a model that changed, a file without its footer).
    pub notes: Vec<String>,
}

impl Report {
    /// Whether every output is bit-identical to its recording and none is missing on either
    /// side (but in the unfinished last period).
    pub fn identical(&self) -> bool {
        self.first.is_none()
    }
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let first = self.files.first().map(|p| p.display().to_string());
        writeln!(
            f,
            "replay of {} ({} file{}), config {}",
            first.unwrap_or_default(),
            self.files.len(),
            if self.files.len() == 1 { "" } else { "s" },
            self.config
        )?;
        for n in &self.notes {
            writeln!(f, "note: {n}")?;
        }
        let [commands, odometry, scans, ticks] = self.inputs;
        writeln!(
            f,
            "inputs: {commands} commands, {odometry} odometry, {scans} scans, {ticks} clock ticks"
        )?;
        writeln!(
            f,
            "{:<24} {:>9} {:>9} {:>10} {:>8}",
            "output", "recorded", "replayed", "identical", "cut off"
        )?;
        for t in &self.tallies {
            let name = if t.kind == Kind::Health {
                "sonic/health (verdicts)"
            } else {
                t.kind.topic()
            };
            writeln!(
                f,
                "{name:<24} {:>9} {:>9} {:>10} {:>8}",
                t.recorded, t.replayed, t.identical, t.cut_off
            )?;
        }
        match &self.first {
            None => writeln!(f, "bit-identical"),
            Some(d) => writeln!(
                f,
                "diverged: first at {} seq {} (t = {:.3} s), field {}: recorded {}, replayed {}",
                d.topic,
                d.seq,
                d.stamp_ns as f64 * 1e-9,
                d.field,
                d.recorded,
                d.replayed
            ),
        }
    }
}

/// One output waiting for its counterpart: its period, header and packed encoding.
struct Pending {
    period_ns: u64,
    header: ipc::Header,
    bytes: Vec<u8>,
}

/// Recorded and replayed outputs of one topic, paired in order.
struct Pairing {
    tally: Tally,
    recorded: VecDeque<Pending>,
    replayed: VecDeque<Pending>,
}

/// The replayed run: the cores, the odometry in force, and the pairing of outputs.
struct Replay {
    stack: Stack,
    odom: ipc::Odometry,
    pairs: Vec<Pairing>,
    first: Option<Divergence>,
    inputs: [u64; 4],
}

fn pending(period_ns: u64, msg: &LoggedMessage) -> Pending {
    let mut bytes = Vec::new();
    msg.encode(&mut bytes);
    Pending {
        period_ns,
        header: *msg.header(),
        bytes,
    }
}

/// Where a message goes in a control period: inputs in the simulator's order, then outputs;
/// `None` for what is not replayed (latency reports and announcements on `sonic/health`).
fn rank(msg: &LoggedMessage) -> Option<usize> {
    match msg {
        LoggedMessage::Command(_) => Some(0),
        LoggedMessage::Odometry(_) => Some(1),
        LoggedMessage::Scan(_) => Some(2),
        LoggedMessage::Clock(_) => Some(3),
        LoggedMessage::Health(h) if h.node != NodeId::Supervisor as u32 || h.header.seq == 0 => {
            None
        }
        _ => Some(4),
    }
}

impl Replay {
    fn output(&mut self, period_ns: u64, msg: &LoggedMessage, recorded: bool) {
        let Some(i) = COMPARED.iter().position(|k| *k == msg.kind()) else {
            return;
        };
        let p = &mut self.pairs[i];
        if recorded {
            p.tally.recorded += 1;
            p.recorded.push_back(pending(period_ns, msg));
        } else {
            p.tally.replayed += 1;
            p.replayed.push_back(pending(period_ns, msg));
        }
    }

    /// Replays one control period (its messages in log order) and compares what is paired.
    fn period(&mut self, period_ns: u64, messages: &mut Vec<LoggedMessage>) {
        messages.sort_by_key(|m| rank(m).unwrap_or(usize::MAX));
        for msg in messages.iter() {
            match msg {
                LoggedMessage::Command(c) => {
                    self.inputs[0] += 1;
                    self.stack.command(c, &self.odom);
                }
                LoggedMessage::Odometry(o) => {
                    self.inputs[1] += 1;
                    self.odom = *o;
                    self.stack.supervisor.on_odom(o);
                }
                LoggedMessage::Scan(s) => {
                    self.inputs[2] += 1;
                    let odom = self.odom;
                    self.stack.scan(s, &odom);
                    let produced = [
                        LoggedMessage::Detections(self.stack.detections.clone()),
                        LoggedMessage::Tracks(self.stack.tracks.clone()),
                        LoggedMessage::Predictions(self.stack.predictions.clone()),
                        LoggedMessage::Decision(self.stack.decided),
                    ];
                    for m in &produced {
                        self.output(period_ns, m, false);
                    }
                }
                LoggedMessage::Clock(tick) => {
                    self.inputs[3] += 1;
                    let s = &mut self.stack;
                    let verdict = s.supervisor.verdict(tick);
                    let wheels = s.actuation.tick(
                        verdict.header.stamp_ns,
                        &s.decided,
                        verdict.faults,
                        &self.odom,
                    );
                    self.output(period_ns, &LoggedMessage::Health(Box::new(verdict)), false);
                    self.output(period_ns, &LoggedMessage::Wheels(wheels), false);
                }
                other => self.output(period_ns, other, true),
            }
        }
        messages.clear();
        self.compare();
    }

    /// Compares every pair there is, in pipeline order.
    fn compare(&mut self) {
        for (kind, p) in COMPARED.iter().zip(&mut self.pairs) {
            while !p.recorded.is_empty() && !p.replayed.is_empty() {
                let (r, o) = (p.recorded.pop_front(), p.replayed.pop_front());
                let (Some(r), Some(o)) = (r, o) else { break };
                match first_difference(kind.layout(), &r.bytes, &o.bytes) {
                    None => p.tally.identical += 1,
                    Some(d) => {
                        self.first.get_or_insert(Divergence {
                            topic: kind.topic(),
                            seq: r.header.seq,
                            stamp_ns: r.header.stamp_ns,
                            field: d.field,
                            recorded: d.recorded,
                            replayed: d.replayed,
                        });
                    }
                }
            }
        }
    }

    /// After the last period: what has no counterpart is cut off when it belongs to the last
    /// period (the recording ended inside it), and a divergence otherwise.
    fn finish(&mut self, last_ns: u64) {
        for (kind, p) in COMPARED.iter().zip(&mut self.pairs) {
            let mut cut_off = 0;
            let sides = [
                (&p.recorded, "present", "absent"),
                (&p.replayed, "absent", "present"),
            ];
            for (queue, recorded, replayed) in sides {
                for m in queue {
                    if m.period_ns == last_ns {
                        cut_off += 1;
                    } else {
                        self.first.get_or_insert(Divergence {
                            topic: kind.topic(),
                            seq: m.header.seq,
                            stamp_ns: m.header.stamp_ns,
                            field: "(the whole message)".into(),
                            recorded: recorded.into(),
                            replayed: replayed.into(),
                        });
                    }
                }
            }
            p.tally.cut_off = cut_off;
        }
    }
}

/// The files of the recording that starts at `log`.
fn recording_files(log: &Path) -> Result<Vec<PathBuf>, ReplayError> {
    let dir = log.parent().unwrap_or(Path::new("."));
    let stem = log
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    // `NAME-0003.mcap` next to `NAME.mcap` is a later part.
    if let Some((base, n)) = stem.rsplit_once('-')
        && n.len() == 4
        && n.bytes().all(|b| b.is_ascii_digit())
    {
        let first = dir.join(format!("{base}.mcap"));
        if first.is_file() {
            return Err(ReplayError::LaterPart {
                path: log.to_path_buf(),
                first,
            });
        }
    }
    let files = log_files(dir, &stem);
    Ok(if files.first().map(PathBuf::as_path) == Some(log) {
        files
    } else {
        // Not named as the recorder names files (or missing: reading it says so).
        vec![log.to_path_buf()]
    })
}

/// What a recorded config that lacks a later field ran with, as a layer under it (the embedded
/// defaults would give today's): without `policy.planner` the model-less planner was the MPC one
/// (the built-in SoNIC policy is the default since); without `robot.person_stop` the stop held
/// any motion; without `robot.max_decel_mps2` slowing was limited as speeding up.
fn older_fields(recorded: &str) -> String {
    let table = recorded.parse::<toml::Table>().unwrap_or_default();
    let field = |section: &str, name: &str| table.get(section).and_then(|t| t.get(name)).cloned();
    let mut text = String::new();
    if field("policy", "planner").is_none() {
        text.push_str("[policy]\nplanner = \"mpc\"\n");
    }
    let mut robot = String::new();
    if field("robot", "person_stop").is_none() {
        robot.push_str("person_stop = \"always\"\n");
    }
    if field("robot", "max_decel_mps2").is_none()
        && let Some(accel) = field("robot", "max_accel_mps2")
    {
        robot.push_str(&format!("max_decel_mps2 = {accel}\n"));
    }
    if !robot.is_empty() {
        text.push_str("[robot]\n");
        text.push_str(&robot);
    }
    text
}

/// The config to replay with: the one recorded in `log`, with the file `overrides` laid over it.
fn replay_config(
    log: &Path,
    info: &RunInfo,
    overrides: Option<&Path>,
) -> anyhow::Result<(Config, String)> {
    let recorded_origin = format!("{}: the recorded config", log.display());
    let legacy_text = older_fields(&info.config_toml);
    let legacy = ("recordings before later fields", legacy_text.as_str());
    let recorded = (recorded_origin.as_str(), info.config_toml.as_str());
    let base: &[(&str, &str)] = if legacy_text.is_empty() {
        &[recorded]
    } else {
        &[legacy, recorded]
    };
    let Some(path) = overrides else {
        return Ok((Config::from_layers(base)?, "as recorded".to_owned()));
    };
    let text = sonic_models::config::read(path)?;
    let origin = path.display().to_string();
    let cfg = Config::from_layers(&[base, &[(&origin, &text)]].concat())?;
    Ok((cfg, format!("as recorded, overridden by {origin}")))
}

/// Replays the recording that starts at `log`; see the module documentation.
pub fn replay(log: &Path, overrides: Option<&Path>) -> anyhow::Result<Report> {
    let files = recording_files(log)?;
    let meta = read_metadata(log, RUN_METADATA)?.ok_or_else(|| ReplayError::NoRunInfo {
        path: log.to_path_buf(),
    })?;
    let info = RunInfo::from_metadata(&meta).with_context(|| log.display().to_string())?;
    if !info.sim {
        return Err(ReplayError::NotSim {
            path: log.to_path_buf(),
        }
        .into());
    }
    let (cfg, config) = replay_config(log, &info, overrides)?;
    let mut notes = Vec::new();
    let now = model_checksum(&cfg)?;
    if now != info.model_fnv1a64 {
        notes.push(format!(
            "the policy file {:?} is not the one recorded (FNV-1a {} then, {} now)",
            cfg.policy.model,
            info.model_fnv1a64
                .map_or("none".into(), |h| format!("{h:016x}")),
            now.map_or("none".into(), |h| format!("{h:016x}"))
        ));
    }
    let (planner, dt) = crate::runtime::planner(&cfg)?;
    let mut run = Replay {
        stack: Stack::new(&cfg, planner, dt)?,
        odom: ipc::Odometry::default(),
        pairs: COMPARED
            .iter()
            .map(|&kind| Pairing {
                tally: Tally {
                    kind,
                    recorded: 0,
                    replayed: 0,
                    identical: 0,
                    cut_off: 0,
                },
                recorded: VecDeque::new(),
                replayed: VecDeque::new(),
            })
            .collect(),
        first: None,
        inputs: [0; 4],
    };
    let mut period: Vec<LoggedMessage> = Vec::new();
    let mut period_ns = None;
    for path in &files {
        let mut reader = read_log(path)?;
        for msg in reader.by_ref() {
            let msg = msg?;
            if rank(&msg).is_none() {
                continue;
            }
            let h = *msg.header();
            match period_ns {
                Some(p) if h.stamp_ns < p => {
                    return Err(ReplayError::OutOfOrder {
                        path: path.clone(),
                        topic: msg.kind().topic(),
                        seq: h.seq,
                        stamp_ns: h.stamp_ns,
                        after_ns: p,
                    }
                    .into());
                }
                Some(p) if h.stamp_ns > p => run.period(p, &mut period),
                _ => {}
            }
            period_ns = Some(h.stamp_ns);
            period.push(msg);
        }
        if reader.truncated() {
            notes.push(format!(
                "{} ends without its footer (the recorder was killed): replayed up to its last \
                 complete chunk",
                path.display()
            ));
        }
    }
    let last_ns = period_ns.unwrap_or(0);
    run.period(last_ns, &mut period);
    if run.inputs[3] == 0 {
        return Err(ReplayError::NoTicks {
            path: log.to_path_buf(),
        }
        .into());
    }
    run.finish(last_ns);
    Ok(Report {
        files,
        config,
        inputs: run.inputs,
        tallies: run.pairs.iter().map(|p| p.tally).collect(),
        first: run.first,
        notes,
    })
}

/// Where two packed encodings of one message kind first differ.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldDiff {
    /// The field's path in the layout (`items[2].future_m[4][1]`).
    pub field: String,
    /// Its value in the first encoding.
    pub recorded: String,
    /// Its value in the second.
    pub replayed: String,
}

/// Walks the packed encodings `a` and `b` of one message kind along its layout text (`layout`,
/// the raw channel's schema: one `name type` per line, `name[count_field] { field type, ... }`
/// for the counted arrays) and names the first field where they differ; `None` when the bytes
/// are equal.
pub fn first_difference(layout: &str, a: &[u8], b: &[u8]) -> Option<FieldDiff> {
    if a == b {
        return None;
    }
    let mut walk = Walk {
        a,
        b,
        offset: 0,
        counts: Vec::new(),
    };
    let found = layout
        .lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty())
        .find_map(|line| walk.line(line.trim()));
    Some(found.unwrap_or_else(|| {
        // The layout is all read and still the bytes differ: lengths, or a layout not followed.
        let at = a.iter().zip(b).take_while(|(x, y)| x == y).count();
        FieldDiff {
            field: format!("(byte {at}, past the layout's fields)"),
            recorded: format!("{} bytes", a.len()),
            replayed: format!("{} bytes", b.len()),
        }
    }))
}

/// A walk along a layout, both encodings in step (they are equal up to `offset`).
struct Walk<'a> {
    a: &'a [u8],
    b: &'a [u8],
    offset: usize,
    /// The top-level `u32` fields read so far: counted arrays take their length from one.
    counts: Vec<(String, u32)>,
}

impl Walk<'_> {
    /// One line of the layout.
    fn line(&mut self, line: &str) -> Option<FieldDiff> {
        let (name, ty) = line.split_once(' ')?;
        let Some((array, count_field)) = name.strip_suffix(']').and_then(|n| n.split_once('['))
        else {
            return self.field(name, ty, true);
        };
        let n = self
            .counts
            .iter()
            .rev()
            .find(|(f, _)| f == count_field)
            .map_or(0, |(_, n)| *n);
        let fields: Vec<(&str, &str)> = ty
            .trim()
            .trim_start_matches('{')
            .trim_end_matches('}')
            .split(',')
            .filter_map(|f| f.trim().split_once(' '))
            .collect();
        (0..n).find_map(|i| {
            fields
                .iter()
                .find_map(|(f, t)| self.field(&format!("{array}[{i}].{f}"), t, false))
        })
    }

    /// One field of type `ty` (`u64`, `u32`, `u8`, `f32`, or an array `[T; N]` of them).
    fn field(&mut self, path: &str, ty: &str, top: bool) -> Option<FieldDiff> {
        let ty = ty.trim();
        if let Some(inner) = ty.strip_prefix('[').and_then(|t| t.strip_suffix(']')) {
            let (elem, n) = inner.rsplit_once(';')?;
            let n: usize = n.trim().parse().ok()?;
            return (0..n).find_map(|i| self.field(&format!("{path}[{i}]"), elem, false));
        }
        let size = match ty {
            "u64" => 8,
            "u32" | "f32" => 4,
            "u8" => 1,
            _ => 0,
        };
        let range = self.offset..self.offset + size;
        let (x, y) = (self.a.get(range.clone()), self.b.get(range));
        self.offset += size;
        match (x, y) {
            (Some(x), Some(y)) if x == y && size > 0 => {
                if top && ty == "u32" {
                    let v = u32::from_le_bytes(x.try_into().ok()?);
                    self.counts.push((path.to_owned(), v));
                }
                None
            }
            _ => Some(FieldDiff {
                field: path.to_owned(),
                recorded: show(ty, x),
                replayed: show(ty, y),
            }),
        }
    }
}

/// A field's value as text; floats with their bits, so that values that print alike (NaN
/// payloads, -0) still show their difference.
fn show(ty: &str, bytes: Option<&[u8]>) -> String {
    let Some(b) = bytes else {
        return "(absent)".into();
    };
    let word = |b: &[u8]| b.iter().rev().fold(0u64, |v, x| v << 8 | u64::from(*x));
    match ty {
        "f32" => {
            let bits = word(b) as u32;
            format!("{:?} ({bits:#010x})", f32::from_bits(bits))
        }
        "u64" | "u32" | "u8" => word(b).to_string(),
        other => format!("(type {other} not understood)"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::Record;

    fn encode<M: Record>(m: &M) -> Vec<u8> {
        let mut out = Vec::new();
        m.encode(&mut out);
        out
    }

    /// A message of every kind with its arrays partly filled.
    fn samples() -> Vec<LoggedMessage> {
        let header = ipc::Header {
            seq: 3,
            stamp_ns: 250_000_000,
            source_stamp_ns: 250_000_000,
            epoch: 1,
            reserved: 0,
        };
        let mut scan = Box::<ipc::Scan>::default();
        scan.header = header;
        scan.count = 3;
        let mut dets = Box::<ipc::Detections>::default();
        dets.count = 2;
        let mut tracks = Box::<ipc::Tracks>::default();
        tracks.count = 2;
        let mut preds = Box::<ipc::Predictions>::default();
        preds.count = 2;
        preds.items[1].future_m[4] = [1.5, -2.0];
        let mut health = Box::<ipc::Health>::default();
        health.stage_count = 2;
        vec![
            LoggedMessage::Scan(scan),
            LoggedMessage::Odometry(ipc::Odometry::default()),
            LoggedMessage::Detections(dets),
            LoggedMessage::Tracks(tracks),
            LoggedMessage::Predictions(preds),
            LoggedMessage::Decision(ipc::Decision::default()),
            LoggedMessage::Wheels(ipc::WheelCommand::default()),
            LoggedMessage::Command(ipc::Command::default()),
            LoggedMessage::Health(health),
            LoggedMessage::Clock(header),
        ]
    }

    #[test]
    fn every_layout_names_every_byte_of_its_encoding() {
        // Changing the last byte must be found inside the layout's fields, not past them: the
        // walk then covers each encoding exactly, so the layout texts match the codec.
        for m in samples() {
            let mut a = Vec::new();
            m.encode(&mut a);
            let mut b = a.clone();
            *b.last_mut().unwrap() ^= 1;
            let d = first_difference(m.kind().layout(), &a, &b).unwrap();
            assert!(!d.field.starts_with('('), "{:?}: {d:?}", m.kind());
            let longer: Vec<u8> = a.iter().copied().chain([0]).collect();
            let d = first_difference(m.kind().layout(), &a, &longer).unwrap();
            assert!(d.field.starts_with("(byte"), "{:?}: {d:?}", m.kind());
        }
    }

    #[test]
    fn the_first_differing_field_is_named_with_both_values() {
        let d = ipc::Decision {
            vel_mps: [0.5, 0.25],
            ..Default::default()
        };
        let e = ipc::Decision {
            vel_mps: [0.5, 0.3],
            people: 4,
            ..d
        };
        let diff = first_difference(Kind::Decision.layout(), &encode(&d), &encode(&e)).unwrap();
        assert_eq!(diff.field, "vel_mps[1]");
        assert_eq!(diff.recorded, "0.25 (0x3e800000)");
        assert!(diff.replayed.starts_with("0.3 "), "{diff:?}");
        assert_eq!(
            first_difference(Kind::Decision.layout(), &encode(&d), &encode(&d)),
            None
        );

        let mut p = Box::<ipc::Predictions>::default();
        p.count = 3;
        let mut q = p.clone();
        q.items[2].future_m[4][1] = f32::NAN;
        let diff =
            first_difference(Kind::Predictions.layout(), &encode(&*p), &encode(&*q)).unwrap();
        assert_eq!(diff.field, "items[2].future_m[4][1]");
        q.items[2].future_m[4][1] = 0.0;
        q.count = 2;
        let diff =
            first_difference(Kind::Predictions.layout(), &encode(&*p), &encode(&*q)).unwrap();
        assert_eq!(
            (diff.field.as_str(), diff.replayed.as_str()),
            ("count", "2")
        );

        let mut h = Box::<ipc::Health>::default();
        h.stage_count = 1;
        let mut g = h.clone();
        g.stages[0].name[3] = b'x';
        let diff = first_difference(Kind::Health.layout(), &encode(&*h), &encode(&*g)).unwrap();
        assert_eq!(diff.field, "stages[0].name[3]");
    }

    #[test]
    fn a_later_part_of_a_rotated_recording_is_refused() {
        let dir = std::env::temp_dir().join(format!("sonicd-replay-parts-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for name in ["run.mcap", "run-0001.mcap"] {
            std::fs::write(dir.join(name), b"").unwrap();
        }
        let e = recording_files(&dir.join("run-0001.mcap"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("replay it from") && e.contains("run.mcap"),
            "{e}"
        );
        let files = recording_files(&dir.join("run.mcap")).unwrap();
        assert_eq!(files, [dir.join("run.mcap"), dir.join("run-0001.mcap")]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_recorded_config_without_later_fields_replays_with_what_it_ran_with() {
        let old = "[robot]\nmax_accel_mps2 = 1.5\n[policy]\nplanner = \"sonic\"\n";
        let layers = [("legacy", older_fields(old)), ("recorded", old.to_owned())];
        let layers: Vec<(&str, &str)> = layers.iter().map(|(o, t)| (*o, t.as_str())).collect();
        let cfg = Config::from_layers(&layers).unwrap();
        assert_eq!(cfg.robot.person_stop, crate::config::PersonStop::Always);
        assert_eq!(cfg.robot.decel_mps2(), 1.5);
        assert_eq!(cfg.policy.planner, crate::config::BuiltIn::Sonic);
        // A config recorded today has every field: nothing is laid under it.
        let now = Config::embedded().unwrap().to_toml().unwrap();
        assert_eq!(older_fields(&now), "");
    }
}
