//! The mcap recorder end to end: schemas and channels as the mcap crate's own reader sees them,
//! bit-identical round trips of every ipc message, Foxglove renderings checked against the
//! embedded JSON Schemas, rotation, and files cut off mid-way (by truncation and by SIGKILL).

use std::collections::{BTreeMap, HashMap};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command as Process, Stdio};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::Value;
use sonic_ipc::*;
use sonicd::record::{
    Kind, LogLevel, LoggedMessage, RAW_ENCODING, RAW_SCHEMA_ENCODING, Record, Recorder,
    RecorderConfig, log_files, read_log, read_metadata, recover,
};

/// A fresh, empty directory for one test.
fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("mcap_log")
        .join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Value generator: `wild` draws every f32 bit pattern (NaN payloads, infinities, -0, subnormals)
/// to prove the raw channels are bit-exact; otherwise plausible finite values, for the renderings.
struct Gen {
    rng: ChaCha8Rng,
    wild: bool,
}

impl Gen {
    fn new(seed: u64, wild: bool) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
            wild,
        }
    }
    fn f(&mut self) -> f32 {
        if self.wild {
            f32::from_bits(self.rng.random())
        } else {
            self.rng.random_range(-8.0..8.0)
        }
    }
    fn pos(&mut self) -> f32 {
        if self.wild {
            self.f()
        } else {
            self.rng.random_range(0.05..6.0)
        }
    }
    fn fs<const N: usize>(&mut self) -> [f32; N] {
        std::array::from_fn(|_| self.f())
    }
    fn u(&mut self) -> u32 {
        if self.wild {
            self.rng.random()
        } else {
            self.rng.random_range(0..4)
        }
    }
    fn n(&mut self, max: usize) -> usize {
        self.rng.random_range(0..=max)
    }
    fn header(&mut self, i: u64) -> Header {
        Header {
            seq: i,
            stamp_ns: 1_000_000_000 + i * 10_000_000,
            source_stamp_ns: 1_000_000_000 + i * 10_000_000 - self.rng.random_range(0..1000),
            epoch: self.rng.random_range(0..3),
            reserved: 0,
        }
    }

    /// Message `i` of a stream that cycles through every kind.
    fn message(&mut self, i: u64) -> LoggedMessage {
        let kind = Kind::ALL[i as usize % Kind::ALL.len()];
        self.message_of(kind, i)
    }

    fn message_of(&mut self, kind: Kind, i: u64) -> LoggedMessage {
        let header = self.header(i);
        match kind {
            Kind::Scan => {
                let mut m = Scan {
                    header,
                    ..Scan::default()
                };
                let n = if self.wild {
                    self.n(MAX_SCAN_POINTS)
                } else {
                    360
                };
                m.count = n as u32;
                for (k, p) in m.points[..n].iter_mut().enumerate() {
                    *p = ScanPoint {
                        angle_rad: if self.wild {
                            self.f()
                        } else {
                            k as f32 * std::f32::consts::TAU / n as f32
                        },
                        range_m: self.pos(),
                        quality: self.u(),
                    };
                }
                LoggedMessage::Scan(Box::new(m))
            }
            Kind::Odometry => LoggedMessage::Odometry(Odometry {
                header,
                pos_m: self.fs(),
                yaw_rad: self.f(),
                vel_mps: self.fs(),
                wheels_rad_s: self.fs(),
                battery_v: self.f(),
            }),
            Kind::Detections => {
                let mut m = Detections {
                    header,
                    ..Detections::default()
                };
                let n = self.n(if self.wild { MAX_PEOPLE } else { 8 });
                m.count = n as u32;
                for d in &mut m.items[..n] {
                    *d = Detection {
                        pos_m: self.fs(),
                        confidence: if self.wild {
                            self.f()
                        } else {
                            self.rng.random()
                        },
                    };
                }
                LoggedMessage::Detections(Box::new(m))
            }
            Kind::Tracks => {
                let mut m = Tracks {
                    header,
                    ..Tracks::default()
                };
                let n = self.n(if self.wild { MAX_PEOPLE } else { 8 });
                m.count = n as u32;
                for t in &mut m.items[..n] {
                    *t = Track {
                        id: self.rng.random(),
                        pos_m: self.fs(),
                        vel_mps: self.fs(),
                        radius_m: self.pos(),
                        observed: self.u(),
                        reported: self.u(),
                        reserved: self.u(),
                    };
                }
                LoggedMessage::Tracks(Box::new(m))
            }
            Kind::Predictions => {
                let mut m = Predictions {
                    header,
                    ..Predictions::default()
                };
                let n = self.n(if self.wild { MAX_PEOPLE } else { 8 });
                m.count = n as u32;
                for p in &mut m.items[..n] {
                    *p = Prediction {
                        id: self.rng.random(),
                        pos_m: self.fs(),
                        radius_m: self.pos(),
                        reported: self.u(),
                        future_m: std::array::from_fn(|_| self.fs()),
                        uncertainty_m: std::array::from_fn(|_| self.pos()),
                    };
                }
                LoggedMessage::Predictions(Box::new(m))
            }
            Kind::Decision => LoggedMessage::Decision(Decision {
                header,
                mode: self.u(),
                vel_mps: self.fs(),
                goal_m: self.fs(),
                people: self.u(),
                policy_ok: self.u(),
            }),
            Kind::Wheels => LoggedMessage::Wheels(WheelCommand {
                header,
                wheels_rad_s: self.fs(),
                base_vel: self.fs(),
                stop_faults: self.u(),
            }),
            Kind::Command => LoggedMessage::Command(sonic_ipc::Command {
                header,
                kind: self.u(),
                xy: self.fs(),
            }),
            Kind::Health => {
                let mut m = Health {
                    header,
                    node: self.u(),
                    mode: self.u(),
                    faults: self.u(),
                    people: self.u(),
                    scan_rate_hz: self.f(),
                    decision_rate_hz: self.f(),
                    ..Health::default()
                };
                let n = self.n(MAX_STAGES);
                m.stage_count = n as u32;
                for s in &mut m.stages[..n] {
                    *s = StageLatency {
                        name: self.rng.random(),
                        p50_us: self.f(),
                        p99_us: self.f(),
                        max_us: self.f(),
                        count: self.u(),
                        overruns: self.u(),
                    };
                }
                LoggedMessage::Health(Box::new(m))
            }
            Kind::Clock => LoggedMessage::Clock(header),
        }
    }
}

