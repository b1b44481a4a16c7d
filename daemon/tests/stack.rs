//! The node cores in one thread (`sonicd::stack`, what the latency and memory benchmarks and the
//! allocation test measure) run exactly what `sonicd --sim` runs over iceoryx2: the same episodes
//! give the same metrics. `sonic-ablate` replaces perception stages by the simulator's truth:
//! what the tracker and the decision then see is that truth, and nothing else.

mod common;

use common::{numbers, private_ipc, run_sim};
use sonic_sim::lidar::LidarConfig;
use sonic_sim::metrics::{Summary, table_row};
use sonic_sim::world::WorldConfig;
use sonicd::config::Config;
use sonicd::stack::{Perception, SimWorld, Stack, start_episode, step};
use std::process::Command;

const EPISODES: usize = 6;

#[test]
fn the_stack_in_one_thread_gives_the_metrics_of_sonicd_sim() {
    let (daemon, _) = run_sim(
        &private_ipc("stack"),
        &["--episodes", &EPISODES.to_string()],
    );

    let cfg = Config::embedded().unwrap();
    let (planner, dt) = sonicd::runtime::planner(&cfg).unwrap();
    let mut stack = Stack::new(&cfg, planner, dt).unwrap();
    let mut sim = SimWorld::new(&WorldConfig::default(), &LidarConfig::default(), &cfg, 0).unwrap();
    start_episode(&mut stack, &mut sim);
    let mut episodes = Vec::new();
    while episodes.len() < EPISODES {
        episodes.extend(step(&mut stack, &mut sim));
    }
    let row = table_row("stack", "", &Summary::of(&episodes), None);
    assert_eq!(numbers(&row), numbers(&daemon), "{row}\n{daemon}");

    // So does `sonic-ablate` with the LiDAR's perception.
    let out = Command::new(env!("CARGO_BIN_EXE_sonic-ablate"))
        .args(["--perception", "lidar", "--episodes", &EPISODES.to_string()])
        .output()
        .unwrap();
    assert!(out.status.success());
    let ablate = String::from_utf8_lossy(&out.stdout);
    let row = ablate.lines().nth(2).unwrap();
    assert_eq!(numbers(row), numbers(&daemon), "{ablate}\n{daemon}");
}

/// Ground-truth tracks are the visible humans as they are; ground-truth detections are the
/// humans in the LiDAR's range, at their true centres.
#[test]
fn the_ablations_put_the_truth_in_place_of_perception() {
    let cfg = Config::embedded().unwrap();
    let (planner, dt) = sonicd::runtime::planner(&cfg).unwrap();
    let mut stack = Stack::new(&cfg, planner, dt).unwrap();
    let mut sim = SimWorld::new(&WorldConfig::default(), &LidarConfig::default(), &cfg, 0).unwrap();
    start_episode(&mut stack, &mut sim);
    for _ in 0..20 {
        step(&mut stack, &mut sim);
    }
    let odom = sim.odom();
    let robot = nalgebra::Vector2::new(f64::from(odom.pos_m[0]), f64::from(odom.pos_m[1]));
    let (scan, truth) = sim.scan_and_truth();

    stack.perceive_as(Perception::TrueDetections, scan, &odom, &truth);
    let in_range: Vec<[f32; 2]> = truth
        .humans
        .iter()
        .filter(|h| (h.pos - robot).norm() - h.radius_m <= truth.lidar_range_m)
        .map(|h| [h.pos.x as f32, h.pos.y as f32])
        .collect();
    let detected: Vec<[f32; 2]> = stack.detections.items[..stack.detections.count as usize]
        .iter()
        .map(|d| d.pos_m)
        .collect();
    assert_eq!(detected, in_range);

    stack.perceive_as(Perception::TrueTracks, scan, &odom, &truth);
    let visible: Vec<_> = truth.humans.iter().filter(|h| h.visible).collect();
    assert!(!visible.is_empty() && visible.len() < truth.humans.len());
    assert_eq!(stack.tracks.count as usize, visible.len());
    for (t, h) in stack.tracks.items.iter().zip(&visible) {
        assert_eq!(t.id, u64::from(h.person_id));
        assert_eq!(t.pos_m, [h.pos.x as f32, h.pos.y as f32]);
        assert_eq!(t.vel_mps, [h.vel.x as f32, h.vel.y as f32]);
        assert_eq!((t.radius_m, t.reported), (h.radius_m as f32, 1));
    }
}
