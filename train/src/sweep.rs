//! `sonic-train sweep FILE`: a sweep file (`train/sweeps/*.toml`) expanded into jobs, one
//! training run per variant x cost limit x seed, one evaluation per run and scenario, and a table
//! of them all (docs/training.md, "Sweeps").
//!
//! Here the jobs run one at a time in order, and a job whose output is complete is not run again.
//! With `--slurm SCRIPT` they become Slurm job arrays instead, chained by a submit script, which a
//! cluster runs from the repository root as they are. A training job is a `sonic-train train`
//! command and an evaluation a `sonic-eval` command, the same here and on Slurm, and both leave
//! the same files.
//!
//! A module of the `sonic-train` binary (`main.rs`), not of the library: it builds each run's
//! config with the binary's own loader before any job starts.

use std::collections::BTreeSet;
use std::fmt::Write as _;
use std::path::{Component, Path, PathBuf};
use std::process::Command;

use anyhow::{Context, bail, ensure};
use serde::Deserialize;
use sonic_sim::eval::Evaluation;
use sonic_sim::metrics::Summary;
use sonic_sim::world::Scenario;
use sonic_train::{TrainConfig, Variant};

/// What a sweep file holds.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SweepFile {
    /// The folder of the sweep's runs (one folder per training job) and of `table.md`.
    out: PathBuf,
    /// Start from the paper's hyper-parameters (`train --paper`) instead of the tuned defaults.
    #[serde(default)]
    paper: bool,
    /// Recipe files laid over the defaults, in order (`train --config`).
    #[serde(default)]
    configs: Vec<PathBuf>,
    /// The variants trained (`train --variant`).
    variants: Vec<String>,
    /// The training seeds (`train --seed`).
    seeds: Vec<u64>,
    /// `lagrange.cost_limit` values (the aggressiveness sweep), each a run of every constrained
    /// variant; the unconstrained variants are trained once per seed. Empty: the configs' limit.
    #[serde(default)]
    cost_limits: Vec<f64>,
    /// Fields of the training config laid over the configs (any subset, as in a recipe).
    #[serde(default)]
    overrides: toml::Table,
    /// The evaluation protocol.
    eval: EvalSpec,
    /// Resources of the Slurm jobs.
    #[serde(default)]
    slurm: SlurmSpec,
}

/// The evaluation of every training run (`sonic-eval`'s protocol).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct EvalSpec {
    /// Scenarios: in-distribution, rushing, social-force, groups.
    scenarios: Vec<String>,
    /// Test seeds per scenario.
    #[serde(default = "default_test_seeds")]
    seeds: u32,
    /// Episodes per test seed.
    #[serde(default = "default_episodes")]
    episodes: u32,
    /// The first test seed (0: the test protocol; 100: the validation seeds).
    #[serde(default)]
    first_seed: u32,
}

fn default_test_seeds() -> u32 {
    5
}

fn default_episodes() -> u32 {
    250
}

/// The `#SBATCH` resources of the three stages.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct SlurmSpec {
    /// Partition (absent: the cluster's default).
    partition: Option<String>,
    /// Account (absent: the user's default).
    account: Option<String>,
    /// Cores of each training and evaluation task (their `--threads`).
    cpus_per_task: u32,
    /// Time limit of a training task (`--time`).
    train_time: String,
    /// Time limit of an evaluation task.
    eval_time: String,
    /// Time limit of the table job.
    table_time: String,
}

impl Default for SlurmSpec {
    fn default() -> Self {
        Self {
            partition: None,
            account: None,
            cpus_per_task: 4,
            train_time: "12:00:00".into(),
            eval_time: "02:00:00".into(),
            table_time: "00:10:00".into(),
        }
    }
}

/// The file each training run writes last: the job's arguments, after `train` succeeded.
pub const DONE_FILE: &str = "done";
/// The config layer a training job's folder gets for its cost limit and the sweep's overrides.
pub const LAYER_FILE: &str = "sweep-layer.toml";
/// The table in the sweep's output folder.
pub const TABLE_FILE: &str = "table.md";
/// The plot against the cost limit, beside the table of a sweep with cost limits.
pub const COST_LIMIT_PLOT: &str = "cost-limits.png";

/// A row of the table: the runs that differ only in their seed.
struct Row {
    variant: Variant,
    cost_limit: Option<f64>,
    predictor: bool,
    /// Runs in the row.
    runs: usize,
    /// Seeds of the runs whose evaluations are all there.
    finished: Vec<u64>,
    /// Per scenario, the per-test-seed summaries of the finished runs.
    per_seed: Vec<Vec<Summary>>,
}

/// One training run.
struct Training {
    /// `VARIANT-seed-S` or `VARIANT-cost-limit-C-seed-S`; also its folder's name.
    name: String,
    dir: PathBuf,
    variant: Variant,
    cost_limit: Option<f64>,
    seed: u64,
    /// The generated layer's text, if the run has one.
    layer: Option<String>,
    /// `sonic-train` arguments.
    args: Vec<String>,
    /// The learned predictor the run trains with, which its evaluation needs too.
    predictor: Option<PathBuf>,
}