/// The packed encoding of a message: equal encodings mean equal bits in every field, because each
/// encoder destructures its message exhaustively.
fn bits(m: &LoggedMessage) -> Vec<u8> {
    let mut out = Vec::new();
    match m {
        LoggedMessage::Scan(m) => m.encode(&mut out),
        LoggedMessage::Odometry(m) => m.encode(&mut out),
        LoggedMessage::Detections(m) => m.encode(&mut out),
        LoggedMessage::Tracks(m) => m.encode(&mut out),
        LoggedMessage::Predictions(m) => m.encode(&mut out),
        LoggedMessage::Decision(m) => m.encode(&mut out),
        LoggedMessage::Wheels(m) => m.encode(&mut out),
        LoggedMessage::Command(m) => m.encode(&mut out),
        LoggedMessage::Health(m) => m.encode(&mut out),
        LoggedMessage::Clock(m) => m.encode(&mut out),
    }
    out
}

/// Asserts `got` is bit-identical to `want`, entries past `count` included (they must come back
/// as `Default`, which is what the generator leaves there).
fn assert_same(got: &LoggedMessage, want: &LoggedMessage, what: &str) {
    assert_eq!(got.kind(), want.kind(), "{what}");
    assert_eq!(bits(got), bits(want), "{what}: {:?}", got.kind());
}

/// [`assert_same`], and the whole structs equal as `Debug` shows them, unused array tails
/// included (slow: only where every message is checked once).
fn assert_same_all(got: &LoggedMessage, want: &LoggedMessage, what: &str) {
    assert_same(got, want, what);
    assert_eq!(format!("{got:?}"), format!("{want:?}"), "{what}");
}

/// Files of a few chunks each, so that rotation happens.
fn small_files() -> RecorderConfig {
    RecorderConfig {
        chunk_bytes: 8 * 1024,
        max_file_bytes: 48 * 1024,
        ..RecorderConfig::default()
    }
}

fn small_chunks() -> RecorderConfig {
    RecorderConfig {
        chunk_bytes: 16 * 1024,
        max_file_bytes: 1 << 30,
        ..RecorderConfig::default()
    }
}

#[test]
fn every_kind_round_trips_bit_identically() {
    let dir = scratch("round_trip");
    let mut rec = Recorder::create(&dir, "run", small_chunks()).unwrap();
    let mut g = Gen::new(7, true);
    let sent: Vec<_> = (0..400).map(|i| g.message(i)).collect();
    for m in &sent {
        rec.record_logged(m).unwrap();
    }
    let summary = rec.finish().unwrap();
    assert_eq!(summary.files, vec![dir.join("run.mcap")]);

    let mut reader = read_log(dir.join("run.mcap")).unwrap();
    let got: Vec<_> = reader.by_ref().map(Result::unwrap).collect();
    assert!(!reader.truncated());
    assert_eq!(got.len(), sent.len());
    for (i, (g, s)) in got.iter().zip(&sent).enumerate() {
        assert_same_all(g, s, &format!("message {i}"));
    }
}

