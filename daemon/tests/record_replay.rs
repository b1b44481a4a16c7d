//! The recorder node and `sonicd replay`, end to end on the real binary: a recorded `--sim` run
//! read back with its schemas, its replay bit-identical (and divergent under another speed
//! limit), the same log whether the nodes run as threads or as processes, and a finished file
//! after SIGTERM or SIGINT.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output};
use std::time::{Duration, Instant};

use common::{SONICD, metrics_line, pipeline_processes, private_ipc, spawn_sim, temp_dir};
use sonic_ipc::NodeId;
use sonicd::config::Config;
use sonicd::record::node::{RUN_METADATA, RunInfo};
use sonicd::record::{
    Kind, LoggedMessage, RAW_ENCODING, Recorder, RecorderConfig, read_log, read_metadata,
};

/// `sonicd ARGS` on the private iceoryx2 of `ipc`, to the end.
fn sonicd(ipc: &Path, args: &[&str]) -> Output {
    Command::new(SONICD)
        .args(["--ipc-config", ipc.to_str().unwrap()])
        .args(args)
        .output()
        .unwrap()
}

fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// `sonicd --sim --episodes N --record PATH` to the end; its stdout.
fn record_sim(tag: &str, episodes: u32, record: &Path) -> String {
    let out = sonicd(
        &private_ipc(tag),
        &[
            "--sim",
            "--episodes",
            &episodes.to_string(),
            "--record",
            record.to_str().unwrap(),
        ],
    );
    assert!(out.status.success(), "{}", text(&out));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// `sonicd replay LOG [ARGS]`: exit code and output.
fn replay(log: &Path, args: &[&str]) -> (Option<i32>, String) {
    let out = Command::new(SONICD)
        .arg("replay")
        .arg(log)
        .args(args)
        .output()
        .unwrap();
    (out.status.code(), text(&out))
}

/// The `recorded replayed identical cut-off` counts of an output's row in a replay report.
fn row(report: &str, output: &str) -> [u64; 4] {
    let line = report
        .lines()
        .find(|l| l.starts_with(output))
        .unwrap_or_else(|| panic!("no row {output} in {report}"));
    let n: Vec<u64> = line[output.len()..]
        .split_whitespace()
        .map(|w| w.parse().unwrap())
        .collect();
    n.try_into().unwrap()
}

/// Removes the folders of `tags` (their logs and iceoryx2 roots) once a test has passed.
fn remove(tags: &[&str]) {
    for tag in tags {
        let _ = std::fs::remove_dir_all(temp_dir(tag));
    }
}

/// Every raw message of a finished log, in log order.
fn messages(log: &Path) -> Vec<LoggedMessage> {
    let mut r = read_log(log).unwrap();
    let all = r.by_ref().map(Result::unwrap).collect();
    assert!(!r.truncated(), "{} has no footer", log.display());
    all
}

/// A supervisor verdict, as opposed to a latency report or an announcement.
fn verdict(m: &LoggedMessage) -> bool {
    matches!(m, LoggedMessage::Health(h) if h.node == NodeId::Supervisor as u32 && h.header.seq > 0)
}

/// What the run computed, per topic in order, as raw bytes: everything but the wall-clock latency
/// reports and announcements on `sonic/health`.
fn run_content(log: &Path) -> BTreeMap<&'static str, Vec<Vec<u8>>> {
    let mut by_topic: BTreeMap<_, Vec<_>> = BTreeMap::new();
    for m in messages(log) {
        if m.kind() == Kind::Health && !verdict(&m) {
            continue;
        }
        let mut bytes = Vec::new();
        m.encode(&mut bytes);
        by_topic.entry(m.kind().topic()).or_default().push(bytes);
    }
    by_topic
}

