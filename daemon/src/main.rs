//! `sonicd`: the SoNIC navigation daemon.
//!
//! - `sonicd --sim`: the whole stack (perception in the loop) against the simulator, episodes back
//!   to back, printing the paper's metrics.
//! - `sonicd node NAME`: one node as a process of its own, over the same iceoryx2 services.
//! - `sonicd check-config`: validates the configuration and the model, then exits.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;
use clap::{Parser, Subcommand};
use sonic_sim::lidar::LidarConfig;
use sonic_sim::metrics::{Summary, TABLE_HEADER, table_row};
use sonic_sim::world::{Scenario, WorldConfig};
use sonicd::config::Config;
use sonicd::runtime::{self, Ctx, TopicOnly};
use sonicd::sim::{self, SimOptions};

/// The SoNIC navigation daemon.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Configuration file (TOML); fields left out keep the embedded defaults.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    /// iceoryx2 configuration file (default: iceoryx2's own search, ./config/iceoryx2.toml first).
    #[arg(long, global = true)]
    ipc_config: Option<PathBuf>,
    /// Run against the simulator instead of the hardware.
    #[arg(long, global = true)]
    sim: bool,
    /// Simulation: episodes to run.
    #[arg(long, default_value_t = 20)]
    episodes: u32,
    /// Simulation: scenario (in-distribution, rushing, social-force).
    #[arg(long, default_value = "in-distribution")]
    scenario: String,
    /// Simulation: test seed.
    #[arg(long, default_value_t = 0)]
    seed: u32,
    /// Simulation: pace at wall-clock rate instead of as fast as the nodes go.
    #[arg(long)]
    realtime: bool,
    /// Simulation: the nodes run as separate `sonicd node NAME --sim` processes.
    #[arg(long)]
    external_nodes: bool,
    #[command(subcommand)]
    command: Option<Cmd>,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Run one node (perception, prediction, decision, supervisor, actuation).
    Node {
        /// Node name.
        name: String,
    },
    /// Check the configuration and the model, then exit.
    CheckConfig,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
    // iceoryx2 logs to stdout on its own; keep it to errors unless IOX2_LOG_LEVEL says otherwise.
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let args = Args::parse();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sonicd: {e:#}");
            let bad_input = e.downcast_ref::<sonicd::config::ConfigError>().is_some()
                || e.downcast_ref::<sonic_sim::ConfigError>().is_some();
            if bad_input {
                ExitCode::from(2)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

fn load_config(args: &Args) -> anyhow::Result<Config> {
    Ok(match &args.config {
        Some(path) => Config::load(path)?,
        None => Config::embedded()?,
    })
}

fn run(args: &Args) -> anyhow::Result<()> {
    let cfg = load_config(args)?;
    let ctx = Ctx {
        cfg,
        ipc_config: args.ipc_config.clone(),
        sim: args.sim,
        stop: Arc::new(AtomicBool::new(false)),
    };
    match &args.command {
        Some(Cmd::CheckConfig) => check_config(&ctx),
        Some(Cmd::Node { name }) => run_node(&ctx, name),
        None if args.sim => run_sim(&ctx, args),
        None => anyhow::bail!("running on the hardware is not wired up yet: use --sim"),
    }
}

fn check_config(ctx: &Ctx) -> anyhow::Result<()> {
    let (_, dt) = runtime::planner(&ctx.cfg)?;
    sonic_models::pipeline::Perception::new(&ctx.cfg.perception).context("perception section")?;
    println!(
        "config ok: decision every {dt} s, actuation at {} Hz",
        ctx.cfg.rates.actuation_hz
    );
    Ok(())
}

const NODES: [&str; 5] = [
    "perception",
    "prediction",
    "decision",
    "supervisor",
    "actuation",
];

fn run_node(ctx: &Ctx, name: &str) -> anyhow::Result<()> {
    match name {
        "perception" => runtime::perception(ctx),
        "prediction" => runtime::prediction(ctx),
        "decision" => runtime::decision(ctx),
        "supervisor" => runtime::supervisor(ctx),
        "actuation" => runtime::actuation(ctx, &mut TopicOnly),
        other => Err(sonicd::config::ConfigError::Range {
            field: "node".into(),
            value: other.into(),
            expected: format!("one of {}", NODES.join(", ")),
        }
        .into()),
    }
    .with_context(|| format!("node {name}"))
}

fn run_sim(ctx: &Ctx, args: &Args) -> anyhow::Result<()> {
    let world = WorldConfig {
        scenario: Scenario::from_name(&args.scenario)?,
        ..WorldConfig::default()
    };
    let opts = SimOptions {
        world,
        lidar: LidarConfig::default(),
        episodes: args.episodes,
        seed: args.seed,
        realtime: args.realtime,
    };
    let threads: Vec<_> = if args.external_nodes {
        Vec::new()
    } else {
        NODES
            .iter()
            .map(|name| {
                let ctx = ctx.clone();
                std::thread::Builder::new()
                    .name((*name).into())
                    .spawn(move || {
                        let r = run_node(&ctx, name);
                        if r.is_err() {
                            ctx.stop.store(true, Ordering::Relaxed);
                        }
                        r
                    })
            })
            .collect::<Result<_, _>>()?
    };
    let started = std::time::Instant::now();
    let result = sim::run(
        ctx,
        &opts,
        |e| tracing::info!(outcome = ?e.outcome, time_s = e.time_s, "episode"),
    );
    ctx.stop.store(true, Ordering::Relaxed);
    for t in threads {
        t.join()
            .map_err(|_| anyhow::anyhow!("a node thread panicked"))??;
    }
    let episodes = result?;
    let s = Summary::of(&episodes);
    let steps: u32 = episodes.iter().map(|e| e.steps).sum();
    println!("{TABLE_HEADER}");
    println!(
        "{}",
        table_row(
            "sonicd (perception in the loop)",
            opts.world.scenario.name(),
            &s,
            &Summary::default()
        )
    );
    println!(
        "{} episodes, {steps} steps in {:.1} s",
        episodes.len(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