/// The schema files shipped in `daemon/schemas/foxglove`.
fn foxglove_schema(name: &str) -> String {
    let file = name.trim_start_matches("foxglove.");
    std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("schemas/foxglove/{file}.json")),
    )
    .unwrap()
}

/// A recording of `n` messages of every kind plus two log entries, with plausible values.
fn plausible_log(dir: &Path, n: u64) -> Vec<LoggedMessage> {
    let mut rec = Recorder::create(dir, "run", small_chunks()).unwrap();
    let mut g = Gen::new(11, false);
    let sent: Vec<_> = (0..n * Kind::ALL.len() as u64)
        .map(|i| g.message(i))
        .collect();
    rec.log(LogLevel::Info, "decision", "mode goal", 1_000_000_000)
        .unwrap();
    for m in &sent {
        rec.record_logged(m).unwrap();
    }
    rec.log(
        LogLevel::Error,
        "supervisor",
        "stale-scan: no scan for 0.2 s",
        2_000_000_000,
    )
    .unwrap();
    rec.finish().unwrap();
    sent
}

#[test]
fn schemas_channels_and_counts_as_mcap_sees_them() {
    let dir = scratch("schemas");
    let n = 30;
    plausible_log(&dir, n);
    let bytes = std::fs::read(dir.join("run.mcap")).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");

    // Schemas: one per raw type, and the four Foxglove types with their official text.
    let schemas: BTreeMap<_, _> = summary
        .schemas
        .values()
        .map(|s| (s.name.clone(), s.clone()))
        .collect();
    for kind in Kind::ALL {
        let s = &schemas[kind.type_name()];
        assert_eq!(s.encoding, RAW_SCHEMA_ENCODING);
        assert_eq!(std::str::from_utf8(&s.data).unwrap(), kind.layout());
    }
    for name in [
        "foxglove.LaserScan",
        "foxglove.SceneUpdate",
        "foxglove.FrameTransform",
        "foxglove.Log",
    ] {
        let s = &schemas[name];
        assert_eq!(s.encoding, "jsonschema");
        let text = std::str::from_utf8(&s.data).unwrap();
        assert_eq!(text, foxglove_schema(name));
        let parsed: Value = serde_json::from_str(text).unwrap();
        assert_eq!(parsed["title"], name);
    }
    assert_eq!(schemas.len(), Kind::ALL.len() + 4);

    // Channels: topic -> (encoding, schema name).
    let channels: BTreeMap<_, _> = summary
        .channels
        .values()
        .map(|c| {
            let schema = c
                .schema
                .as_ref()
                .map(|s| s.name.clone())
                .unwrap_or_default();
            (c.topic.clone(), (c.message_encoding.clone(), schema, c.id))
        })
        .collect();
    let mut want: Vec<(String, String, String)> = Kind::ALL
        .iter()
        .map(|k| (k.topic().into(), RAW_ENCODING.into(), k.type_name().into()))
        .collect();
    for (topic, schema) in [
        ("foxglove/scan", "foxglove.LaserScan"),
        ("foxglove/tf", "foxglove.FrameTransform"),
        ("foxglove/detections", "foxglove.SceneUpdate"),
        ("foxglove/tracks", "foxglove.SceneUpdate"),
        ("foxglove/predictions", "foxglove.SceneUpdate"),
        ("foxglove/decision", "foxglove.SceneUpdate"),
        ("foxglove/log", "foxglove.Log"),
    ] {
        want.push((topic.into(), "json".into(), schema.into()));
    }
    assert_eq!(channels.len(), want.len(), "{channels:?}");
    for (topic, enc, schema) in &want {
        let (e, s, _) = &channels[topic];
        assert_eq!((e, s), (enc, schema), "{topic}");
    }
    for k in Kind::ALL {
        assert!(k.topic().starts_with("sonic/"), "{k:?}");
    }

    // Counts: n per raw channel, one rendering per drawable message (two transforms per
    // odometry), two log entries.
    let stats = summary.stats.as_ref().expect("statistics");
    let count = |topic: &str| stats.channel_message_counts[&channels[topic].2];
    for k in Kind::ALL {
        assert_eq!(count(k.topic()), n, "{k:?}");
    }
    for topic in [
        "foxglove/scan",
        "foxglove/detections",
        "foxglove/tracks",
        "foxglove/predictions",
        "foxglove/decision",
    ] {
        assert_eq!(count(topic), n, "{topic}");
    }
    assert_eq!(count("foxglove/tf"), 2 * n);
    assert_eq!(count("foxglove/log"), 2);
    assert_eq!(stats.message_count, n * (Kind::ALL.len() as u64 + 7) + 2);

    // Every message read by the mcap crate's own stream, in log-time order, with log time =
    // publish time = the header stamp.
    let mut last = 0;
    let mut total = 0;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        assert_eq!(m.log_time, m.publish_time);
        assert!(m.log_time >= last || m.channel.topic == "foxglove/log");
        if m.channel.topic != "foxglove/log" {
            last = m.log_time;
        }
        total += 1;
    }
    assert_eq!(total, stats.message_count);
}

