//! `sonicd --sim` with the devices back on the byte path: the world's scans through the RPLIDAR
//! emulator over a pty (`--lidar emulated`, still lockstep and deterministic), and the wheels on
//! the simulated ROSMASTER board over a pty (`--base pty`, at wall-clock rate).

mod common;

use std::process::Command;

use common::{SONICD, numbers, private_ipc, run_sim};

/// One device run at a time: the emulated LiDAR turns at a fixed rate, so that a parallel run
/// would only slow both (a lidar node that misses a revolution gets the step's scan again on the
/// next one).
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn sim(tag: &str, args: &[&str]) -> (String, String) {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    run_sim(&private_ipc(tag), args)
}

/// The PL column (mean path length, m) of a metrics row.
fn path_length_m(row: &str) -> f64 {
    let cell = row.split('|').nth(7).unwrap();
    cell.split_whitespace().next().unwrap().parse().unwrap()
}

/// A real A1 sends what the emulator sends (a clockwise sweep, quarter millimetres, 1/64
/// degree); the detector reads any scan at that resolution in bearing order, so the wire changes
/// nothing: the same episodes give the same metrics as the simulator's own scans (and, the
/// direct path being deterministic, the same metrics every run).
#[test]
fn scans_through_the_emulated_rplidar_give_the_metrics_of_the_direct_path() {
    let episodes = ["--episodes", "3"];
    let (emulated, log) = sim(
        "emulated",
        &[&episodes[..], &["--lidar", "emulated"]].concat(),
    );
    assert!(emulated.starts_with("| sonicd (perception in the loop, RPLIDAR emulator)"));
    assert!(
        log.contains("lidar scanning"),
        "the driver never scanned:\n{log}"
    );
    let (direct, _) = sim("direct", &episodes);
    assert_eq!(numbers(&emulated), numbers(&direct), "{emulated}\n{direct}");
}

#[test]
fn the_board_on_a_pty_moves_the_robot() {
    let (row, log) = sim(
        "board-pty",
        &["--episodes", "1", "--lidar", "emulated", "--base", "pty"],
    );
    assert!(row.contains("ROSMASTER board on a pty"), "{row}");
    assert!(log.contains("motor board connected"), "{log}");
    assert!(path_length_m(&row) > 1.0, "{row}");
}

#[test]
fn the_board_on_a_pty_needs_the_actuation_node_in_the_simulator() {
    let ipc = private_ipc("board-external");
    let out = Command::new(SONICD)
        .args(["--sim", "--base", "pty", "--external-nodes"])
        .args(["--ipc-config", ipc.to_str().unwrap()])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("--external-nodes"),
        "{stderr}"
    );
}