#[test]
fn a_recorded_sim_run_reads_back_with_its_schemas() {
    let dir = temp_dir("rec-schemas");
    let recorded = record_sim("rec-schemas", 2, &dir);
    // Recording does not change the run.
    let plain = sonicd(&private_ipc("rec-plain"), &["--sim", "--episodes", "2"]);
    assert!(plain.status.success(), "{}", text(&plain));
    assert_eq!(
        metrics_line(&recorded),
        metrics_line(&String::from_utf8_lossy(&plain.stdout))
    );

    // Given a folder, the recorder names the file after the start time.
    let logs: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    assert_eq!(logs.len(), 1, "{logs:?}");
    let log = &logs[0];
    let name = log.file_name().unwrap().to_string_lossy();
    assert!(name.starts_with("sonicd-20"), "{name}");
    // The end of the run says where the log is and how to open it.
    assert!(
        recorded.contains(&format!("foxglove-studio {}", log.display())),
        "{recorded}"
    );

    // Every channel has its schema: the raw ones and the Foxglove ones.
    let bytes = std::fs::read(log).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("a finished file");
    let mut topics: Vec<&str> = summary
        .channels
        .values()
        .map(|c| c.topic.as_str())
        .collect();
    topics.sort_unstable();
    let mut want: Vec<&str> = Kind::ALL.iter().map(|k| k.topic()).collect();
    want.extend(sonicd::record::foxglove::ALL.iter().map(|c| c.topic));
    want.sort_unstable();
    assert_eq!(topics, want);
    for c in summary.channels.values() {
        let schema = c
            .schema
            .as_ref()
            .unwrap_or_else(|| panic!("{}: no schema", c.topic));
        assert!(!schema.data.is_empty(), "{}", c.topic);
        let kind = Kind::from_topic(&c.topic);
        if let Some(k) = kind {
            assert_eq!(schema.name, k.type_name());
        } else {
            assert_eq!(schema.encoding, "jsonschema", "{}", c.topic);
        }
    }

    // The run is described for replay: the whole config, under --sim.
    let meta = read_metadata(log, RUN_METADATA)
        .unwrap()
        .expect("run metadata");
    let info = RunInfo::from_metadata(&meta).unwrap();
    assert!(info.sim);
    let run = info.sim_run.expect("the episodes in the metadata");
    assert_eq!(
        (run.scenario.as_str(), run.test_seed, run.episodes),
        ("in-distribution", 0, 2)
    );
    let cfg = Config::from_overrides("recorded", &info.config_toml).unwrap();
    let mut want = Config::embedded().unwrap();
    want.recorder.dir = log.clone();
    assert_eq!(cfg, want);

    // Counts: one detection, track, prediction and decision message per scan; one odometry,
    // verdict and wheel command per clock tick; ticks_per_step ticks per scan; a goal per episode.
    let all = messages(log);
    let count = |k: Kind| all.iter().filter(|m| m.kind() == k).count();
    let scans = count(Kind::Scan);
    assert!(scans > 20, "{scans} scans");
    for k in [
        Kind::Detections,
        Kind::Tracks,
        Kind::Predictions,
        Kind::Decision,
    ] {
        assert_eq!(count(k), scans, "{k:?}");
    }
    let ticks = count(Kind::Clock);
    let ticks_per_step = (0.25 * cfg.rates.actuation_hz).round() as usize;
    assert_eq!(ticks, scans * ticks_per_step);
    assert_eq!(count(Kind::Odometry), ticks);
    assert_eq!(count(Kind::Wheels), ticks);
    assert_eq!(all.iter().filter(|m| verdict(m)).count(), ticks);
    assert_eq!(count(Kind::Command), 2);

    // One clock: every channel's log times go forward and lie inside the run, simulated time
    // from 0 to the last tick (the host's monotonic clock, seconds since boot, would not).
    let last_tick = all
        .iter()
        .filter(|m| m.kind() == Kind::Clock)
        .map(|m| m.header().stamp_ns)
        .max()
        .unwrap();
    let mut newest: BTreeMap<String, u64> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let topic = &m.channel.topic;
        assert!(
            m.log_time <= last_tick,
            "{topic} at {} ns, after the last tick at {last_tick} ns",
            m.log_time
        );
        let before = newest.entry(topic.clone()).or_default();
        assert!(
            m.log_time >= *before,
            "{topic} goes back from {before} to {} ns",
            m.log_time
        );
        *before = m.log_time;
    }
    for m in all.iter().filter(|m| m.kind() == Kind::Health) {
        assert!(m.header().stamp_ns <= last_tick, "{m:?}");
    }
    // The Foxglove renderings go with them, and the log channel has the run's start and end.
    let stats = summary.stats.as_ref().unwrap();
    let on = |topic: &str| {
        let id = summary
            .channels
            .values()
            .find(|c| c.topic == topic)
            .unwrap()
            .id;
        stats.channel_message_counts.get(&id).copied().unwrap_or(0) as usize
    };
    assert_eq!(on("foxglove/scan"), scans);
    assert_eq!(on("foxglove/decision"), scans);
    assert_eq!(on("foxglove/tf"), 2 * ticks);
    let log_lines: Vec<String> = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(Result::unwrap)
        .filter(|m| m.channel.topic == "foxglove/log")
        .map(|m| String::from_utf8_lossy(&m.data).into_owned())
        .collect();
    for want in ["recording started", "mode: goal", "recording stopped"] {
        assert!(
            log_lines.iter().any(|l| l.contains(want)),
            "{want}: {log_lines:?}"
        );
    }
    remove(&["rec-schemas", "rec-plain"]);
}