/// Checks `v` against a Foxglove JSON Schema: every property the schema lists is present (the
/// renderings write all of them), no other key, the right JSON types, enum values among the
/// listed constants.
fn check_schema(v: &Value, schema: &Value, path: &str) {
    if let Some(props) = schema.get("properties").and_then(Value::as_object) {
        let obj = v
            .as_object()
            .unwrap_or_else(|| panic!("{path}: expected an object, got {v}"));
        for key in props.keys() {
            assert!(obj.contains_key(key), "{path}: missing `{key}`");
        }
        for (key, val) in obj {
            let sub = props
                .get(key)
                .unwrap_or_else(|| panic!("{path}: `{key}` is not in the schema"));
            check_schema(val, sub, &format!("{path}.{key}"));
        }
        return;
    }
    if let Some(options) = schema.get("oneOf").and_then(Value::as_array) {
        let ok = options.iter().any(|o| o.get("const") == Some(v));
        assert!(ok, "{path}: {v} is not one of the enum's constants");
        return;
    }
    match schema.get("type").and_then(Value::as_str) {
        Some("array") => {
            let items = v
                .as_array()
                .unwrap_or_else(|| panic!("{path}: expected an array"));
            for (i, item) in items.iter().enumerate() {
                check_schema(item, &schema["items"], &format!("{path}[{i}]"));
            }
        }
        Some("number") => assert!(v.is_number(), "{path}: expected a number, got {v}"),
        Some("integer") => assert!(
            v.is_u64() || v.is_i64(),
            "{path}: expected an integer, got {v}"
        ),
        Some("string") => assert!(v.is_string(), "{path}: expected a string, got {v}"),
        Some("boolean") => assert!(v.is_boolean(), "{path}: expected a boolean, got {v}"),
        other => panic!("{path}: schema type {other:?} not handled"),
    }
    if let (Some(min), Some(x)) = (schema.get("minimum").and_then(Value::as_f64), v.as_f64()) {
        assert!(x >= min, "{path}: {x} below {min}");
    }
}

