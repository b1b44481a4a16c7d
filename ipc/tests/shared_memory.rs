//! Real iceoryx2 shared memory between two processes: the test binary re-runs itself as the
//! publisher, and the parent receives through a WaitSet-ready inbox.

use std::process::Command;
use std::time::{Duration, Instant};

use sonic_ipc::{Scan, ScanPoint, Topic, node};

const CHILD_ENV: &str = "SONIC_IPC_TEST_CHILD";
const SAMPLES: u64 = 50;

fn topic(tag: &str) -> &'static Topic<Scan> {
    Box::leak(Box::new(Topic::new(
        Box::leak(format!("sonic-test/{tag}/scan").into_boxed_str()),
        64,
    )))
}

fn config() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/iceoryx2.toml")
}

/// Runs only as the child: publishes numbered scans once the parent's subscriber is there.
#[test]
fn child_publisher() {
    let Ok(tag) = std::env::var(CHILD_ENV) else {
        return;
    };
    let n = node("child", Some(&config())).unwrap();
    let out = topic(&tag).outbox(&n).unwrap();
    let mut scan = Scan::default();
    for seq in 1..=SAMPLES {
        scan.header.seq = seq;
        scan.count = 3;
        scan.points[..3].copy_from_slice(&[
            ScanPoint {
                angle_rad: 0.5,
                range_m: seq as f32,
                quality: 47,
            },
            ScanPoint {
                angle_rad: 1.0,
                range_m: 0.0,
                quality: 0,
            },
            ScanPoint {
                angle_rad: 6.0,
                range_m: 11.5,
                quality: 47,
            },
        ]);
        out.publish(&scan).unwrap();
        std::thread::sleep(Duration::from_millis(2));
    }
}

#[test]
fn scans_cross_a_process_boundary_in_order_and_intact() {
    let tag = format!("p{}", std::process::id());
    let n = node("parent", Some(&config())).unwrap();
    let inbox = topic(&tag).inbox(&n).unwrap();
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "child_publisher", "--nocapture"])
        .env(CHILD_ENV, &tag)
        .spawn()
        .unwrap();
    let mut seqs = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(20);
    while seqs.last() != Some(&SAMPLES) && Instant::now() < deadline {
        inbox.wait(Duration::from_millis(100)).unwrap();
        inbox
            .drain(|s| {
                assert_eq!(s.points()[0].range_m, s.header.seq as f32);
                assert_eq!(
                    s.points()[2],
                    ScanPoint {
                        angle_rad: 6.0,
                        range_m: 11.5,
                        quality: 47
                    }
                );
                seqs.push(s.header.seq);
            })
            .unwrap();
    }
    assert!(child.wait().unwrap().success());
    assert_eq!(seqs.last(), Some(&SAMPLES), "received {seqs:?}");
    assert!(
        seqs.windows(2).all(|w| w[0] < w[1]),
        "out of order: {seqs:?}"
    );
    // The 64-deep buffer and the 2 ms pacing lose nothing.
    assert_eq!(seqs.len() as u64, SAMPLES, "received {seqs:?}");
}

#[test]
fn the_shipped_config_loads_and_a_bad_path_is_named() {
    node("config-check", Some(&config())).unwrap();
    let e = node(
        "config-check",
        Some(std::path::Path::new("/nonexistent/iceoryx2.toml")),
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("/nonexistent/iceoryx2.toml"), "{e}");
}