#[test]
fn replay_is_bit_identical_and_diverges_under_another_speed_limit() {
    let dir = temp_dir("rec-replay");
    let log = dir.join("run.mcap");
    record_sim("rec-replay", 2, &log);
    let scans = messages(&log)
        .iter()
        .filter(|m| m.kind() == Kind::Scan)
        .count() as u64;

    let (code, out) = replay(&log, &[]);
    assert_eq!(code, Some(0), "{out}");
    assert!(out.contains("bit-identical"), "{out}");
    assert_eq!(row(&out, "sonic/decision"), [scans, scans, scans, 0]);
    let [recorded, replayed, identical, cut] = row(&out, "sonic/wheels");
    assert!(recorded > scans && replayed == recorded && identical == recorded && cut == 0);

    // The same inputs through a pipeline with another speed limit: the policy decides the same
    // from the same recorded scans and odometry, and the clipped wheel commands differ.
    let slow = dir.join("slow.toml");
    std::fs::write(&slow, "[robot]\nmax_speed_mps = 0.5\n").unwrap();
    let (code, out) = replay(&log, &["--config", slow.to_str().unwrap()]);
    assert_eq!(code, Some(1), "{out}");
    assert!(out.contains("overridden by"), "{out}");
    assert!(
        out.contains("diverged: first at sonic/wheels") && out.contains("field wheels_rad_s["),
        "{out}"
    );
    let [recorded, _, identical, _] = row(&out, "sonic/wheels");
    assert!(identical < recorded, "{out}");

    // An mcap without the recorder node's description is refused as bad input.
    let bare = dir.join("bare.mcap");
    Recorder::create(&dir, "bare", RecorderConfig::default())
        .unwrap()
        .finish()
        .unwrap();
    let (code, out) = replay(&bare, &[]);
    assert_eq!(code, Some(2), "{out}");
    assert!(
        out.contains("bare.mcap") && out.contains("metadata"),
        "{out}"
    );
    remove(&["rec-replay"]);
}

/// A recording written before the codec was derived from the field lists (sonicd at d383bb1, the
/// hand-written encoder: `sonicd --sim --episodes 1 --record run.mcap`, cut at 50,000 bytes and
/// completed by `sonicd recover`): every raw message decodes and encodes again to the recorded
/// bytes, every schema text is the one written now, and its replay is bit-identical.
#[test]
fn a_recording_of_the_hand_written_codec_reads_back_byte_for_byte() {
    let log = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/sim-d383bb1.mcap");
    let bytes = std::fs::read(&log).unwrap();
    let mut seen = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.message_encoding != RAW_ENCODING {
            continue;
        }
        let kind = Kind::from_topic(&m.channel.topic).unwrap();
        let schema = m.channel.schema.as_ref().unwrap();
        assert_eq!(schema.name, kind.type_name());
        assert_eq!(
            String::from_utf8_lossy(&schema.data),
            kind.layout(),
            "{kind:?}"
        );
        let decoded = LoggedMessage::decode(kind, &m.data).unwrap();
        let mut again = Vec::new();
        decoded.encode(&mut again);
        assert_eq!(again, &m.data[..], "{kind:?} #{}", m.sequence);
        // How many, and how many with entries in their counted array.
        let entries = match &decoded {
            LoggedMessage::Scan(s) => s.count,
            LoggedMessage::Detections(d) => d.count,
            LoggedMessage::Tracks(t) => t.count,
            LoggedMessage::Predictions(p) => p.count,
            LoggedMessage::Health(h) => h.stage_count,
            _ => 1,
        };
        let tally: &mut [u32; 2] = seen.entry(kind.topic()).or_default();
        tally[0] += 1;
        tally[1] += u32::from(entries > 0);
    }
    assert_eq!(seen.len(), Kind::ALL.len(), "{seen:?}");
    assert!(seen.values().all(|[_, full]| *full > 0), "{seen:?}");

    let (code, out) = replay(&log, &[]);
    assert_eq!(code, Some(0), "{out}");
    assert!(out.contains("bit-identical"), "{out}");
}