#[test]
fn foxglove_messages_match_their_schemas() {
    let dir = scratch("foxglove");
    let sent = plausible_log(&dir, 12);
    let by_seq: HashMap<(Kind, u64), &LoggedMessage> = sent
        .iter()
        .map(|m| ((m.kind(), m.header().seq), m))
        .collect();
    let bytes = std::fs::read(dir.join("run.mcap")).unwrap();
    let mut schemas: HashMap<String, Value> = HashMap::new();
    let mut seen: HashMap<String, usize> = HashMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.message_encoding != "json" {
            continue;
        }
        let schema = m.channel.schema.as_ref().unwrap();
        let schema_json = schemas
            .entry(schema.name.clone())
            .or_insert_with(|| serde_json::from_slice(&schema.data).unwrap());
        let v: Value = serde_json::from_slice(&m.data).unwrap();
        let topic = m.channel.topic.as_str();
        check_schema(&v, schema_json, topic);
        *seen.entry(topic.to_owned()).or_default() += 1;

        // The Foxglove timestamp is the log time.
        let stamp =
            |t: &Value| t["sec"].as_u64().unwrap() * 1_000_000_000 + t["nsec"].as_u64().unwrap();
        let kind_of = |topic: &str| match topic {
            "foxglove/scan" => Kind::Scan,
            "foxglove/tf" => Kind::Odometry,
            "foxglove/detections" => Kind::Detections,
            "foxglove/tracks" => Kind::Tracks,
            "foxglove/predictions" => Kind::Predictions,
            "foxglove/decision" => Kind::Decision,
            _ => Kind::Clock,
        };
        if topic == "foxglove/log" {
            assert_eq!(stamp(&v["timestamp"]), m.log_time);
            assert!(v["name"] == "decision" || v["name"] == "supervisor");
            continue;
        }
        let src = by_seq[&(kind_of(topic), u64::from(m.sequence))];
        assert_eq!(src.header().stamp_ns, m.log_time, "{topic}");
        match src {
            LoggedMessage::Scan(scan) => {
                assert_eq!(stamp(&v["timestamp"]), scan.header.stamp_ns);
                assert_eq!(v["frame_id"], "laser");
                let ranges = v["ranges"].as_array().unwrap();
                assert_eq!(ranges.len(), scan.count as usize);
                assert_eq!(v["intensities"].as_array().unwrap().len(), ranges.len());
                for (r, p) in ranges.iter().zip(scan.points()) {
                    assert_eq!(r.as_f64().unwrap() as f32, p.range_m);
                }
                let (start, end) = (
                    v["start_angle"].as_f64().unwrap(),
                    v["end_angle"].as_f64().unwrap(),
                );
                let step = std::f64::consts::TAU / scan.count as f64;
                assert!(
                    start.abs() < 1e-6 && (end - (std::f64::consts::TAU - step)).abs() < 1e-3,
                    "{start} {end}"
                );
            }
            LoggedMessage::Odometry(odom) => {
                assert_eq!(stamp(&v["timestamp"]), odom.header.stamp_ns);
                match v["child_frame_id"].as_str().unwrap() {
                    "base_link" => {
                        assert_eq!(v["parent_frame_id"], "world");
                        assert_eq!(
                            v["translation"]["x"].as_f64().unwrap() as f32,
                            odom.pos_m[0]
                        );
                        let (z, w) = (
                            v["rotation"]["z"].as_f64().unwrap(),
                            v["rotation"]["w"].as_f64().unwrap(),
                        );
                        let yaw = 2.0 * z.atan2(w);
                        let d = (yaw - f64::from(odom.yaw_rad)).rem_euclid(std::f64::consts::TAU);
                        assert!(
                            d.min(std::f64::consts::TAU - d) < 1e-5,
                            "yaw {yaw} vs {}",
                            odom.yaw_rad
                        );
                    }
                    "laser" => {
                        assert_eq!(v["parent_frame_id"], "base_link");
                        assert_eq!(v["rotation"]["w"], 1.0);
                    }
                    other => panic!("unexpected child frame {other}"),
                }
            }
            LoggedMessage::Tracks(t) => {
                let e = v["entities"].as_array().unwrap();
                assert_eq!(e.len(), t.count as usize);
                for (e, t) in e.iter().zip(&t.items) {
                    assert_eq!(e["frame_id"], "world");
                    assert_eq!(e["id"], format!("track-{}", t.id));
                    assert_eq!(e["cylinders"].as_array().unwrap().len(), 1);
                    let c = &e["cylinders"][0];
                    assert_eq!(
                        c["pose"]["position"]["x"].as_f64().unwrap() as f32,
                        t.pos_m[0]
                    );
                    assert_eq!(c["size"]["x"].as_f64().unwrap() as f32, 2.0 * t.radius_m);
                }
                assert_eq!(v["deletions"][0]["type"], 1);
            }
            LoggedMessage::Predictions(p) => {
                let e = v["entities"].as_array().unwrap();
                assert_eq!(e.len(), p.count as usize);
                for (e, p) in e.iter().zip(&p.items) {
                    let line = &e["lines"][0];
                    assert_eq!(line["points"].as_array().unwrap().len(), PRED_STEPS + 1);
                    let discs = e["cylinders"].as_array().unwrap();
                    assert_eq!(discs.len(), PRED_STEPS, "one DtACI disc per horizon");
                    for (d, (f, r)) in discs.iter().zip(p.future_m.iter().zip(&p.uncertainty_m)) {
                        assert_eq!(d["size"]["x"].as_f64().unwrap() as f32, 2.0 * r);
                        assert_eq!(d["pose"]["position"]["y"].as_f64().unwrap() as f32, f[1]);
                    }
                }
            }
            LoggedMessage::Detections(d) => {
                assert_eq!(
                    v["entities"][0]["spheres"].as_array().unwrap().len(),
                    d.count as usize
                );
            }
            LoggedMessage::Decision(d) => {
                let goal = &v["entities"][0]["spheres"][0]["pose"]["position"];
                assert_eq!(goal["x"].as_f64().unwrap() as f32, d.goal_m[0]);
            }
            other => panic!("no rendering expected for {:?}", other.kind()),
        }
    }
    assert_eq!(seen["foxglove/scan"], 12);
    assert_eq!(seen["foxglove/tf"], 24);
    assert_eq!(seen["foxglove/log"], 2);
    assert_eq!(seen.len(), 7, "{seen:?}");
}

