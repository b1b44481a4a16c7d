//! `sonic-train`: trains a SoNIC policy with PPO-Lagrangian, resumes runs, exports ONNX and
//! measures training throughput.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use sonic_models::config::{self, Layer};
use sonic_train::learn::Learner;
use sonic_train::net::NetConfig;
use sonic_train::plot::{read_reference_curve, reward_comparison, write_csv, write_png};
use sonic_train::{TrainConfig, Trainer, Variant, export_policy};
use sonic_train::{fastnet, gst};

mod sweep;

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
        /// or over --paper); repeated, each file overlays the ones before; flags below override
        /// them.
        #[arg(long)]
        config: Vec<PathBuf>,
        /// Start from the paper's hyper-parameters (the reference's) instead of the tuned defaults.
        #[arg(long)]
        paper: bool,
        /// Network preset: compact, wide or paper.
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
        /// Start the networks from the checkpoint in this run directory: the policy it exports
        /// (its weight average, if any) and its cost critic (fine-tuning under this run's config;
        /// the network must be the same). With `--resume`, only when OUT holds no checkpoint yet.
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
    /// ours, and print the two training rewards at 0.25, 0.5, 1, 2, 5, 10 and 20 M steps.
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
    /// Write the learned predictor's data set (train, validation and test splits) to OUT.
    GstData {
        /// Data directory.
        #[arg(long, default_value = "target/gst-data")]
        out: PathBuf,
        /// Episodes of the train, validation and test splits.
        #[arg(long, default_value = "800,50,100", value_parser = parse_three)]
        episodes: [u64; 3],
        /// Where the histories come from: the true states, the simulated LiDAR's tracks, or both.
        #[arg(long, value_enum, default_value = "truth")]
        source: gst::Source,
        /// With `--source both`: every N-th episode of each split also from tracks (1: all).
        #[arg(long, default_value_t = 1)]
        tracks_every: u64,
    },
    /// Train (or continue) the learned predictor in OUT on the data set in DATA: checkpoint.json
    /// after every epoch, curves.png, gst.onnx (the best validation epoch) and metrics.json (test
    /// ADE / FDE beside constant velocity's).
    Gst {
        /// Run directory.
        #[arg(long)]
        out: PathBuf,
        /// Data directory (`sonic-train gst-data`).
        #[arg(long, default_value = "target/gst-data")]
        data: PathBuf,
        /// Predictor training config (TOML, any subset of the fields of GstTrainConfig).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Measure training throughput (env steps/s, updates/min, the sim / act / learn split, the
    /// learn phase's GFLOP/s beside this machine's single-thread sgemm), each learner in turn on
    /// the same schedule so that the comparison sees the same load.
    Bench {
        /// Updates per measurement (after one warm-up update).
        #[arg(long, default_value_t = 3)]
        updates: u64,
        /// Network presets to measure.
        #[arg(long, default_value = "compact,paper")]
        presets: String,
        /// Schedules: tuned (the defaults) and paper (`--paper`'s PPO settings, the reference's),
        /// each with the daemon's world switched on in parts by `+dynamics`, `+perception` and
        /// `+person-stop` (e.g. `tuned+dynamics+perception`).
        #[arg(long, default_value = "tuned,paper")]
        schedules: String,
        /// Learners: burn (autodiff, one thread) and fast (crate::fastnet, written for the CPU).
        #[arg(long, default_value = "burn,fast")]
        learners: String,
    },
    /// Expand a sweep file (train/sweeps/*.toml) into training, evaluation and table jobs and run
    /// them here one at a time (a finished job is not run again), list them (--dry-run), write
    /// them as Slurm job arrays (--slurm) or gather the evaluations into OUT/table.md (--table).
    /// Run it from the repository root: the file's paths are relative to it.
    Sweep {
        /// The sweep file.
        file: PathBuf,
        /// Output folder (default: the file's `out`).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print the jobs, each with its state (done or to run), and run nothing.
        #[arg(long, conflicts_with_all = ["slurm", "table"])]
        dry_run: bool,
        /// Write the Slurm job-array script of the training runs to SCRIPT, and beside it
        /// STEM-eval.sbatch, STEM-table.sbatch and STEM-submit.sh (which submits the three in
        /// order), instead of running the jobs.
        #[arg(long, value_name = "SCRIPT", conflicts_with = "table")]
        slurm: Option<PathBuf>,
        /// Only gather the evaluations' JSON into OUT/table.md, and with cost limits also plot SR,
        /// ITR and NT against them in OUT/cost-limits.png (the sweep's last job; before the end,
        /// the runs finished so far).
        #[arg(long)]
        table: bool,
    },
}