/// Waits for `child` to exit, at most `limit`.
fn wait(child: &mut Child, limit: Duration) -> ExitStatus {
    let end = Instant::now() + limit;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        assert!(Instant::now() < end, "still running after {limit:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn signal(child: &Child, sig: i32) {
    // SAFETY: kill(2) on the pid of a child we have not reaped.
    assert_eq!(unsafe { libc::kill(child.id() as i32, sig) }, 0);
}

#[test]
fn threads_and_processes_record_the_same_run() {
    let dir = temp_dir("rec-procs");
    let threads = dir.join("threads.mcap");
    record_sim("rec-threads", 1, &threads);

    let ipc = private_ipc("rec-procs");
    let procs = dir.join("procs.mcap");
    let mut recorder = spawn_sim(
        &ipc,
        &["node", "recorder", "--record", procs.to_str().unwrap()],
    );
    let nodes = pipeline_processes(&ipc);
    // The simulator is told of the recorder too, so that it waits for it.
    let out = sonicd(
        &ipc,
        &[
            "--sim",
            "--external-nodes",
            "--episodes",
            "1",
            "--record",
            procs.to_str().unwrap(),
        ],
    );
    assert!(out.status.success(), "{}", text(&out));
    // The recorder as a process of its own finishes its file on SIGTERM.
    signal(&recorder, libc::SIGTERM);
    let status = wait(&mut recorder, Duration::from_secs(20));
    drop(nodes);
    assert!(status.success(), "recorder: {status:?}");

    assert_eq!(run_content(&procs), run_content(&threads));
    let (code, out) = replay(&procs, &[]);
    assert_eq!(code, Some(0), "{out}");
    remove(&["rec-procs", "rec-threads"]);
}

#[test]
fn sigterm_and_sigint_leave_a_finished_file_that_replays() {
    for (tag, sig) in [("rec-term", libc::SIGTERM), ("rec-int", libc::SIGINT)] {
        let dir = temp_dir(tag);
        let log = dir.join("run.mcap");
        let ipc = private_ipc(tag);
        let mut child = spawn_sim(
            &ipc,
            &["--episodes", "1000", "--record", log.to_str().unwrap()],
        );
        // Stop it once a few chunks are out, well inside the run.
        let end = Instant::now() + Duration::from_secs(60);
        while std::fs::metadata(&log).map_or(0, |m| m.len()) < 300_000 {
            assert!(Instant::now() < end, "{tag}: the log does not grow");
            assert!(child.try_wait().unwrap().is_none(), "{tag}: ended early");
            std::thread::sleep(Duration::from_millis(20));
        }
        signal(&child, sig);
        let status = wait(&mut child, Duration::from_secs(20));
        // Ended through its own stop path, not killed by the signal.
        assert!(status.code().is_some(), "{tag}: {status:?}");

        let bytes = std::fs::read(&log).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap();
        assert!(summary.is_some(), "{tag}: no summary");
        assert!(messages(&log).len() > 1000, "{tag}");
        let (code, out) = replay(&log, &[]);
        assert_eq!(code, Some(0), "{tag}: {out}");
        remove(&[tag]);
    }
}