#[test]
fn without_foxglove_only_raw_channels_and_the_log() {
    let dir = scratch("raw_only");
    let config = RecorderConfig {
        foxglove: false,
        ..small_chunks()
    };
    let mut rec = Recorder::create(&dir, "run", config).unwrap();
    let mut g = Gen::new(3, false);
    for i in 0..50 {
        rec.record_logged(&g.message(i)).unwrap();
    }
    rec.log(LogLevel::Warning, "supervisor", "motor-timeout", 5)
        .unwrap();
    rec.finish().unwrap();
    let bytes = std::fs::read(dir.join("run.mcap")).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let mut topics: Vec<_> = summary.channels.values().map(|c| c.topic.clone()).collect();
    topics.sort();
    let mut want: Vec<String> = Kind::ALL.iter().map(|k| k.topic().to_owned()).collect();
    want.push("foxglove/log".into());
    want.sort();
    assert_eq!(topics, want);
    assert_eq!(read_log(dir.join("run.mcap")).unwrap().count(), 50);
}

#[test]
fn rotation_makes_files_each_readable_alone() {
    let dir = scratch("rotation");
    let mut rec = Recorder::create(&dir, "run", small_files()).unwrap();
    let mut g = Gen::new(5, false);
    let sent: Vec<_> = (0..600).map(|i| g.message(i)).collect();
    for m in &sent {
        rec.record_logged(m).unwrap();
    }
    let summary = rec.finish().unwrap();
    let files = log_files(&dir, "run");
    assert_eq!(summary.files, files);
    assert!(files.len() >= 3, "{files:?}");
    assert_eq!(files[1], dir.join("run-0001.mcap"));

    let mut got = Vec::new();
    let mut total_bytes = 0;
    for f in &files {
        let bytes = std::fs::read(f).unwrap();
        total_bytes += bytes.len() as u64;
        // Complete on its own: summary, footer, and every schema and channel.
        let s = mcap::Summary::read(&bytes).unwrap().expect("a summary");
        assert_eq!(s.channels.len(), Kind::ALL.len() + 7, "{}", f.display());
        assert!(s.stats.as_ref().unwrap().message_count > 0);
        assert!(mcap::MessageStream::new(&bytes).unwrap().all(|m| m.is_ok()));
        let mut r = read_log(f).unwrap();
        got.extend(r.by_ref().map(Result::unwrap));
        assert!(!r.truncated());
    }
    assert_eq!(summary.bytes, total_bytes);
    assert_eq!(got.len(), sent.len());
    for (i, (a, b)) in got.iter().zip(&sent).enumerate() {
        assert_same(a, b, &format!("message {i}"));
    }
}

#[test]
fn metadata_is_in_every_file_and_found_in_a_cut_one() {
    let dir = scratch("metadata");
    let entries = BTreeMap::from([
        (
            "config".to_owned(),
            "[robot]\nmax_speed_mps = 0.7\n".to_owned(),
        ),
        ("sim".to_owned(), "true".to_owned()),
    ]);
    let mut rec = Recorder::create(&dir, "run", small_files()).unwrap();
    rec.add_metadata("sonicd", entries.clone()).unwrap();
    let mut g = Gen::new(3, false);
    for i in 0..400 {
        rec.record_logged(&g.message(i)).unwrap();
    }
    let files = rec.finish().unwrap().files;
    assert!(files.len() >= 3, "{files:?}");
    for f in &files {
        assert_eq!(read_metadata(f, "sonicd").unwrap(), Some(entries.clone()));
        assert_eq!(read_metadata(f, "other").unwrap(), None);
        // The mcap crate's summary indexes it too (what Foxglove's metadata panel reads).
        let bytes = std::fs::read(f).unwrap();
        let s = mcap::Summary::read(&bytes).unwrap().unwrap();
        assert_eq!(s.metadata_indexes.len(), 1);
        let m = mcap::read::metadata(&bytes, &s.metadata_indexes[0]).unwrap();
        assert_eq!((m.name.as_str(), &m.metadata), ("sonicd", &entries));
    }
    // A file cut off (SIGKILL) still says what run it was.
    let full = std::fs::read(&files[0]).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &full[..full.len() / 2]).unwrap();
    assert_eq!(read_metadata(&cut, "sonicd").unwrap(), Some(entries));
    // Garbage is an error naming the file, not a quiet "no metadata".
    std::fs::write(&cut, b"not an mcap file at all").unwrap();
    let e = read_metadata(&cut, "sonicd").unwrap_err().to_string();
    assert!(e.contains("cut.mcap"), "{e}");
}

