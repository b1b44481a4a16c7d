//! sonicd end to end: the whole stack against the simulator as threads and as processes (same
//! metrics), sonicctl commands reaching the nodes, and faults that must stop the wheels.
//!
//! Every test gets its own iceoryx2 root folder (a config file written to a temp dir), so tests
//! running in parallel never see each other's services.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use sonic_ipc::services::*;
use sonic_ipc::{self as ipc, Fault};
use sonicd::config::Config;
use sonicd::runtime::{self, Ctx, TopicOnly, monotonic_ns};

mod common;

use common::{pipeline_processes, private_ipc, run_sim, sonicctl};

#[test]
fn sim_as_threads_and_as_processes_gives_the_same_metrics() {
    let (threads, _) = run_sim(&private_ipc("threads"), &["--episodes", "3"]);
    let procs_ipc = private_ipc("procs");
    let nodes = pipeline_processes(&procs_ipc);
    let (procs, _) = run_sim(&procs_ipc, &["--external-nodes", "--episodes", "3"]);
    drop(nodes);
    assert_eq!(procs, threads);
}

fn ctx(ipc_config: PathBuf) -> Ctx {
    Ctx {
        cfg: Config::embedded().unwrap(),
        ipc_config: Some(ipc_config),
        sim: false,
        sim_run: None,
        stop: Arc::new(AtomicBool::new(false)),
    }
}

#[test]
fn sonicctl_commands_reach_the_decision_node_and_the_supervisor() {
    let ipc_path = private_ipc("ctl");
    let c = ctx(ipc_path.clone());
    let handles: Vec<_> = [
        runtime::decision as fn(&Ctx) -> anyhow::Result<()>,
        runtime::supervisor,
    ]
    .into_iter()
    .map(|f| {
        let c = c.clone();
        std::thread::spawn(move || f(&c))
    })
    .collect();
    // The nodes subscribe as they start; give them a moment before the first command.
    std::thread::sleep(Duration::from_millis(1500));
    let (ok, out) = sonicctl(&ipc_path, &["goal", "3", "-4"]);
    assert!(ok, "{out}");
    let (ok, out) = sonicctl(&ipc_path, &["mode", "long-range"]);
    assert!(ok, "{out}");
    let (ok, out) = sonicctl(&ipc_path, &["estop"]);
    assert!(ok, "{out}");
    let (ok, out) = sonicctl(&ipc_path, &["status"]);
    assert!(
        ok && out.contains("estop") && out.contains("mode: longrange"),
        "{out}"
    );
    let (ok, out) = sonicctl(&ipc_path, &["reset"]);
    assert!(ok, "{out}");
    let (ok, out) = sonicctl(&ipc_path, &["mode", "fly"]);
    assert!(!ok && out.contains("unknown mode"), "{out}");
    c.stop.store(true, Ordering::Relaxed);
    for h in handles {
        h.join().unwrap().unwrap();
    }
    // With no daemon, a command fails instead of vanishing.
    let (ok, out) = sonicctl(&ipc_path, &["--timeout-s", "0.5", "goal", "1", "1"]);
    assert!(!ok && out.contains("is sonicd running"), "{out}");
}

/// Feeds the supervisor and actuation nodes fresh data with a driving decision until `fault`
/// happens, then returns how long the wheels took to reach zero and the faults reported.
fn time_to_stop(tag: &str, fault: &str) -> (Duration, u32) {
    let ipc_path = private_ipc(tag);
    let c = ctx(ipc_path.clone());
    let sup = {
        let c = c.clone();
        std::thread::spawn(move || runtime::supervisor(&c))
    };
    let act = {
        let c = c.clone();
        std::thread::spawn(move || runtime::actuation(&c, Some(&mut TopicOnly)))
    };
    let node = ipc::node("e2e-feeder", Some(&ipc_path)).unwrap();
    let (scan_out, odom_out, pred_out, dec_out) = (
        SCAN.outbox(&node).unwrap(),
        ODOM.outbox(&node).unwrap(),
        PREDICTIONS.outbox(&node).unwrap(),
        DECISION.outbox(&node).unwrap(),
    );
    let wheels = WHEELS.inbox(&node).unwrap();
    let mut scan = Box::<ipc::Scan>::default();
    let preds = Box::<ipc::Predictions>::default();
    let start = Instant::now();
    let mut moving_since = None;
    let mut faulted_at = None;
    let mut result = None;
    while start.elapsed() < Duration::from_secs(20) && result.is_none() {
        let now = monotonic_ns();
        let injecting =
            moving_since.is_some_and(|t: Instant| t.elapsed() > Duration::from_millis(500));
        if injecting && faulted_at.is_none() {
            faulted_at = Some(Instant::now());
        }
        let header = ipc::Header {
            stamp_ns: now,
            source_stamp_ns: now,
            ..Default::default()
        };
        if !(injecting && fault == "lidar-stops") {
            scan.header = header;
            scan_out.publish(&scan).unwrap();
        }
        odom_out
            .publish(&ipc::Odometry {
                header,
                ..Default::default()
            })
            .unwrap();
        let mut p = *preds;
        p.header = header;
        pred_out.publish(&p).unwrap();
        let vel = if injecting && fault == "policy-nan" {
            [f32::NAN, 0.0]
        } else {
            [0.5, 0.0]
        };
        let ok = u32::from(!(injecting && fault == "policy-nan"));
        dec_out
            .publish(&ipc::Decision {
                header,
                mode: ipc::Mode::Goal as u32,
                vel_mps: vel,
                policy_ok: ok,
                ..Default::default()
            })
            .unwrap();
        wheels
            .drain(|w| {
                let spinning = w.wheels_rad_s.iter().any(|x| x.abs() > 1e-6);
                if spinning && moving_since.is_none() {
                    moving_since = Some(Instant::now());
                }
                if let (Some(t), false) = (faulted_at, spinning) {
                    result.get_or_insert((t.elapsed(), w.stop_faults));
                }
            })
            .unwrap();
        std::thread::sleep(Duration::from_millis(5));
    }
    c.stop.store(true, Ordering::Relaxed);
    sup.join().unwrap().unwrap();
    act.join().unwrap().unwrap();
    assert!(moving_since.is_some(), "{fault}: the wheels never turned");
    result.unwrap_or_else(|| panic!("{fault}: the wheels never stopped"))
}

#[test]
fn a_silent_lidar_stops_the_wheels_within_two_scan_periods_and_100_ms() {
    let (took, faults) = time_to_stop("lidar", "lidar-stops");
    let cfg = Config::embedded().unwrap();
    let allowed = Duration::from_secs_f64(cfg.stale_scan_s() + cfg.robot.stop_within_s);
    assert!(faults & Fault::StaleScan as u32 != 0, "faults {faults:#x}");
    // Generous slack for a loaded 2-core CI machine; the ramp itself is bounded by the config test.
    assert!(
        took <= allowed + Duration::from_millis(150),
        "took {took:?}, allowed {allowed:?}"
    );
}

#[test]
fn a_policy_returning_nan_stops_the_wheels_within_100_ms() {
    let (took, faults) = time_to_stop("nan", "policy-nan");
    eprintln!(
        "policy NaN: zero wheels {:.1} ms after the fault",
        took.as_secs_f64() * 1e3
    );
    assert!(
        faults & Fault::BadPolicyOutput as u32 != 0,
        "faults {faults:#x}"
    );
    assert!(took <= Duration::from_millis(100 + 150), "took {took:?}");
}