/// One evaluation of a training run in one scenario.
struct Eval {
    /// `RUN/eval-SCENARIO`.
    name: String,
    training: usize,
    scenario: String,
    json: PathBuf,
    /// `sonic-eval` arguments.
    args: Vec<String>,
}

/// One of the three Slurm scripts.
struct Stage<'a> {
    /// The job's name after the sweep's (`SWEEP-NAME`).
    name: &'a str,
    /// What its jobs are, for its comment ("its ...": the sweep's).
    what: &'a str,
    /// Array tasks (None: one job).
    array: Option<usize>,
    time: &'a str,
    cpus: u32,
}

/// A sweep file expanded.
pub struct Plan {
    file: PathBuf,
    out: PathBuf,
    /// `--out` given on the command line (the table job passes it on).
    out_flag: bool,
    spec: SweepFile,
    trainings: Vec<Training>,
    evals: Vec<Eval>,
}

/// What `sonic-train sweep` does with a plan.
pub enum Action {
    /// Run the jobs here, one at a time, skipping the finished ones.
    Run { threads: Option<usize> },
    /// Print the jobs.
    DryRun,
    /// Write the Slurm scripts: the training array at this path, the others beside it.
    Slurm(PathBuf),
    /// Gather the evaluations into the table.
    Table,
}

/// `sonic-train sweep FILE [--out DIR] ACTION`.
pub fn main(file: &Path, out: Option<PathBuf>, action: Action) -> anyhow::Result<()> {
    let plan = Plan::expand(file, out)?;
    match action {
        Action::Run { threads } => plan.run(threads),
        Action::DryRun => {
            print!("{}", plan.job_list()?);
            Ok(())
        }
        Action::Slurm(script) => plan.write_slurm(&script),
        Action::Table => plan.write_table(),
    }
}

/// The paper's name of a variant's row (Table I); SoNIC's says which predictor.
fn paper_row(variant: Variant, predictor: bool) -> &'static str {
    match variant {
        Variant::RlNoAci => "RL (w/o ACI)",
        Variant::RlAci => "RL (w/ ACI)",
        Variant::RlAciPenalty => "RL (w/ ACI, Penalty)",
        Variant::CrlCollision => "CRL (w/ ACI, on CR)",
        Variant::Sonic if predictor => "SoNIC (w/ GST)",
        Variant::Sonic => "SoNIC (w/ CV)",
    }
}

/// The published SR / CR / ITR (%) of a learned row in a scenario
/// (`shared/reference/results-tables.md`: the paper's Tables I-III and the CoRL 2025 version's
/// Groups column; each a mean over 3 training seeds x 5 test seeds x 250 episodes).
fn published(variant: Variant, predictor: bool, scenario: &str) -> Option<[f64; 3]> {
    let rows: [[Option<[f64; 3]>; 4]; 6] = [
        // in distribution, rushing, social force, groups
        [
            Some([92.67, 7.33, 10.62]),
            Some([74.19, 25.81, 18.23]),
            Some([95.68, 4.32, 9.98]),
            Some([71.07, 28.93, 20.17]),
        ],
        [
            Some([94.08, 5.92, 8.81]),
            Some([76.96, 23.04, 15.84]),
            Some([97.41, 2.59, 8.07]),
            Some([83.12, 16.88, 12.67]),
        ],
        [
            Some([94.91, 5.09, 6.68]),
            Some([80.53, 19.47, 12.13]),
            Some([98.40, 1.60, 6.32]),
            None,
        ],
        [
            Some([93.79, 5.71, 4.74]),
            Some([82.53, 17.31, 8.94]),
            Some([96.29, 2.99, 4.17]),
            None,
        ],
        [
            Some([96.03, 3.73, 2.40]),
            Some([87.07, 12.75, 5.29]),
            Some([98.48, 1.39, 2.04]),
            Some([94.51, 5.41, 3.00]),
        ],
        [
            Some([96.93, 2.93, 2.72]),
            Some([87.17, 12.75, 6.82]),
            Some([98.96, 1.04, 2.66]),
            Some([94.13, 5.71, 3.55]),
        ],
    ];
    let row = match variant {
        Variant::RlNoAci => 0,
        Variant::RlAci => 1,
        Variant::RlAciPenalty => 2,
        Variant::CrlCollision => 3,
        Variant::Sonic if predictor => 5,
        Variant::Sonic => 4,
    };
    let col = ["in-distribution", "rushing", "social-force", "groups"]
        .iter()
        .position(|s| *s == scenario)?;
    rows[row][col]
}

fn path_arg(p: &Path) -> String {
    p.display().to_string()
}