/// For each chunk of a finished file, where it ends and how many raw messages it holds.
fn chunk_ends(bytes: &[u8]) -> Vec<(u64, usize)> {
    let summary = mcap::Summary::read(bytes).unwrap().unwrap();
    summary
        .chunk_indexes
        .iter()
        .map(|ci| {
            let raw = summary
                .stream_chunk(bytes, ci)
                .unwrap()
                .filter(|m| m.as_ref().unwrap().channel.message_encoding == RAW_ENCODING)
                .count();
            (ci.chunk_start_offset + ci.chunk_length, raw)
        })
        .collect()
}

#[test]
fn a_file_cut_anywhere_yields_every_message_of_its_complete_chunks() {
    let dir = scratch("truncated");
    let mut rec = Recorder::create(&dir, "run", small_chunks()).unwrap();
    let mut g = Gen::new(9, true);
    let sent: Vec<_> = (0..300).map(|i| g.message(i)).collect();
    for m in &sent {
        rec.record_logged(m).unwrap();
    }
    rec.finish().unwrap();
    let full = std::fs::read(dir.join("run.mcap")).unwrap();
    let chunks = chunk_ends(&full);
    assert!(chunks.len() > 5, "{} chunks", chunks.len());

    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut cuts: Vec<u64> = (0..40)
        .map(|_| rng.random_range(0..full.len() as u64))
        .collect();
    // Exactly at a chunk's end, one byte short of it, and inside the summary.
    cuts.extend([chunks[2].0, chunks[2].0 - 1, full.len() as u64 - 10]);
    let cut_path = dir.join("cut.mcap");
    for cut in cuts {
        std::fs::write(&cut_path, &full[..cut as usize]).unwrap();
        let want: usize = chunks
            .iter()
            .filter(|(end, _)| *end <= cut)
            .map(|(_, n)| n)
            .sum();
        let Ok(mut reader) = read_log(&cut_path) else {
            panic!("cut at {cut}: open failed");
        };
        let got: Vec<_> = reader
            .by_ref()
            .map(|r| r.unwrap_or_else(|e| panic!("cut at {cut}: {e}")))
            .collect();
        assert!(reader.truncated(), "cut at {cut}");
        assert_eq!(got.len(), want, "cut at {cut} of {}", full.len());
        for (i, (a, b)) in got.iter().zip(&sent).enumerate() {
            assert_same(a, b, &format!("cut at {cut}, message {i}"));
        }
    }
}

/// Messages the SIGKILL child records: deterministic, so the parent can regenerate them.
fn child_stream() -> Gen {
    Gen::new(21, true)
}

const CHILD_ENV: &str = "SONICD_RECORD_CHILD_DIR";

/// Not a test on its own: when the parent test re-runs this binary with `CHILD_ENV` set, records
/// until killed, printing `durable N` whenever the first N messages are in flushed chunks.
#[test]
fn child_records_until_killed() {
    let Some(dir) = std::env::var_os(CHILD_ENV) else {
        return;
    };
    let config = RecorderConfig {
        chunk_bytes: 16 * 1024,
        flush_interval_s: 0.05,
        ..RecorderConfig::default()
    };
    let mut rec = Recorder::create(&dir, "killed", config).unwrap();
    let path = rec.current_path().to_path_buf();
    let mut g = child_stream();
    let mut size = 0;
    let deadline = Instant::now() + Duration::from_secs(30);
    for i in 0.. {
        rec.record_logged(&g.message(i)).unwrap();
        let now = std::fs::metadata(&path).unwrap().len();
        if now != size {
            size = now;
            // Messages before this one are in chunks the kernel has; this one may be in the
            // open chunk.
            println!("durable {i}");
        }
        std::thread::sleep(Duration::from_micros(200));
        assert!(
            Instant::now() < deadline,
            "the parent never killed the child"
        );
    }
}

