//! `sonic-ablate`: the stack of `sonicd --sim` in one thread (`sonicd::stack`, the same episodes
//! and metrics), with one perception stage after another replaced by the simulator's truth, so
//! that the gap between `sonicd --sim` and ground truth can be attributed stage by stage.
//!
//! `cargo run --release -p sonicd --bin sonic-ablate -- --perception true-tracks --episodes 500`

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Parser;
use sonic_sim::lidar::LidarConfig;
use sonic_sim::metrics::{Summary, TABLE_HEADER, table_row};
use sonic_sim::world::{Scenario, WorldConfig};
use sonicd::config::Config;
use sonicd::stack::{Perception, SimWorld, Stack, start_episode, step_as};

/// The stack of `sonicd --sim` in one thread, with perception stages replaced by the truth.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    /// Where the decision's view of the people comes from.
    #[arg(long, value_enum, default_value_t = Perception::Lidar)]
    perception: Perception,
    /// Episodes to run.
    #[arg(long, default_value_t = 500, value_parser = clap::value_parser!(u32).range(1..))]
    episodes: u32,
    /// Scenario (in-distribution, rushing, social-force).
    #[arg(long, default_value = "in-distribution")]
    scenario: String,
    /// Test seed (episodes are drawn as `sonic-eval` and `sonicd --sim` draw them).
    #[arg(long, default_value_t = 0)]
    seed: u32,
    /// sonicd configuration file (TOML); fields left out keep the embedded defaults.
    #[arg(long)]
    config: Option<PathBuf>,
}

fn main() -> anyhow::Result<()> {
    let args: Args = sonicd::cli::parse("sonic-ablate");
    let cfg = match &args.config {
        Some(path) => Config::load(path)?,
        None => Config::embedded()?,
    };
    let world = WorldConfig {
        scenario: Scenario::from_name(&args.scenario)?,
        ..WorldConfig::default()
    };
    let (planner, dt_s) = sonicd::runtime::planner(&cfg).context("the planner")?;
    let mut stack = Stack::new(&cfg, planner, dt_s)?;
    let mut sim = SimWorld::new(&world, &LidarConfig::default(), &cfg, args.seed)?;
    let started = Instant::now();
    start_episode(&mut stack, &mut sim);
    let mut episodes = Vec::with_capacity(args.episodes as usize);
    while episodes.len() < args.episodes as usize {
        episodes.extend(step_as(args.perception, &mut stack, &mut sim));
    }
    let name = format!("stack, perception {:?}", args.perception);
    println!("{TABLE_HEADER}");
    println!(
        "{}",
        table_row(&name, world.scenario.name(), &Summary::of(&episodes), None)
    );
    println!(
        "{} episodes in {:.1} s",
        episodes.len(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