impl Plan {
    /// Reads `file` and expands it into its jobs. Every run's config is built and validated here,
    /// so that a bad recipe or override fails before any job starts (or is submitted).
    pub fn expand(file: &Path, out: Option<PathBuf>) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(file)
            .with_context(|| format!("reading sweep file {}", file.display()))?;
        let spec: SweepFile =
            toml::from_str(&text).with_context(|| format!("sweep file {}", file.display()))?;
        let out_flag = out.is_some();
        let out = out.unwrap_or_else(|| spec.out.clone());
        let ctx = || format!("sweep file {}", file.display());
        ensure!(!spec.variants.is_empty(), "{}: `variants` is empty", ctx());
        ensure!(!spec.seeds.is_empty(), "{}: `seeds` is empty", ctx());
        ensure!(
            !spec.eval.scenarios.is_empty(),
            "{}: `eval.scenarios` is empty",
            ctx()
        );
        ensure!(
            spec.eval.seeds > 0 && spec.eval.episodes > 0,
            "{}: `eval.seeds` and `eval.episodes` must be at least 1",
            ctx()
        );
        ensure!(
            spec.slurm.cpus_per_task > 0,
            "{}: `slurm.cpus_per_task` must be at least 1",
            ctx()
        );
        for s in &spec.eval.scenarios {
            Scenario::from_name(s).with_context(ctx)?;
        }
        let limit_override = spec
            .overrides
            .get("lagrange")
            .and_then(|l| l.as_table())
            .is_some_and(|l| l.contains_key("cost_limit"));
        ensure!(
            spec.cost_limits.is_empty() || !limit_override,
            "{}: `cost_limits` and `overrides.lagrange.cost_limit` both set the cost limit",
            ctx()
        );
        let files = super::read_files(&spec.configs)?;
        let mut trainings = Vec::new();
        for name in &spec.variants {
            let variant = Variant::from_name(name).with_context(|| {
                format!(
                    "{}: unknown variant {name:?} (expected rl-no-aci, rl-aci, rl-aci-penalty, crl-collision or sonic)",
                    ctx()
                )
            })?;
            let limits: Vec<Option<f64>> = if spec.cost_limits.is_empty() || !variant.constrained()
            {
                vec![None]
            } else {
                spec.cost_limits.iter().copied().map(Some).collect()
            };
            for &cost_limit in &limits {
                for &seed in &spec.seeds {
                    trainings.push(Training::new(
                        &spec, &files, &out, variant, cost_limit, seed,
                    )?);
                }
            }
        }
        let mut names = BTreeSet::new();
        for t in &trainings {
            ensure!(
                names.insert(t.name.as_str()),
                "{}: the run {} comes twice (a variant, cost limit or seed is repeated)",
                ctx(),
                t.name
            );
        }
        let mut evals = Vec::new();
        for (i, t) in trainings.iter().enumerate() {
            for scenario in &spec.eval.scenarios {
                let json = t.dir.join(format!("eval-{scenario}.json"));
                let e = &spec.eval;
                let mut args = vec![
                    "--policy".to_owned(),
                    format!("onnx:{}", t.dir.join("policy.onnx").display()),
                    "--scenario".to_owned(),
                    scenario.clone(),
                    "--seeds".to_owned(),
                    e.seeds.to_string(),
                    "--episodes".to_owned(),
                    e.episodes.to_string(),
                    "--first-seed".to_owned(),
                    e.first_seed.to_string(),
                    "--json".to_owned(),
                    path_arg(&json),
                ];
                if let Some(p) = &t.predictor {
                    args.extend(["--predictor".to_owned(), path_arg(p)]);
                }
                evals.push(Eval {
                    name: format!("{}/eval-{scenario}", t.name),
                    training: i,
                    scenario: scenario.clone(),
                    json,
                    args,
                });
            }
        }
        Ok(Self {
            file: file.to_owned(),
            out,
            out_flag,
            spec,
            trainings,
            evals,
        })
    }

    /// `sonic-train` arguments of the table job.
    fn table_args(&self) -> Vec<String> {
        let mut args = vec!["sweep".to_owned(), path_arg(&self.file)];
        if self.out_flag {
            args.extend(["--out".to_owned(), path_arg(&self.out)]);
        }
        args.push("--table".to_owned());
        args
    }

    /// Every job in the order they run, each with its state here (done or not) and its command.
    fn job_list(&self) -> anyhow::Result<String> {
        let mut s = String::new();
        let (nt, ne) = (self.trainings.len(), self.evals.len());
        writeln!(
            s,
            "sweep {}: {nt} training, {ne} evaluation and 1 table job, in {}",
            self.file.display(),
            self.out.display()
        )?;
        for t in &self.trainings {
            let state = if t.is_done()? { "done" } else { "to run" };
            writeln!(
                s,
                "train {} [{state}]: sonic-train {}",
                t.name,
                shell_line(&t.args)
            )?;
        }
        for e in &self.evals {
            let state = if e.is_done(&self.spec.eval, &self.trainings[e.training]) {
                "done"
            } else {
                "to run"
            };
            writeln!(
                s,
                "eval {} [{state}]: sonic-eval {}",
                e.name,
                shell_line(&e.args)
            )?;
        }
        writeln!(
            s,
            "table {}: sonic-train {}",
            self.out.join(TABLE_FILE).display(),
            shell_line(&self.table_args())
        )?;
        Ok(s)
    }

    /// Runs every job here, one at a time; a finished one is skipped and a failure stops the
    /// sweep. The binaries are this `sonic-train` and the `sonic-eval` beside it.
    fn run(&self, threads: Option<usize>) -> anyhow::Result<()> {
        let train_bin = std::env::current_exe().context("finding this sonic-train")?;
        let eval_bin =
            train_bin.with_file_name(format!("sonic-eval{}", std::env::consts::EXE_SUFFIX));
        let threads: Vec<String> = threads
            .map(|n| vec!["--threads".to_owned(), n.to_string()])
            .unwrap_or_default();
        let (nt, ne) = (self.trainings.len(), self.evals.len());
        for (i, t) in self.trainings.iter().enumerate() {
            let job = format!("training job {} ({}/{nt})", t.name, i + 1);
            if t.prepare()? {
                println!("sweep: {job}: done, skipped");
                continue;
            }
            println!("sweep: {job}: sonic-train {}", shell_line(&t.args));
            let mut cmd = Command::new(&train_bin);
            cmd.args(&threads).args(&t.args);
            run_job(&job, cmd)?;
            t.mark_done()?;
        }
        for (i, e) in self.evals.iter().enumerate() {
            let job = format!("evaluation job {} ({}/{ne})", e.name, i + 1);
            if e.is_done(&self.spec.eval, &self.trainings[e.training]) {
                println!("sweep: {job}: done, skipped");
                continue;
            }
            if !eval_bin.exists() {
                bail!(
                    "{job}: {} is missing (build it: cargo build --release -p sonic-sim --bin sonic-eval)",
                    eval_bin.display()
                );
            }
            let training = &self.trainings[e.training];
            ensure!(
                training.is_done()?,
                "{job}: its training run {} is not done",
                training.name
            );
            println!("sweep: {job}: sonic-eval {}", shell_line(&e.args));
            let mut cmd = Command::new(&eval_bin);
            cmd.args(&threads).args(&e.args);
            run_job(&job, cmd)?;
        }
        self.write_table().context("table job")
    }

    /// Writes [`Plan::table`] to `OUT/table.md` and prints it.
    fn write_table(&self) -> anyhow::Result<()> {
        let rows = self.rows()?;
        let table = self.table(&rows)?;
        let path = self.out.join(TABLE_FILE);
        std::fs::create_dir_all(&self.out)
            .with_context(|| format!("creating {}", self.out.display()))?;
        std::fs::write(&path, &table).with_context(|| format!("writing {}", path.display()))?;
        print!("{table}");
        println!("wrote {}", path.display());
        if !self.spec.cost_limits.is_empty() {
            let plot = self.out.join(COST_LIMIT_PLOT);
            self.plot_cost_limits(&rows, &plot)?;
            println!("wrote {}", plot.display());
        }
        Ok(())
    }

    /// The table's rows: the runs that differ only in their seed make one row, in the order
    /// they were expanded, with their cells over the runs whose evaluations are all there.
    fn rows(&self) -> anyhow::Result<Vec<Row>> {
        let mut rows: Vec<Row> = Vec::new();
        for (i, t) in self.trainings.iter().enumerate() {
            let row = match rows
                .iter_mut()
                .position(|r| r.variant == t.variant && r.cost_limit == t.cost_limit)
            {
                Some(k) => &mut rows[k],
                None => {
                    rows.push(Row {
                        variant: t.variant,
                        cost_limit: t.cost_limit,
                        predictor: t.predictor.is_some(),
                        runs: 0,
                        finished: Vec::new(),
                        per_seed: vec![Vec::new(); self.spec.eval.scenarios.len()],
                    });
                    rows.last_mut().expect("just pushed")
                }
            };
            row.runs += 1;
            if let Some(results) = self.finished_evaluations(i)? {
                for (cell, r) in row.per_seed.iter_mut().zip(results) {
                    cell.extend(r.per_seed);
                }
                row.finished.push(t.seed);
            }
        }
        Ok(rows)
    }

    /// The markdown table of the sweep: a row per variant (and cost limit), a column per
    /// scenario, each cell SR / CR / ITR as mean ± std over every training seed x test seed pair
    /// of the row's finished runs (the sample std over the per-seed rows of the evaluations'
    /// JSON, as the paper reports), the published figure in brackets. A run is finished when
    /// every one of its evaluations has its JSON; each row names its finished seeds, so the
    /// table can be written while the sweep is under way.
    fn table(&self, rows: &[Row]) -> anyhow::Result<String> {
        let e = &self.spec.eval;
        let with_limits = self.trainings.iter().any(|t| t.cost_limit.is_some());
        let mut s = String::new();
        let last = e.first_seed + e.seeds - 1;
        let test_seeds = if e.seeds == 1 {
            format!("1 test seed ({last})")
        } else {
            format!("{} test seeds ({}-{last})", e.seeds, e.first_seed)
        };
        writeln!(
            s,
            "SR / CR / ITR (%) over {test_seeds}, {} episodes each: mean ± std over every training seed x test seed pair of a row's finished runs, the published figure (3 training seeds) in brackets; sweep {}.\n",
            e.episodes,
            self.file.display()
        )?;
        let limit_col = if with_limits { " cost limit |" } else { "" };
        writeln!(
            s,
            "| variant | paper's row |{limit_col} training seeds | {} |",
            e.scenarios.join(" | ")
        )?;
        writeln!(
            s,
            "|---|---|{}---|{}",
            if with_limits { "---|" } else { "" },
            "---|".repeat(e.scenarios.len())
        )?;
        for row in rows {
            let mut line = format!(
                "| `{}` | {} |",
                row.variant.name(),
                paper_row(row.variant, row.predictor)
            );
            if with_limits {
                match row.cost_limit {
                    Some(c) => write!(line, " {c} |")?,
                    None => line.push_str(" - |"),
                }
            }
            let of = format!("(of {})", row.runs);
            if row.finished.is_empty() {
                write!(line, " none {of} |")?;
            } else {
                let seeds: Vec<String> = row.finished.iter().map(u64::to_string).collect();
                write!(line, " {} {of} |", seeds.join(", "))?;
            }
            for (scenario, per_seed) in e.scenarios.iter().zip(&row.per_seed) {
                if per_seed.is_empty() {
                    line.push_str(" -");
                } else {
                    let (m, d) = Summary::mean_std(per_seed);
                    write!(
                        line,
                        " {:.2} ± {:.2} / {:.2} ± {:.2} / {:.2} ± {:.2}",
                        m.sr, d.sr, m.cr, d.cr, m.itr, d.itr
                    )?;
                }
                match published(row.variant, row.predictor, scenario) {
                    Some([sr, cr, itr]) => write!(line, " ({sr:.2} / {cr:.2} / {itr:.2}) |")?,
                    None => line.push_str(" |"),
                }
            }
            writeln!(s, "{line}")?;
        }
        Ok(s)
    }

    /// The paper's aggressiveness plot: SR, ITR and NT in the sweep's first scenario against the
    /// cost limit, a line per constrained variant over its finished runs.
    fn plot_cost_limits(&self, rows: &[Row], path: &Path) -> anyhow::Result<()> {
        let mut lines: Vec<(&str, Vec<(f64, [f64; 3])>)> = Vec::new();
        for row in rows {
            let (Some(limit), Some(per_seed)) = (row.cost_limit, row.per_seed.first()) else {
                continue;
            };
            if per_seed.is_empty() {
                continue;
            }
            let (m, _) = Summary::mean_std(per_seed);
            let point = (limit, [m.sr, m.itr, m.nt]);
            match lines
                .iter_mut()
                .find(|(name, _)| *name == row.variant.name())
            {
                Some((_, points)) => points.push(point),
                None => lines.push((row.variant.name(), vec![point])),
            }
        }
        for (_, points) in &mut lines {
            points.sort_by(|a, b| a.0.total_cmp(&b.0));
        }
        let scenario = &self.spec.eval.scenarios[0];
        sonic_train::plot::write_cost_limit_png(scenario, &lines, path)?;
        Ok(())
    }

    /// The evaluations of training run `i`, one per scenario in order, when every one has its
    /// JSON (None while one is missing); a JSON that is there must be whole and of the sweep's
    /// protocol.
    fn finished_evaluations(&self, i: usize) -> anyhow::Result<Option<Vec<Evaluation>>> {
        let e = &self.spec.eval;
        let mut results = Vec::with_capacity(e.scenarios.len());
        for scenario in &e.scenarios {
            let eval = self
                .evals
                .iter()
                .find(|x| x.training == i && &x.scenario == scenario)
                .context("every run has an evaluation per scenario")?;
            if !eval.json.exists() {
                return Ok(None);
            }
            let result = read_evaluation(&eval.json)
                .with_context(|| format!("evaluation job {}", eval.name))?;
            check_protocol(&result, e, scenario)
                .with_context(|| format!("{}", eval.json.display()))?;
            results.push(result);
        }
        Ok(Some(results))
    }

    /// Writes the Slurm scripts: `script` (the training array), `STEM-eval.sbatch` (the
    /// evaluation array), `STEM-table.sbatch` and `STEM-submit.sh`, which submits the three with
    /// each stage depending on the one before; also every training run's config layer.
    fn write_slurm(&self, script: &Path) -> anyhow::Result<()> {
        let cwd = std::env::current_dir()?;
        let script = if script.is_absolute() {
            script
                .strip_prefix(&cwd)
                .with_context(|| {
                    format!(
                        "the Slurm script {} is outside the repository root {} (its jobs run from the root)",
                        script.display(),
                        cwd.display()
                    )
                })?
                .to_owned()
        } else {
            script.to_owned()
        };
        let dir = script.parent().unwrap_or(Path::new("")).to_owned();
        let mut depth = 0;
        for c in dir.components() {
            match c {
                Component::Normal(_) => depth += 1,
                Component::CurDir => {}
                _ => bail!(
                    "the Slurm script {} must lie below the repository root, without `..`",
                    script.display()
                ),
            }
        }
        let root = if depth == 0 {
            ".".to_owned()
        } else {
            vec![".."; depth].join("/")
        };
        let stem = script
            .file_stem()
            .context("the Slurm script needs a file name")?
            .to_string_lossy()
            .into_owned();
        let sibling = |suffix: &str| dir.join(format!("{stem}{suffix}"));
        let (eval_script, table_script, submit) = (
            sibling("-eval.sbatch"),
            sibling("-table.sbatch"),
            sibling("-submit.sh"),
        );
        let logs = dir.join("logs");
        std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
        for t in &self.trainings {
            t.prepare()?;
        }
        let written = [
            (&script, self.slurm_train(&logs, &submit)),
            (&eval_script, self.slurm_eval(&logs, &submit)),
            (&table_script, self.slurm_table(&logs, &submit)),
            (
                &submit,
                self.slurm_submit(&root, &script, &eval_script, &table_script),
            ),
        ];
        for (path, text) in written {
            std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
        }
        set_executable(&submit)?;
        println!(
            "wrote {}, {}, {} and {} ({} training, {} evaluation and 1 table job); submit from anywhere with: bash {}",
            script.display(),
            eval_script.display(),
            table_script.display(),
            submit.display(),
            self.trainings.len(),
            self.evals.len(),
            submit.display()
        );
        Ok(())
    }

    /// The `#SBATCH` header of a stage.
    fn sbatch_header(&self, stage: &Stage, submit: &Path, logs: &Path) -> String {
        let sweep = self
            .file
            .file_stem()
            .map_or_else(|| "sweep".to_owned(), |s| s.to_string_lossy().into_owned());
        let mut s = format!(
            "#!/usr/bin/env bash\n\
             # The sweep {file}: {what}.\n\
             # Written by `sonic-train sweep {file} --slurm ...`; submit it with: bash {submit}\n\
             # Its jobs run from the repository root, to which every path here is relative.\n\
             #SBATCH --job-name={sweep}-{name}\n",
            what = stage.what,
            name = stage.name,
            file = self.file.display(),
            submit = submit.display(),
        );
        if let Some(n) = stage.array {
            writeln!(s, "#SBATCH --array=0-{}", n - 1).ok();
        }
        let log = if stage.array.is_some() {
            "%x-%A_%a"
        } else {
            "%x-%j"
        };
        writeln!(s, "#SBATCH --cpus-per-task={}", stage.cpus).ok();
        writeln!(s, "#SBATCH --time={}", stage.time).ok();
        writeln!(s, "#SBATCH --output={}/{log}.out", logs.display()).ok();
        if let Some(p) = &self.spec.slurm.partition {
            writeln!(s, "#SBATCH --partition={p}").ok();
        }
        if let Some(a) = &self.spec.slurm.account {
            writeln!(s, "#SBATCH --account={a}").ok();
        }
        s.push_str("set -euo pipefail\n");
        s
    }

    fn slurm_train(&self, logs: &Path, submit: &Path) -> String {
        let sl = &self.spec.slurm;
        let stage = Stage {
            name: "train",
            what: "its training runs, one array task each",
            array: Some(self.trainings.len()),
            time: &sl.train_time,
            cpus: sl.cpus_per_task,
        };
        let mut s = self.sbatch_header(&stage, submit, logs);
        s.push_str("case \"${SLURM_ARRAY_TASK_ID:?not an array task}\" in\n");
        for (i, t) in self.trainings.iter().enumerate() {
            writeln!(
                s,
                "{i}) dir={}\n   args=({}) ;;",
                shell_quote(&path_arg(&t.dir)),
                shell_line(&t.args)
            )
            .ok();
        }
        s.push_str(
            "*) echo \"no training task $SLURM_ARRAY_TASK_ID\" >&2; exit 1 ;;\nesac\n\
             # A finished run (its policy and the done marker) is not trained again; an interrupted\n\
             # one goes on from its last checkpoint (--resume).\n\
             if [[ -f $dir/done && -f $dir/policy.onnx ]]; then\n    \
                 echo \"$dir is done\"\n    exit 0\nfi\n\
             target/release/sonic-train --threads \"$SLURM_CPUS_PER_TASK\" \"${args[@]}\"\n\
             printf '%s\\n' \"${args[*]}\" >\"$dir/done\"\n",
        );
        s
    }

    fn slurm_eval(&self, logs: &Path, submit: &Path) -> String {
        let sl = &self.spec.slurm;
        let stage = Stage {
            name: "eval",
            what: "its evaluations, one array task per run and scenario",
            array: Some(self.evals.len()),
            time: &sl.eval_time,
            cpus: sl.cpus_per_task,
        };
        let mut s = self.sbatch_header(&stage, submit, logs);
        s.push_str("case \"${SLURM_ARRAY_TASK_ID:?not an array task}\" in\n");
        for (i, e) in self.evals.iter().enumerate() {
            writeln!(s, "{i}) args=({}) ;;", shell_line(&e.args)).ok();
        }
        s.push_str(
            "*) echo \"no evaluation task $SLURM_ARRAY_TASK_ID\" >&2; exit 1 ;;\nesac\n\
             target/release/sonic-eval --threads \"$SLURM_CPUS_PER_TASK\" \"${args[@]}\"\n",
        );
        s
    }

    fn slurm_table(&self, logs: &Path, submit: &Path) -> String {
        let stage = Stage {
            name: "table",
            what: "its table, gathered from the evaluations",
            array: None,
            time: &self.spec.slurm.table_time,
            cpus: 1,
        };
        let mut s = self.sbatch_header(&stage, submit, logs);
        writeln!(
            s,
            "target/release/sonic-train {}",
            shell_line(&self.table_args())
        )
        .ok();
        s
    }

    fn slurm_submit(&self, root: &str, train: &Path, eval: &Path, table: &Path) -> String {
        let q = |p: &Path| shell_quote(&path_arg(p));
        format!(
            "#!/usr/bin/env bash\n\
             # Submits the sweep {file} to Slurm: the training array, then the\n\
             # evaluation array once every training task has succeeded, then the table once every\n\
             # evaluation has. Prints the three job ids. Written by `sonic-train sweep`; runs from\n\
             # anywhere.\n\
             set -euo pipefail\n\
             cd \"$(dirname \"$0\")/{root}\"\n\
             for bin in target/release/sonic-train target/release/sonic-eval; do\n    \
                 if [[ ! -x $bin ]]; then\n        \
                     echo \"$bin is missing: cargo build --release -p sonic-train -p sonic-sim\" >&2\n        \
                     exit 1\n    \
                 fi\n\
             done\n\
             # --parsable prints JOBID or JOBID;CLUSTER.\n\
             train=$(sbatch --parsable {train})\n\
             train=${{train%%;*}}\n\
             eval=$(sbatch --parsable --dependency=afterok:\"$train\" --kill-on-invalid-dep=yes {eval})\n\
             eval=${{eval%%;*}}\n\
             table=$(sbatch --parsable --dependency=afterok:\"$eval\" --kill-on-invalid-dep=yes {table})\n\
             table=${{table%%;*}}\n\
             echo \"$train $eval $table\"\n",
            file = self.file.display(),
            train = q(train),
            eval = q(eval),
            table = q(table),
        )
    }
}