/// Stack of each rollout thread (glibc's default for a thread, four times Rust's).
const ENV_THREAD_STACK_BYTES: usize = 8 << 20;

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    if cli.threads == Some(0) {
        bail!("--threads must be at least 1");
    }
    // The rollout resets envs on the pool's threads, and an env of the daemon's world builds its
    // cores (fixed-capacity stages, about 1 MB of stack) at each reset.
    rayon::ThreadPoolBuilder::new()
        .num_threads(cli.threads.unwrap_or(0))
        .stack_size(ENV_THREAD_STACK_BYTES)
        .build_global()?;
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
                warn(t.warnings());
                if let Some(s) = steps {
                    t.set_total_steps(s)?;
                }
                eprintln!(
                    "resumed at update {} ({} steps)",
                    t.updates_done(),
                    t.steps_done()
                );
                t
            } else {
                let cfg = build_config(&config, paper, preset, variant, steps, envs, seed)?;
                match init {
                    Some(dir) => {
                        let t = Trainer::init_from(&cfg, &dir)
                            .with_context(|| format!("starting from {}", dir.display()))?;
                        warn(t.warnings());
                        t
                    }
                    None => Trainer::new(&cfg)?,
                }
            };
            train(&mut trainer, &out)
        }
        Command::Export { checkpoint, out } => {
            let t = Trainer::resume(&checkpoint)
                .with_context(|| format!("loading {}", checkpoint.display()))?;
            warn(t.warnings());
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
            warn(t.warnings());
            let reference = read_reference_curve(&reference)?;
            write_png(t.curves(), &reference, &out)?;
            print!("{}", reward_comparison(t.curves(), &reference));
            println!("wrote {}", out.display());
            Ok(())
        }
        Command::Bench {
            updates,
            presets,
            schedules,
            learners,
        } => bench(updates, &presets, &schedules, &learners),
        Command::GstData {
            out,
            episodes,
            source,
            tracks_every,
        } => {
            let world = sonic_sim::world::WorldConfig::default();
            let started = Instant::now();
            let n = gst::write_data_set(&world, episodes, source, tracks_every, &out)?;
            println!(
                "wrote {}: {} / {} / {} scenes (train / validation / test) in {:.1} s",
                out.display(),
                n[0],
                n[1],
                n[2],
                started.elapsed().as_secs_f64()
            );
            Ok(())
        }
        Command::Gst { out, data, config } => train_predictor(&out, &data, config.as_deref()),
        Command::Sweep {
            file,
            out,
            dry_run,
            slurm,
            table,
        } => {
            let action = match (dry_run, slurm, table) {
                (true, _, _) => sweep::Action::DryRun,
                (_, Some(script), _) => sweep::Action::Slurm(script),
                (_, _, true) => sweep::Action::Table,
                _ => sweep::Action::Run {
                    threads: cli.threads,
                },
            };
            sweep::main(&file, out, action)
        }
    }
}

/// `A,B,C` as three counts.
fn parse_three(s: &str) -> Result<[u64; 3], String> {
    let v: Vec<u64> = s
        .split(',')
        .map(|x| x.trim().parse::<u64>().map_err(|e| format!("{x:?}: {e}")))
        .collect::<Result<_, _>>()?;
    v.try_into()
        .map_err(|v: Vec<u64>| format!("expected three counts, got {}", v.len()))
}

/// Shows the config loader's warnings (deprecated names, each with its file and line).
fn warn(warnings: &[String]) {
    for w in warnings {
        eprintln!("sonic-train: warning: {w}");
    }
}

/// The files at `paths`, each read with its path as its origin (for [`layers`]).
fn read_files(paths: &[PathBuf]) -> anyhow::Result<Vec<(String, String)>> {
    paths
        .iter()
        .map(|p| Ok((p.display().to_string(), config::read(p)?)))
        .collect()
}

/// The files of [`read_files`] as the loader's layers.
fn layers(files: &[(String, String)]) -> Vec<Layer<'_>> {
    files
        .iter()
        .map(|(origin, text)| Layer { origin, text })
        .collect()
}