/// Kills a child on every exit path of the parent.
struct KillOnDrop(std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn sigkill_leaves_a_file_readable_up_to_its_last_chunk() {
    let dir = scratch("sigkill");
    let exe = std::env::current_exe().unwrap();
    let child = Process::new(exe)
        .args([
            "child_records_until_killed",
            "--exact",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(CHILD_ENV, &dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut child = KillOnDrop(child);
    let stdout = child.0.stdout.take().unwrap();
    let mut durable: u64 = 0;
    let mut flushes = 0;
    for line in BufReader::new(stdout).lines() {
        let line = line.unwrap();
        if let Some(n) = line.strip_prefix("durable ") {
            durable = n.parse().unwrap();
            flushes += 1;
            // Enough chunks, and every kind at least twice in them.
            if flushes >= 8 && durable >= 2 * Kind::ALL.len() as u64 {
                break;
            }
        }
    }
    // SIGKILL: no destructor, no footer, possibly half a chunk in the file.
    child.0.kill().unwrap();
    let status = child.0.wait().unwrap();
    assert!(!status.success());
    assert!(durable > 0, "the child flushed nothing");

    let mut reader = read_log(dir.join("killed.mcap")).unwrap();
    let got: Vec<_> = reader.by_ref().map(Result::unwrap).collect();
    assert!(reader.truncated(), "a killed recorder leaves no footer");
    assert!(
        got.len() >= durable as usize,
        "{} messages read, {durable} were durable",
        got.len()
    );
    let mut g = child_stream();
    for (i, m) in got.iter().enumerate() {
        assert_same(m, &g.message(i as u64), &format!("message {i}"));
    }

    // `recover` turns it into a complete, indexed file with the same messages.
    let fixed = dir.join("recovered.mcap");
    let done = recover(dir.join("killed.mcap"), &fixed).unwrap();
    assert!(done.truncated);
    let bytes = std::fs::read(&fixed).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
    assert_eq!(summary.stats.unwrap().message_count, done.messages);
    // Channels that had messages (here all but `foxglove/log`).
    assert_eq!(summary.channels.len(), Kind::ALL.len() + 6);
    let mut reader = read_log(&fixed).unwrap();
    let again: Vec<_> = reader.by_ref().map(Result::unwrap).collect();
    assert!(!reader.truncated());
    assert_eq!(again.len(), got.len());
    for (i, (a, b)) in again.iter().zip(&got).enumerate() {
        assert_same(a, b, &format!("recovered message {i}"));
    }
}

#[test]
fn errors_name_the_file_and_the_field() {
    let dir = scratch("errors");
    let blocker = dir.join("not-a-dir");
    std::fs::write(&blocker, b"x").unwrap();
    let Err(e) = Recorder::create(&blocker, "run", RecorderConfig::default()) else {
        panic!("a file in the way must fail");
    };
    assert!(e.to_string().contains("not-a-dir"), "{e}");

    let Err(e) = Recorder::create(
        &dir,
        "run",
        RecorderConfig {
            chunk_bytes: 0,
            ..RecorderConfig::default()
        },
    ) else {
        panic!("chunk_bytes = 0 must fail");
    };
    assert!(e.to_string().contains("chunk_bytes"), "{e}");

    let Err(e) = read_log(dir.join("missing.mcap")) else {
        panic!("a missing file must fail");
    };
    assert!(e.to_string().contains("missing.mcap"), "{e}");

    // A complete chunk with one flipped byte: its CRC no longer matches, which is an error
    // (damage), not the quiet end of a truncated file.
    let mut rec = Recorder::create(&dir, "run", small_chunks()).unwrap();
    let mut g = Gen::new(2, false);
    for i in 0..200 {
        rec.record_logged(&g.message(i)).unwrap();
    }
    rec.finish().unwrap();
    let mut bytes = std::fs::read(dir.join("run.mcap")).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let chunk = &summary.chunk_indexes[1];
    let before: usize = chunk_ends(&bytes)[..1].iter().map(|(_, n)| n).sum();
    let at = (chunk.chunk_start_offset + chunk.chunk_length / 2) as usize;
    bytes[at] ^= 0x40;
    let damaged = dir.join("damaged.mcap");
    std::fs::write(&damaged, &bytes).unwrap();
    let results: Vec<_> = read_log(&damaged).unwrap().collect();
    let ok = results.iter().take_while(|r| r.is_ok()).count();
    assert_eq!(ok, before, "the chunks before the damage are read");
    let e = results[ok].as_ref().unwrap_err();
    assert!(e.to_string().contains("damaged.mcap"), "{e}");
    assert_eq!(results.len(), ok + 1, "nothing after the error");
}

/// A disk that fills up: every call returns an error naming the file, none panics.
#[cfg(target_os = "linux")]
#[test]
fn io_errors_are_returned_not_panicked() {
    let dir = scratch("io_errors");
    std::os::unix::fs::symlink("/dev/full", dir.join("run.mcap")).unwrap();
    let mut rec = Recorder::create(&dir, "run", small_chunks()).unwrap();
    let mut g = Gen::new(4, false);
    let mut errors = 0;
    for i in 0..200 {
        if let Err(e) = rec.record_logged(&g.message(i)) {
            assert!(e.to_string().contains("run.mcap"), "{e}");
            errors += 1;
        }
    }
    assert!(errors > 0, "writing to /dev/full must fail");
    if let Err(e) = rec.log(LogLevel::Info, "supervisor", "still failing", 1) {
        assert!(e.to_string().contains("run.mcap"), "{e}");
    }
    let Err(e) = rec.finish() else {
        panic!("finishing on a full disk must fail");
    };
    assert!(e.to_string().contains("run.mcap"), "{e}");
}