impl Training {
    fn new(
        spec: &SweepFile,
        files: &[(String, String)],
        out: &Path,
        variant: Variant,
        cost_limit: Option<f64>,
        seed: u64,
    ) -> anyhow::Result<Self> {
        let name = match cost_limit {
            Some(c) => format!("{}-cost-limit-{c}-seed-{seed}", variant.name()),
            None => format!("{}-seed-{seed}", variant.name()),
        };
        let dir = out.join(&name);
        let mut table = spec.overrides.clone();
        if let Some(c) = cost_limit {
            let lagrange = table
                .entry("lagrange")
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
            let lagrange = lagrange
                .as_table_mut()
                .context("`overrides.lagrange` must be a table")?;
            lagrange.insert("cost_limit".into(), toml::Value::Float(c));
        }
        let layer_path = dir.join(LAYER_FILE);
        let layer = (!table.is_empty())
            .then(|| {
                toml::to_string(&table).map(|body| {
                    format!(
                        "# The training run {name}'s layer over the sweep's recipes (its cost limit and the\n\
                         # sweep's overrides), written by `sonic-train sweep`, which compares it with the\n\
                         # sweep file before it runs or skips the run: do not edit.\n{body}"
                    )
                })
            })
            .transpose()?;
        let mut args = vec!["train".to_owned(), "--out".to_owned(), path_arg(&dir)];
        if spec.paper {
            args.push("--paper".to_owned());
        }
        for c in &spec.configs {
            args.extend(["--config".to_owned(), path_arg(c)]);
        }
        if layer.is_some() {
            args.extend(["--config".to_owned(), path_arg(&layer_path)]);
        }
        args.extend([
            "--variant".to_owned(),
            variant.name().to_owned(),
            "--seed".to_owned(),
            seed.to_string(),
            "--resume".to_owned(),
        ]);
        // The config `train` will build from these arguments, checked now.
        let mut layers = files.to_vec();
        let origin = path_arg(&layer_path);
        if let Some(text) = &layer {
            layers.push((origin, text.clone()));
        }
        let base = if spec.paper {
            TrainConfig::paper()
        } else {
            TrainConfig::default()
        };
        let loaded = base
            .overlay(&super::layers(&layers))
            .with_context(|| format!("the config of training job {name}"))?;
        super::warn(&loaded.warnings);
        let mut cfg = loaded.config;
        cfg.variant = variant;
        cfg.seed = seed;
        cfg.validate()
            .with_context(|| format!("the config of training job {name}"))?;
        Ok(Self {
            name,
            dir,
            variant,
            cost_limit,
            seed,
            layer,
            args,
            predictor: cfg.env.perception.predictor.model.clone(),
        })
    }