fn train_predictor(out: &Path, data: &Path, config: Option<&Path>) -> anyhow::Result<()> {
    let paths: Vec<PathBuf> = config.into_iter().map(Path::to_owned).collect();
    let files = read_files(&paths)?;
    let loaded = gst::GstTrainConfig::default().overlay(&layers(&files))?;
    warn(&loaded.warnings);
    let cfg = loaded.config;
    let bar = ProgressBar::new(1).with_style(ProgressStyle::with_template(
        "{elapsed_precise} [{bar:30}] {pos}/{len} steps | {msg}",
    )?);
    let started = Instant::now();
    let quiet = !std::io::stderr().is_terminal();
    let ck = gst::train(&cfg, data, out, |done, total, loss| {
        bar.set_length(total);
        bar.set_position(done);
        bar.set_message(format!("ADE {loss:.4} m"));
        if quiet && done % 500 == 0 {
            eprintln!("step {done}/{total} ADE {loss:.4} m");
        }
    })?;
    bar.finish_and_clear();
    let dev = burn::tensor::Device::flex();
    let (best_val, params) = ck.best.clone().context("no epoch was trained")?;
    let net = gst::network(&params, &dev);
    let test = gst::read_scenes(&data.join(gst::Split::Test.file()))?;
    let (g, cv) = gst::evaluate(&net, &test, cfg.dt_s, &dev);
    let onnx = out.join("gst.onnx");
    gst::export(&net, cfg.dt_s, &onnx)?;
    let png = out.join("curves.png");
    sonic_train::plot::write_predictor_png(&ck.loss, &ck.validation, ck.cv_validation, &png)?;
    let metrics = serde_json::json!({
        "test_scenes": test.len(),
        "gst": {"ade_m": g[0], "fde_m": g[1]},
        "constant_velocity": {"ade_m": cv[0], "fde_m": cv[1]},
        "ade_reduction": 1.0 - g[0] / cv[0],
        "fde_reduction": 1.0 - g[1] / cv[1],
        "best_validation_ade_m": best_val,
        "epochs": ck.epochs_done,
    });
    std::fs::write(
        out.join("metrics.json"),
        serde_json::to_string_pretty(&metrics)?,
    )?;
    println!(
        "test ADE / FDE: learned {:.4} / {:.4} m, constant velocity {:.4} / {:.4} m ({:.1} % / {:.1} % lower); {} in {:.0} s",
        g[0],
        g[1],
        cv[0],
        cv[1],
        100.0 * (1.0 - g[0] / cv[0]),
        100.0 * (1.0 - g[1] / cv[1]),
        onnx.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn build_config(
    paths: &[PathBuf],
    paper: bool,
    preset: Option<String>,
    variant: Option<String>,
    steps: Option<u64>,
    envs: Option<usize>,
    seed: Option<u64>,
) -> anyhow::Result<TrainConfig> {
    let base = if paper {
        TrainConfig::paper()
    } else {
        TrainConfig::default()
    };
    let files = read_files(paths)?;
    let loaded = base.overlay(&layers(&files))?;
    warn(&loaded.warnings);
    let mut cfg = loaded.config;
    if let Some(p) = preset {
        cfg.net = NetConfig::preset(&p)
            .with_context(|| format!("unknown preset {p:?} (expected compact, wide or paper)"))?;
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
                "update {} steps {} wall {:.0} s | R {:.2} C {:.3} lam {:.3} SR {:.2} CR {:.2} | imitation {:.4} (epochs {:.4} -> {:.4}) | {:.0} steps/s",
                row.update,
                row.steps,
                row.wall_s,
                row.reward,
                row.cost,
                row.lambda,
                row.sr,
                row.cr,
                row.imitation_loss,
                row.imitation_fit[0],
                row.imitation_fit[1],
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

/// Seconds each sgemm shape of the bench runs.
const SGEMM_S: f64 = 1.0;

/// A bench schedule: `tuned` or `paper`, each optionally with `+dynamics`, `+perception` and
/// `+person-stop`, the switches of the daemon's world (`[stack]`).
fn schedule_config(schedule: &str) -> anyhow::Result<TrainConfig> {
    let mut parts = schedule.split('+');
    let mut cfg = match parts.next() {
        Some("tuned") => TrainConfig::default(),
        Some("paper") => TrainConfig::paper(),
        _ => bail!("unknown schedule {schedule:?} (expected tuned or paper, then +SWITCH...)"),
    };
    for switch in parts {
        match switch {
            "dynamics" => cfg.stack.dynamics = true,
            "perception" => cfg.stack.perception = true,
            "person-stop" => cfg.stack.person_stop = true,
            _ => bail!("unknown switch {switch:?} (expected dynamics, perception or person-stop)"),
        }
    }
    Ok(cfg)
}

fn bench(updates: u64, presets: &str, schedules: &str, learners: &str) -> anyhow::Result<()> {
    println!(
        "{} cores, load average before: {}",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        load_average()
    );
    let learners = learners
        .split(',')
        .map(|l| Learner::from_name(l).with_context(|| format!("unknown learner {l:?}")))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut ceilings = Vec::new();
    println!("\n| sgemm, one thread | GFLOP per CPU-second |\n|---|---|");
    for p in presets.split(',') {
        let net = NetConfig::preset(p).with_context(|| format!("unknown preset {p:?}"))?;
        // A per-human layer over a mini-batch's humans, the GRU's step, a large square.
        let d = net.embed2;
        let human = fastnet::gemm_gflops(10_240, d, d, SGEMM_S);
        let gru = fastnet::gemm_gflops(16, 3 * net.gru, net.gru, SGEMM_S);
        println!("| {p}: [10240 x {d}] x [{d} x {d}] | {human:.1} |");
        println!(
            "| {p}: [16 x {g}] x [{g} x {g3}] | {gru:.1} |",
            g = net.gru,
            g3 = 3 * net.gru
        );
        ceilings.push((p, human));
    }
    println!(
        "| [1024 x 1024] x [1024 x 1024] | {:.1} |",
        fastnet::gemm_gflops(1024, 1024, 1024, SGEMM_S)
    );
    println!(
        "\n| schedule | preset | learner | env steps/s | updates/min | sim s/update | act s/update | learn s/update | learn cores | learn GFLOP/s | per CPU-second | sgemm ceiling | speed-up |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for schedule in schedules.split(',') {
        for &(p, ceiling) in &ceilings {
            let base = schedule_config(schedule)?;
            let cfg = TrainConfig {
                net: NetConfig::preset(p).with_context(|| format!("unknown preset {p:?}"))?,
                preset: p.to_owned(),
                total_steps: u64::MAX / 2,
                ..base
            };
            let mut runs = Vec::new();
            for &learner in &learners {
                let mut t = Trainer::new(&cfg)?;
                t.set_learner(learner);
                t.update()?;
                runs.push((learner, t, [0.0f64; 6]));
            }
            // The learners take turns, one update each, so that a changing load falls on all
            // of them alike.
            for _ in 0..updates {
                for (_, t, sums) in &mut runs {
                    let start = Instant::now();
                    let r = t.update()?;
                    let secs = start.elapsed().as_secs_f64();
                    for (sum, v) in sums.iter_mut().zip([
                        secs,
                        r.sim_s,
                        r.act_s,
                        r.learn_s,
                        r.learn_gflop,
                        r.learn_cpu_s,
                    ]) {
                        *sum += v;
                    }
                }
            }
            let steps = (updates * cfg.steps_per_update()) as f64;
            let n = updates.max(1) as f64;
            let first = runs.first().map_or(1.0, |r| steps / r.2[0]);
            for (learner, _, [secs, sim, act, learn, gflop, cpu]) in &runs {
                let rate = steps / secs;
                println!(
                    "| {schedule} | {p} | {learner:?} | {rate:.0} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.1} | {:.1} | {ceiling:.1} | {:.2}x |",
                    60.0 * n / secs,
                    sim / n,
                    act / n,
                    learn / n,
                    cpu / learn.max(1e-9),
                    gflop / learn.max(1e-9),
                    gflop / cpu.max(1e-9),
                    rate / first
                );
            }
        }
    }
    println!("\nload average after: {}", load_average());
    Ok(())
}

/// The 1, 5 and 15 minute load averages (`uptime`'s), or "" where /proc has none.
fn load_average() -> String {
    let text = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    text.split_whitespace()
        .take(3)
        .collect::<Vec<_>>()
        .join(" ")
}
