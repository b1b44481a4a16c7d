//! Damaged logs: whatever the damage, the reader returns an error naming it in one line (or, for
//! a file cut short, the messages before the cut), never panics, never aborts on a length it
//! trusted. A recording is damaged in every byte, in every record's length, cut at many points and
//! garbled at random, and each result goes through what `sonicd replay` and `sonicd recover` do
//! with a file (the deterministic twin of the `daemon/fuzz` target `log_reader`). The real
//! `sonicd replay` then gets three damages (header length, footer length, a byte outside the
//! chunks), and must exit with status 2 and one line.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use common::{SONICD, private_ipc, temp_dir};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sonic_alloc_count::{CountingAlloc, heap_use_during};
use sonic_ipc as ipc;
use sonicd::config::Config;
use sonicd::record::node::{RUN_METADATA, RunInfo, SimRun};
use sonicd::record::{Recorder, RecorderConfig, read_log, read_metadata, recover};

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

/// A small finished recording: run metadata, a few hundred messages in several chunks (raw
/// channels only, which keeps it small).
fn recording(dir: &Path) -> Vec<u8> {
    let config = RecorderConfig {
        chunk_bytes: 4096,
        foxglove: false,
        ..RecorderConfig::default()
    };
    let mut rec = Recorder::create(dir, "good", config).unwrap();
    let run = SimRun {
        scenario: "in-distribution".into(),
        test_seed: 0,
        episodes: 1,
    };
    let info = RunInfo::of(&Config::embedded().unwrap(), Some(&run)).unwrap();
    rec.add_metadata(RUN_METADATA, info.to_metadata()).unwrap();
    for seq in 1..=60u64 {
        let header = ipc::Header {
            seq,
            stamp_ns: seq * 20_000_000,
            source_stamp_ns: seq * 20_000_000,
            epoch: 1,
            reserved: 0,
        };
        rec.record(&header).unwrap();
        rec.record(&ipc::Odometry {
            header,
            pos_m: [seq as f32 * 0.01, 0.5],
            ..Default::default()
        })
        .unwrap();
        rec.record(&ipc::WheelCommand {
            header,
            wheels_rad_s: [1.0, 1.0, 1.0, 1.0],
            ..Default::default()
        })
        .unwrap();
    }
    rec.finish().unwrap();
    std::fs::read(dir.join("good.mcap")).unwrap()
}

/// The offsets of the top-level records: (start, opcode, length).
fn records(bytes: &[u8]) -> Vec<(usize, u8, u64)> {
    let mut out = Vec::new();
    let mut at = 8;
    while at + 9 <= bytes.len() - 8 {
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap());
        out.push((at, bytes[at], len));
        at += 9 + len as usize;
    }
    out
}

/// Reads `path` as replay and recover do. Ok(messages) or the first error, which must be one
/// line and the reader's last item.
fn read_all(path: &Path, copy: &Path) -> Result<usize, String> {
    let one_line = |e: String| {
        assert!(!e.contains('\n'), "a multi-line error: {e}");
        e
    };
    read_metadata(path, RUN_METADATA).map_err(|e| one_line(e.to_string()))?;
    let mut n = 0;
    let mut log = read_log(path).map_err(|e| one_line(e.to_string()))?;
    while let Some(m) = log.next() {
        if let Err(e) = m {
            assert!(log.next().is_none(), "an item after the error {e}");
            return Err(one_line(e.to_string()));
        }
        n += 1;
    }
    recover(path, copy).map_err(|e| one_line(e.to_string()))?;
    Ok(n)
}