    /// The run finished: its policy is there and its marker holds these arguments (a marker with
    /// other arguments is an error: the sweep file changed under a finished run).
    fn is_done(&self) -> anyhow::Result<bool> {
        let done = self.dir.join(DONE_FILE);
        if !done.exists() || !self.dir.join("policy.onnx").exists() {
            return Ok(false);
        }
        let was = std::fs::read_to_string(&done)
            .with_context(|| format!("reading {}", done.display()))?;
        let now = self.args.join(" ");
        ensure!(
            was.trim_end() == now,
            "training job {} finished as `sonic-train {}`, but the sweep now asks for `sonic-train {now}`; remove {} to train it again",
            self.name,
            was.trim_end(),
            self.dir.display()
        );
        Ok(true)
    }

    /// Writes the run's config layer into its folder and says whether the run is done. A run
    /// that has begun (a checkpoint) or finished under another layer is an error rather than
    /// resumed or kept under a config it was not trained with.
    fn prepare(&self) -> anyhow::Result<bool> {
        let path = self.dir.join(LAYER_FILE);
        let old = std::fs::read_to_string(&path).ok();
        let started = self
            .dir
            .join(sonic_train::trainer::CHECKPOINT_FILE)
            .exists()
            || self.dir.join(DONE_FILE).exists();
        // The fields compared, not the text: a comment may change between versions.
        let fields = |t: Option<&str>| t.map(|t| t.parse::<toml::Table>().ok());
        if started && fields(old.as_deref()) != fields(self.layer.as_deref()) {
            bail!(
                "training job {}: {} has a run under another {} than the sweep's now; remove the folder to train it again",
                self.name,
                self.dir.display(),
                LAYER_FILE
            );
        }
        let done = self.is_done()?;
        if let Some(text) = &self.layer
            && old.as_deref() != Some(text)
        {
            std::fs::create_dir_all(&self.dir)
                .with_context(|| format!("creating {}", self.dir.display()))?;
            std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
        }
        Ok(done)
    }

