//! `sonic-train`: trains a SoNIC policy with PPO-Lagrangian, resumes runs, exports ONNX and
//! measures training throughput.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use sonic_train::net::NetConfig;
use sonic_train::plot::{read_reference_curve, write_csv, write_png};
use sonic_train::{TrainConfig, Trainer, Variant, export_policy};

#[derive(Parser, Debug)]
#[command(version, about = "Train, export and benchmark SoNIC policies")]
struct Cli {
    /// Worker threads for the environments (default: all cores). Results do not depend on it.
    #[arg(long, global = true)]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Train (or continue) a run in OUT: checkpoints, curves.csv, curves.png, policy.onnx.
    Train {
        /// Run directory.
        #[arg(long)]
        out: PathBuf,
        /// Training config (TOML, any subset of the fields of TrainConfig, over the tuned defaults
        /// or over --paper); flags below override it.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Start from the paper's hyper-parameters (F.1) instead of the tuned defaults.
        #[arg(long)]
        paper: bool,
        /// Network preset: compact or paper.
        #[arg(long)]
        preset: Option<String>,
        /// Variant: rl-no-aci, rl-aci, rl-aci-penalty, crl-collision or sonic.
        #[arg(long)]
        variant: Option<String>,
        /// Total environment steps.
        #[arg(long)]
        steps: Option<u64>,
        /// Parallel environments.
        #[arg(long)]
        envs: Option<usize>,
        /// Seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Continue from OUT/checkpoint.toml if it exists (`--steps` may extend the run).
        #[arg(long)]
        resume: bool,
        /// Start the networks from the weights of the checkpoint in this run directory
        /// (fine-tuning under this run's config; the network must be the same). With `--resume`,
        /// only when OUT holds no checkpoint yet.
        #[arg(long)]
        init: Option<PathBuf>,
    },
    /// Export the policy of a checkpoint directory to ONNX.
    Export {
        /// Run directory with checkpoint.toml.
        #[arg(long)]
        checkpoint: PathBuf,
        /// The ONNX file to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// Redraw the curves of a checkpoint directory, with the reference's training curve beside
    /// ours.
    Plot {
        /// Run directory with checkpoint.toml.
        #[arg(long)]
        checkpoint: PathBuf,
        /// The reference's progress.csv (shared/reference/curves/reference-sonic-gst-progress.csv).
        #[arg(long)]
        reference: PathBuf,
        /// The PNG to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// Measure training throughput (env steps/s, updates/min, simulation/learning split).
    Bench {
        /// Updates per preset (after one warm-up update).
        #[arg(long, default_value_t = 3)]
        updates: u64,
        /// Presets to measure.
        #[arg(long, default_value = "compact,paper")]
        presets: String,
    },
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    if let Some(t) = cli.threads {
        if t == 0 {
            bail!("--threads must be at least 1");
        }
        rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global()?;
    }
    match cli.command {
        Command::Train {
            out,
            config,
            paper,
            preset,
            variant,
            steps,
            envs,
            seed,
            resume,
            init,
        } => {
            let saved = out.join(sonic_train::trainer::CHECKPOINT_FILE).exists()
                || out.join("checkpoint.json").exists();
            let mut trainer = if resume && saved {
                let mut t = Trainer::resume(&out)
                    .with_context(|| format!("resuming from {}", out.display()))?;
                if let Some(s) = steps {
                    t.set_total_steps(s);
                }
                eprintln!(
                    "resumed at update {} ({} steps)",
                    t.updates_done(),
                    t.steps_done()
                );
                t
            } else {
                let cfg =
                    build_config(config.as_deref(), paper, preset, variant, steps, envs, seed)?;
                match init {
                    Some(dir) => Trainer::init_from(&cfg, &dir)
                        .with_context(|| format!("starting from {}", dir.display()))?,
                    None => Trainer::new(&cfg)?,
                }
            };
            train(&mut trainer, &out)
        }
        Command::Export { checkpoint, out } => {
            let t = Trainer::resume(&checkpoint)
                .with_context(|| format!("loading {}", checkpoint.display()))?;
            export_policy(&t, &out)?;
            println!(
                "wrote {} ({} steps, update {})",
                out.display(),
                t.steps_done(),
                t.updates_done()
            );
            Ok(())
        }
        Command::Plot {
            checkpoint,
            reference,
            out,
        } => {
            let t = Trainer::resume(&checkpoint)
                .with_context(|| format!("loading {}", checkpoint.display()))?;
            write_png(t.curves(), &read_reference_curve(&reference)?, &out)?;
            println!("wrote {}", out.display());
            Ok(())
        }
        Command::Bench { updates, presets } => bench(updates, &presets),
    }
}

fn build_config(
    path: Option<&Path>,
    paper: bool,
    preset: Option<String>,
    variant: Option<String>,
    steps: Option<u64>,
    envs: Option<usize>,
    seed: Option<u64>,
) -> anyhow::Result<TrainConfig> {
    let mut cfg = if paper {
        TrainConfig::paper()
    } else {
        TrainConfig::default()
    };
    if let Some(p) = path {
        let text =
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
        cfg = cfg
            .overlay(&text)
            .with_context(|| format!("config file {}", p.display()))?;
    }
    if let Some(p) = preset {
        cfg.net = NetConfig::preset(&p)
            .with_context(|| format!("unknown preset {p:?} (expected compact or paper)"))?;
        cfg.preset = p;
    }
    if let Some(v) = variant {
        cfg.variant = Variant::from_name(&v).with_context(|| {
            format!(
                "unknown variant {v:?} (expected rl-no-aci, rl-aci, rl-aci-penalty, crl-collision or sonic)"
            )
        })?;
    }
    if let Some(s) = steps {
        cfg.total_steps = s;
    }
    if let Some(e) = envs {
        cfg.ppo.num_envs = e;
    }
    if let Some(s) = seed {
        cfg.seed = s;
    }
    cfg.validate()?;
    Ok(cfg)
}

fn train(trainer: &mut Trainer, out: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let cfg = trainer.config().clone();
    std::fs::write(out.join("config.toml"), toml::to_string(&cfg)?)
        .context("writing config.toml")?;
    let total = cfg.num_updates();
    let bar = ProgressBar::new(total).with_style(ProgressStyle::with_template(
        "{elapsed_precise} [{bar:30}] {pos}/{len} upd | {msg}",
    )?);
    bar.set_position(trainer.updates_done());
    let started = Instant::now();
    while trainer.updates_done() < total {
        let row = trainer.update()?;
        bar.set_position(row.update);
        bar.set_message(format!(
            "R {:.2} C {:.3} lam {:.3} SR {:.2} CR {:.2} | {:.0} steps/s",
            row.reward, row.cost, row.lambda, row.sr, row.cr, row.steps_per_s
        ));
        if !std::io::stderr().is_terminal() {
            // The bar is hidden without a terminal (nohup, systemd): one line per update instead.
            eprintln!(
                "update {} steps {} wall {:.0} s | R {:.2} C {:.3} lam {:.3} SR {:.2} CR {:.2} | imitation {:.4} | {:.0} steps/s",
                row.update,
                row.steps,
                row.wall_s,
                row.reward,
                row.cost,
                row.lambda,
                row.sr,
                row.cr,
                row.imitation_loss,
                row.steps_per_s
            );
        }
        if row.update % cfg.checkpoint_every == 0 || row.update == total {
            checkpoint(trainer, out)?;
        }
    }
    bar.finish();
    checkpoint(trainer, out)?;
    println!(
        "trained {} updates ({} steps) in {:.1} s this session; {}",
        trainer.updates_done(),
        trainer.steps_done(),
        started.elapsed().as_secs_f64(),
        out.join("policy.onnx").display()
    );
    Ok(())
}

fn checkpoint(trainer: &Trainer, out: &Path) -> anyhow::Result<()> {
    trainer.save(out)?;
    write_csv(trainer.curves(), &out.join("curves.csv"))?;
    write_png(trainer.curves(), &[], &out.join("curves.png"))?;
    export_policy(trainer, &out.join("policy.onnx"))?;
    Ok(())
}

fn bench(updates: u64, presets: &str) -> anyhow::Result<()> {
    println!(
        "| preset | params (actor-critic + cost critic) | env steps/s | updates/min | sim s/update | act s/update | learn s/update |"
    );
    println!("|---|---|---|---|---|---|---|");
    for p in presets.split(',') {
        let cfg = TrainConfig {
            net: NetConfig::preset(p).with_context(|| format!("unknown preset {p:?}"))?,
            preset: p.to_owned(),
            total_steps: u64::MAX / 2,
            ..TrainConfig::default()
        };
        let mut t = Trainer::new(&cfg)?;
        t.update()?;
        let start = Instant::now();
        let (mut sim, mut act, mut learn) = (0.0, 0.0, 0.0);
        for _ in 0..updates {
            let r = t.update()?;
            sim += r.sim_s;
            act += r.act_s;
            learn += r.learn_s;
        }
        let secs = start.elapsed().as_secs_f64();
        let steps = (updates * cfg.steps_per_update()) as f64;
        let n = updates.max(1) as f64;
        let params: usize = t.actor_params().iter().map(Vec::len).sum::<usize>()
            + t.cost_params().iter().map(Vec::len).sum::<usize>();
        println!(
            "| {p} | {params} | {:.0} | {:.2} | {:.2} | {:.2} | {:.2} |",
            steps / secs,
            60.0 * n / secs,
            sim / n,
            act / n,
            learn / n
        );
    }
    Ok(())
}