#[test]
fn no_damage_panics_or_passes_unseen() {
    let dir = temp_dir("corrupt-lib");
    let good = recording(&dir);
    let (path, copy) = (dir.join("bad.mcap"), dir.join("copy.mcap"));
    let mut inputs: Vec<(String, Vec<u8>)> = Vec::new();
    // Every byte of the records at both ends (header, schemas, metadata; summary, footer), every
    // 31st in between.
    let ends = |at: usize| at < 2048 || at + 512 > good.len() || at.is_multiple_of(31);
    for at in (0..good.len()).filter(|&at| ends(at)) {
        let mut b = good.clone();
        b[at] ^= 0xff;
        inputs.push((format!("byte {at} inverted"), b));
    }
    for (start, opcode, len) in records(&good) {
        for bad in [
            u64::MAX,
            1 << 56,
            1 << 40,
            len + 1,
            len.saturating_sub(1),
            0,
        ] {
            let mut b = good.clone();
            b[start + 1..start + 9].copy_from_slice(&bad.to_le_bytes());
            inputs.push((format!("record 0x{opcode:02x} at {start}: length {bad}"), b));
        }
    }
    for cut in (0..good.len()).step_by(61) {
        inputs.push((format!("cut at {cut}"), good[..cut].to_vec()));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    for k in 0..1000 {
        let mut b = good.clone();
        for _ in 0..rng.random_range(1..8) {
            let at = rng.random_range(0..b.len());
            b[at] = rng.random();
        }
        inputs.push((format!("random damage {k}"), b));
    }
    let started = Instant::now();
    let mut refused = 0;
    for (what, bytes) in &inputs {
        std::fs::write(&path, bytes).unwrap();
        let r = std::panic::catch_unwind(|| read_all(&path, &copy));
        match r {
            Ok(Ok(_)) => {}
            Ok(Err(_)) => refused += 1,
            Err(_) => panic!("{what}: the reader panicked"),
        }
    }
    eprintln!(
        "{} damaged logs ({} bytes each) read in {:.1} s, {refused} refused",
        inputs.len(),
        good.len(),
        started.elapsed().as_secs_f64()
    );

    // Damage outside the chunks (here in the header's library name) is caught by the data
    // section's CRC, instead of being read as if nothing happened.
    let at = good
        .windows(7)
        .position(|w| w == b"sonicd ")
        .expect("the library name");
    let mut b = good.clone();
    b[at] = b'S';
    std::fs::write(&path, &b).unwrap();
    let e = read_all(&path, &copy).unwrap_err();
    assert!(e.contains("bad.mcap"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A damaged length costs no more memory than the file holds: the mcap reader asks for as many
/// bytes as a record's length says (here 200 MiB, under the reader's 256 MiB limit, in a file of
/// 512 bytes) and sizes its buffer to the request, but only what the file still has is asked of
/// it. The file then ends inside its header record, as a cut-off file does.
#[test]
fn a_damaged_length_allocates_no_more_than_the_file_holds() {
    let dir = temp_dir("corrupt-length");
    let mut b = recording(&dir);
    b.truncate(512);
    b[9..17].copy_from_slice(&(200u64 << 20).to_le_bytes());
    let path = dir.join("long.mcap");
    std::fs::write(&path, &b).unwrap();
    let ((messages, truncated), used) = heap_use_during(|| {
        let mut log = read_log(&path).unwrap();
        (log.by_ref().count(), log.truncated())
    });
    assert_eq!((messages, truncated), (0, true));
    assert!(
        used.bytes < 1 << 20,
        "reading asked for {} bytes",
        used.bytes
    );
    let (metadata, used) = heap_use_during(|| read_metadata(&path, RUN_METADATA).unwrap());
    assert_eq!(metadata, None);
    assert!(
        used.bytes < 1 << 20,
        "reading the metadata asked for {} bytes",
        used.bytes
    );
    let _ = std::fs::remove_dir_all(&dir);
}

fn replay(log: &Path) -> (Option<i32>, String) {
    let out = Command::new(SONICD)
        .arg("replay")
        .arg(log)
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn sonicd_replay_refuses_a_damaged_log_with_one_line() {
    let dir = temp_dir("corrupt-bin");
    let log = dir.join("run.mcap");
    let out = Command::new(SONICD)
        .args([
            "--sim",
            "--episodes",
            "1",
            "--record",
            log.to_str().unwrap(),
        ])
        .args(["--ipc-config", private_ipc("corrupt-bin").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    assert_eq!(replay(&log).0, Some(0), "the undamaged log replays");
    let good = std::fs::read(&log).unwrap();
    let footer = records(&good)
        .into_iter()
        .find(|r| r.1 == 0x02)
        .expect("a footer")
        .0;
    let header_text = good.windows(7).position(|w| w == b"sonicd ").unwrap();
    let damage: [(&str, usize, &[u8]); 3] = [
        ("header length", 16, &[0x40]),
        ("footer length", footer + 7, &[0xf0]),
        ("outside the chunks", header_text, b"S"),
    ];
    for (what, at, with) in damage {
        let mut b = good.clone();
        b[at..at + with.len()].copy_from_slice(with);
        let path: PathBuf = dir.join("damaged.mcap");
        std::fs::write(&path, &b).unwrap();
        let (code, stderr) = replay(&path);
        assert_eq!(code, Some(2), "{what}: {stderr}");
        assert_eq!(stderr.lines().count(), 1, "{what}: {stderr}");
        assert!(stderr.contains("damaged.mcap"), "{what}: {stderr}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The logs on which the fuzzer made the mcap crate panic (`daemon/fuzz/regressions`): the
/// library and `sonicd replay` refuse each in one line that names the file.
#[test]
fn the_fuzzers_reproducers_are_refused() {
    let dir = temp_dir("corrupt-regressions");
    let found: Vec<PathBuf> =
        std::fs::read_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/regressions"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
    assert!(found.len() >= 2, "{found:?}");
    for path in found {
        let name = path.file_name().unwrap().to_str().unwrap().to_owned();
        let e = read_all(&path, &dir.join("copy.mcap")).unwrap_err();
        assert!(e.contains(&name), "{e}");
        let (code, stderr) = replay(&path);
        assert_eq!(code, Some(2), "{name}: {stderr}");
        // Besides the error, the warnings on the recorded config (an older recording's
        // deprecated fields), one line each.
        let error: Vec<&str> = stderr.lines().filter(|l| !l.contains(" WARN ")).collect();
        assert_eq!(error.len(), 1, "{name}: {stderr}");
        assert!(error[0].contains(&name), "{name}: {stderr}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