    fn mark_done(&self) -> anyhow::Result<()> {
        let path = self.dir.join(DONE_FILE);
        std::fs::write(&path, format!("{}\n", self.args.join(" ")))
            .with_context(|| format!("writing {}", path.display()))
    }
}

impl Eval {
    /// The evaluation's JSON is there, whole, of this protocol, and not older than the policy it
    /// evaluated (a run trained again makes its evaluations run again).
    fn is_done(&self, spec: &EvalSpec, training: &Training) -> bool {
        let modified = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
        let (json, policy) = (
            modified(&self.json),
            modified(&training.dir.join("policy.onnx")),
        );
        matches!((json, policy), (Some(j), Some(p)) if j >= p)
            && read_evaluation(&self.json)
                .and_then(|e| check_protocol(&e, spec, &self.scenario))
                .is_ok()
    }
}

/// An evaluation's JSON (`sonic-eval --json`).
fn read_evaluation(path: &Path) -> anyhow::Result<Evaluation> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// The evaluation ran the sweep's protocol in `scenario`.
fn check_protocol(e: &Evaluation, spec: &EvalSpec, scenario: &str) -> anyhow::Result<()> {
    let got = (
        e.world.scenario.name(),
        e.first_seed,
        e.seeds,
        e.episodes_per_seed,
        e.per_seed.len(),
    );
    let want = (
        scenario,
        spec.first_seed,
        spec.seeds,
        spec.episodes,
        spec.seeds as usize,
    );
    ensure!(
        got == want,
        "evaluated (scenario, first seed, seeds, episodes, per-seed rows) {got:?}, the sweep asks for {want:?}"
    );
    Ok(())
}

/// Runs one job's command; a failure names the job.
fn run_job(job: &str, mut cmd: Command) -> anyhow::Result<()> {
    let status = cmd
        .status()
        .with_context(|| format!("{job}: starting {:?}", cmd.get_program()))?;
    if !status.success() {
        bail!("{job} failed ({status}); the sweep stops here (run it again to go on)");
    }
    Ok(())
}

/// `arg` as one bash word.
fn shell_quote(arg: &str) -> String {
    let plain = !arg.is_empty()
        && arg
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"-_./:=,+@%".contains(&b));
    if plain {
        arg.to_owned()
    } else {
        format!("'{}'", arg.replace('\'', r"'\''"))
    }
}

/// `args` as a bash command line.
fn shell_line(args: &[String]) -> String {
    args.iter()
        .map(|a| shell_quote(a))
        .collect::<Vec<_>>()
        .join(" ")
}

fn set_executable(path: &Path) -> anyhow::Result<()> {
    use std::os::unix::fs::PermissionsExt;
    let mut perm = std::fs::metadata(path)?.permissions();
    perm.set_mode(0o755);
    std::fs::set_permissions(path, perm).with_context(|| format!("chmod {}", path.display()))
}
