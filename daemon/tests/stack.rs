//! The node cores in one thread (`sonicd::stack`, what the latency and memory benchmarks and the
//! allocation test measure) run exactly what `sonicd --sim` runs over iceoryx2: the same episodes
//! give the same metrics.

mod common;

use common::{numbers, private_ipc, run_sim};
use sonic_sim::lidar::LidarConfig;
use sonic_sim::metrics::{Summary, table_row};
use sonic_sim::world::WorldConfig;
use sonicd::config::Config;
use sonicd::stack::{SimWorld, Stack, start_episode, step};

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
}
