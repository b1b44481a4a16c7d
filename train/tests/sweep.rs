//! `sonic-train sweep`: a sweep file's expansion into jobs (names, commands, generated config
//! layers), the resumable local run of `train/sweeps/tiny.toml` with the real binaries, and the
//! Slurm scripts (their array and dependency lines, and their jobs run by a stand-in `sbatch`).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;
use std::time::SystemTime;

const SONIC_TRAIN: &str = env!("CARGO_BIN_EXE_sonic-train");

/// The repository root.
fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("train/ has a parent")
        .to_owned()
}

/// A fresh scratch folder for one test.
fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("sweep-{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `sonic-train ARGS` in `cwd`.
fn sonic_train(cwd: &Path, args: &[&str]) -> Output {
    Command::new(SONIC_TRAIN)
        .args(args)
        .current_dir(cwd)
        .output()
        .expect("sonic-train runs")
}

fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

fn ok(out: Output) -> String {
    let t = text(&out);
    assert!(out.status.success(), "sonic-train failed:\n{t}");
    t
}

/// The sweep runs `sonic-eval` from beside `sonic-train`; it belongs to sonic-sim, which this
/// package's build does not link, so it is built here into the same target folder and profile
/// (quick when it is fresh, as after `cargo test --workspace`).
fn ensure_sonic_eval() {
    static BUILT: OnceLock<()> = OnceLock::new();
    BUILT.get_or_init(|| {
        let bin_dir = Path::new(SONIC_TRAIN).parent().unwrap();
        let target = bin_dir.parent().unwrap();
        let mut cmd = Command::new(env!("CARGO"));
        cmd.args([
            "build",
            "-p",
            "sonic-sim",
            "--bin",
            "sonic-eval",
            "--target-dir",
        ])
        .arg(target)
        .current_dir(root());
        match bin_dir.file_name().and_then(|n| n.to_str()) {
            Some("debug") => {}
            Some("release") => {
                cmd.arg("--release");
            }
            Some(profile) => {
                cmd.args(["--profile", profile]);
            }
            None => panic!("no profile folder in {SONIC_TRAIN}"),
        }
        let status = cmd.status().expect("cargo runs");
        assert!(status.success(), "building sonic-eval: {status}");
    });
}

fn mtime(p: &Path) -> SystemTime {
    std::fs::metadata(p)
        .and_then(|m| m.modified())
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The job lines of `--dry-run`: (kind, name, state).
fn jobs(listing: &str) -> Vec<(String, String, String)> {
    listing
        .lines()
        .filter(|l| l.starts_with("train ") || l.starts_with("eval "))
        .map(|l| {
            let (head, _) = l.split_once(": ").unwrap();
            let mut w = head.split(' ');
            let kind = w.next().unwrap().to_owned();
            let name = w.next().unwrap().to_owned();
            let state = head[head.find('[').unwrap() + 1..head.len() - 1].to_owned();
            (kind, name, state)
        })
        .collect()
}

const EXPANSION: &str = r#"
out = "OUT"
configs = ["RECIPE"]
variants = ["rl-aci", "sonic", "crl-collision"]
seeds = [1, 2]
cost_limits = [0.2, 0.4]

[overrides]
total_steps = 3_000_000

[overrides.env.world]
scenario = "in-distribution"

[eval]
scenarios = ["in-distribution", "groups"]
"#;

#[test]
fn a_sweep_expands_into_runs_evaluations_and_a_table() {
    let dir = scratch("expansion");
    let out = dir.join("out");
    let file = dir.join("expansion.toml");
    let recipe = root().join("train/sonic-cv.toml");
    std::fs::write(
        &file,
        EXPANSION
            .replace("OUT", out.to_str().unwrap())
            .replace("RECIPE", recipe.to_str().unwrap()),
    )
    .unwrap();
    let listing = ok(sonic_train(&dir, &["sweep", "expansion.toml", "--dry-run"]));
    let jobs = jobs(&listing);
    // The cost limits apply to the constrained variants only: 2 + 2 x 2 x 2 runs.
    let trains: Vec<&str> = jobs
        .iter()
        .filter(|j| j.0 == "train")
        .map(|j| j.1.as_str())
        .collect();
    assert_eq!(
        trains,
        [
            "rl-aci-seed-1",
            "rl-aci-seed-2",
            "sonic-cost-limit-0.2-seed-1",
            "sonic-cost-limit-0.2-seed-2",
            "sonic-cost-limit-0.4-seed-1",
            "sonic-cost-limit-0.4-seed-2",
            "crl-collision-cost-limit-0.2-seed-1",
            "crl-collision-cost-limit-0.2-seed-2",
            "crl-collision-cost-limit-0.4-seed-1",
            "crl-collision-cost-limit-0.4-seed-2",
        ]
    );
    let evals: Vec<&str> = jobs
        .iter()
        .filter(|j| j.0 == "eval")
        .map(|j| j.1.as_str())
        .collect();
    assert_eq!(evals.len(), 20, "{listing}");
    assert_eq!(evals[0], "rl-aci-seed-1/eval-in-distribution");
    assert_eq!(evals[1], "rl-aci-seed-1/eval-groups");
    assert!(jobs.iter().all(|j| j.2 == "to run"), "{listing}");
    assert!(listing.contains("1 table job"), "{listing}");
    // The commands: the recipes, then the run's layer, the variant and the seed; the protocol's
    // defaults (5 test seeds x 250 episodes from seed 0).
    let run = out.join("sonic-cost-limit-0.2-seed-1");
    let d = run.display();
    assert!(
        listing.contains(&format!(
            "sonic-train train --out {d} --config {} --config {d}/sweep-layer.toml --variant sonic --seed 1 --resume",
            recipe.display()
        )),
        "{listing}"
    );
    assert!(
        listing.contains(&format!(
            "sonic-eval --policy onnx:{d}/policy.onnx --scenario groups --seeds 5 --episodes 250 --first-seed 0 --json {d}/eval-groups.json\n"
        )),
        "{listing}"
    );
    assert!(
        listing.contains("sonic-train sweep expansion.toml --table"),
        "{listing}"
    );
    assert!(!out.exists(), "--dry-run writes nothing");

    // --slurm writes each run's layer: the overrides, and the cost limit where there is one.
    ok(sonic_train(
        &dir,
        &[
            "sweep",
            "expansion.toml",
            "--slurm",
            "slurm/expansion.sbatch",
        ],
    ));
    let layer = |run: &str| -> toml::Table {
        std::fs::read_to_string(out.join(run).join("sweep-layer.toml"))
            .unwrap()
            .parse()
            .unwrap()
    };
    let constrained = layer("crl-collision-cost-limit-0.4-seed-2");
    assert_eq!(constrained["lagrange"]["cost_limit"].as_float(), Some(0.4));
    assert_eq!(constrained["total_steps"].as_integer(), Some(3_000_000));
    assert_eq!(
        constrained["env"]["world"]["scenario"].as_str(),
        Some("in-distribution")
    );
    let unconstrained = layer("rl-aci-seed-1");
    assert!(!unconstrained.contains_key("lagrange"), "{unconstrained:?}");
    assert_eq!(unconstrained["total_steps"].as_integer(), Some(3_000_000));
}

#[test]
fn a_learned_predictor_goes_to_the_evaluation_and_bad_files_name_the_culprit() {
    let dir = scratch("errors");
    let write = |name: &str, body: &str| {
        let p = dir.join(name);
        std::fs::write(&p, body).unwrap();
        p
    };
    // SoNIC (w/ GST): the evaluation runs the policy behind the predictor it was trained with.
    let gst = write(
        "gst.toml",
        &format!(
            "out = {:?}\nconfigs = [\"train/gst.toml\"]\nvariants = [\"sonic\"]\nseeds = [7]\n[eval]\nscenarios = [\"rushing\"]\nseeds = 2\nepisodes = 3\nfirst_seed = 100\n",
            dir.join("out").to_str().unwrap()
        ),
    );
    let listing = ok(sonic_train(
        &root(),
        &["sweep", gst.to_str().unwrap(), "--dry-run"],
    ));
    assert!(
        listing.contains("--scenario rushing --seeds 2 --episodes 3 --first-seed 100 --json ")
            && listing.contains(" --predictor models/assets/gst-predictor.onnx\n"),
        "{listing}"
    );
    assert!(
        !listing.contains("sweep-layer.toml"),
        "no layer without overrides: {listing}"
    );

    let failing = |body: &str| {
        let f = write("bad.toml", body);
        let out = sonic_train(&root(), &["sweep", f.to_str().unwrap(), "--dry-run"]);
        assert!(!out.status.success());
        text(&out)
    };
    let base = "out = \"x\"\nseeds = [1]\n[eval]\nscenarios = [\"in-distribution\"]\n";
    let e = failing(&format!("variants = [\"sonicc\"]\n{base}"));
    assert!(e.contains("unknown variant \"sonicc\""), "{e}");
    let e = failing(&format!(
        "variants = [\"rl-aci\"]\n{base}[overrides.ppo]\nnum_envs = 0\n"
    ));
    assert!(
        e.contains("training job rl-aci-seed-1") && e.contains("ppo.num_envs"),
        "{e}"
    );
    let e = failing(
        "variants = [\"sonic\"]\nseeds = [1]\nout = \"x\"\n[eval]\nscenarios = [\"crowded\"]\n",
    );
    assert!(e.contains("crowded"), "{e}");
    let e = failing(&format!("variants = [\"sonic\"]\nseed = [1]\n{base}"));
    assert!(e.contains("seed"), "{e}");
}

#[test]
fn tiny_runs_here_and_a_finished_job_is_not_run_again() {
    ensure_sonic_eval();
    let dir = scratch("local");
    let out = dir.join("tiny");
    let tiny = root().join("train/sweeps/tiny.toml");
    let sweep = |extra: &[&str]| {
        let mut args = vec![
            "sweep",
            tiny.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend(extra);
        sonic_train(&root(), &args)
    };
    let first = ok(sweep(&[]));
    let runs = ["sonic-seed-1", "sonic-seed-2"];
    let scenarios = ["in-distribution", "social-force"];
    for run in runs {
        let d = out.join(run);
        for f in ["policy.onnx", "done", "sweep-layer.toml", "config.toml"] {
            assert!(d.join(f).exists(), "{}/{f}\n{first}", d.display());
        }
        for s in scenarios {
            assert!(d.join(format!("eval-{s}.json")).exists(), "{first}");
        }
        // The run was trained as the layer says.
        let cfg: toml::Table = std::fs::read_to_string(d.join("config.toml"))
            .unwrap()
            .parse()
            .unwrap();
        assert_eq!(cfg["total_steps"].as_integer(), Some(256));
        assert_eq!(cfg["ppo"]["num_envs"].as_integer(), Some(4));
        assert_eq!(cfg["ppo"]["rollout_len"].as_integer(), Some(16));
    }
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(
        table.contains(
            "| variant | paper's row | training seeds | in-distribution | social-force |"
        ),
        "{table}"
    );
    let sonic_row = |table: &str| {
        table
            .lines()
            .find(|l| l.starts_with("| `sonic` | SoNIC (w/ CV) |"))
            .unwrap_or_else(|| panic!("{table}"))
            .to_owned()
    };
    let row = sonic_row(&table);
    // Both seeds, then two cells, each SR / CR / ITR as mean ± std beside the paper's figure.
    assert!(row.contains("| 1, 2 (of 2) |"), "{row}");
    assert_eq!(row.matches('±').count(), 6, "{row}");
    assert!(row.contains("(96.03 / 3.73 / 2.40)"), "{row}");
    assert!(row.contains("(98.48 / 1.39 / 2.04)"), "{row}");
    assert!(
        table.contains("over 1 test seed (0), 2 episodes each"),
        "{table}"
    );
    assert!(
        !out.join("cost-limits.png").exists(),
        "a plot without cost limits"
    );

    // Again: every job is done and nothing is rewritten.
    let policy = out.join("sonic-seed-1/policy.onnx");
    let json = out.join("sonic-seed-2/eval-social-force.json");
    let (p0, j0) = (mtime(&policy), mtime(&json));
    let again = ok(sweep(&[]));
    assert_eq!(again.matches("done, skipped").count(), 6, "{again}");
    assert_eq!((mtime(&policy), mtime(&json)), (p0, j0));

    // A missing or cut-off evaluation and a run without its marker run again, and only they.
    std::fs::remove_file(out.join("sonic-seed-1/eval-in-distribution.json")).unwrap();
    // Meanwhile the table has the finished run alone.
    ok(sweep(&["--table"]));
    let partial = sonic_row(&std::fs::read_to_string(out.join("table.md")).unwrap());
    assert!(partial.contains("| 2 (of 2) |"), "{partial}");
    assert_ne!(partial, row, "one seed's figures, not two");
    let cut = std::fs::read_to_string(&json).unwrap();
    std::fs::write(&json, &cut[..cut.len() / 2]).unwrap();
    std::fs::remove_file(out.join("sonic-seed-2/done")).unwrap();
    let listing = ok(sweep(&["--dry-run"]));
    let states: Vec<(String, String)> = jobs(&listing)
        .into_iter()
        .map(|(_, name, state)| (name, state))
        .collect();
    let to_run: Vec<&str> = states
        .iter()
        .filter(|(_, s)| s == "to run")
        .map(|(n, _)| n.as_str())
        .collect();
    assert_eq!(
        to_run,
        [
            "sonic-seed-2",
            "sonic-seed-1/eval-in-distribution",
            "sonic-seed-2/eval-social-force"
        ],
        "{listing}"
    );
    let kept = out.join("sonic-seed-2/eval-in-distribution.json");
    let k0 = mtime(&kept);
    let third = ok(sweep(&[]));
    // sonic-seed-2 resumed (at its end: nothing to train) and exported its policy again, so its
    // other evaluation, older than that policy now, ran again too.
    assert_eq!(third.matches("done, skipped").count(), 2, "{third}");
    assert!(third.contains("evaluation job sonic-seed-2/eval-in-distribution (3/4): sonic-eval"));
    assert_ne!(mtime(&kept), k0);
    assert_eq!(mtime(&policy), p0, "sonic-seed-1 was not trained again");
    assert!(out.join("sonic-seed-2/done").exists());
    assert_eq!(ok(sweep(&["--dry-run"])).matches("[to run]").count(), 0);

    // A failing job stops the sweep and names the job; the jobs after it do not run.
    std::fs::write(out.join("sonic-seed-2/policy.onnx"), b"not onnx").unwrap();
    std::fs::remove_file(out.join("sonic-seed-2/eval-in-distribution.json")).unwrap();
    std::fs::remove_file(out.join("sonic-seed-2/eval-social-force.json")).unwrap();
    std::fs::remove_file(out.join("table.md")).unwrap();
    let failed = sweep(&[]);
    let t = text(&failed);
    assert!(!failed.status.success(), "{t}");
    assert!(
        t.contains("evaluation job sonic-seed-2/eval-in-distribution (3/4) failed"),
        "{t}"
    );
    assert!(!t.contains("eval-social-force (4/4)"), "{t}");
    assert!(!out.join("table.md").exists());

    // A finished run whose layer the sweep file no longer gives is an error, not skipped.
    let changed = dir.join("changed.toml");
    std::fs::write(
        &changed,
        std::fs::read_to_string(&tiny)
            .unwrap()
            .replace("total_steps = 256", "total_steps = 320"),
    )
    .unwrap();
    let out_s = out.to_str().unwrap();
    let e = sonic_train(
        &root(),
        &["sweep", changed.to_str().unwrap(), "--out", out_s],
    );
    let t = text(&e);
    assert!(!e.status.success(), "{t}");
    assert!(
        t.contains("training job sonic-seed-1") && t.contains("remove the folder"),
        "{t}"
    );
}

#[test]
fn a_sweep_over_cost_limits_plots_them_beside_its_table() {
    ensure_sonic_eval();
    let dir = scratch("cost-limits");
    let file = dir.join("limits.toml");
    let tiny = std::fs::read_to_string(root().join("train/sweeps/tiny.toml")).unwrap();
    // tiny.toml's runs, one seed of a constrained and an unconstrained variant at two limits.
    std::fs::write(
        &file,
        tiny.replace(
            "variants = [\"sonic\"]\nseeds = [1, 2]",
            "variants = [\"sonic\", \"rl-aci\"]\nseeds = [1]\ncost_limits = [1.5, 0.2]",
        ),
    )
    .unwrap();
    let out = dir.join("out");
    let args = [
        "sweep",
        file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    ok(sonic_train(&root(), &args));
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    let rows: Vec<&str> = table.lines().filter(|l| l.starts_with("| `")).collect();
    assert_eq!(rows.len(), 3, "{table}");
    assert!(
        rows[0].starts_with("| `sonic` | SoNIC (w/ CV) | 1.5 | 1 (of 1) |"),
        "{table}"
    );
    assert!(
        rows[1].starts_with("| `sonic` | SoNIC (w/ CV) | 0.2 | 1 (of 1) |"),
        "{table}"
    );
    assert!(
        rows[2].starts_with("| `rl-aci` | RL (w/ ACI) | - | 1 (of 1) |"),
        "{table}"
    );
    // A PNG of three panels side by side (600 x 450 each).
    let png = std::fs::read(out.join("cost-limits.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let be = |b: &[u8]| u32::from_be_bytes(b.try_into().unwrap());
    assert_eq!((be(&png[16..20]), be(&png[20..24])), (1800, 450));
}

#[test]
fn slurm_scripts_chain_the_arrays_and_run_the_jobs() {
    ensure_sonic_eval();
    // A repository root of its own: the scripts run from the root, with the binaries under
    // target/release (here links to the ones built).
    let dir = scratch("slurm");
    let bin = dir.join("target/release");
    std::fs::create_dir_all(&bin).unwrap();
    let built = Path::new(SONIC_TRAIN).parent().unwrap();
    for b in ["sonic-train", "sonic-eval"] {
        std::os::unix::fs::symlink(built.join(b), bin.join(b)).unwrap();
    }
    let tiny = root().join("train/sweeps/tiny.toml");
    let args = [
        "sweep",
        tiny.to_str().unwrap(),
        "--out",
        "runs/tiny",
        "--slurm",
        "slurm/tiny.sbatch",
    ];
    let said = ok(sonic_train(&dir, &args));
    assert!(
        said.contains("2 training, 4 evaluation and 1 table job"),
        "{said}"
    );
    let read = |p: &str| std::fs::read_to_string(dir.join(p)).unwrap();
    let train = read("slurm/tiny.sbatch");
    let eval = read("slurm/tiny-eval.sbatch");
    let table = read("slurm/tiny-table.sbatch");
    let submit = read("slurm/tiny-submit.sh");
    assert!(train.contains("\n#SBATCH --array=0-1\n"), "{train}");
    assert!(
        train.contains("\n#SBATCH --cpus-per-task=1\n#SBATCH --time=00:10:00\n"),
        "{train}"
    );
    assert!(
        train.contains(
            "0) dir=runs/tiny/sonic-seed-1\n   args=(train --out runs/tiny/sonic-seed-1 --config runs/tiny/sonic-seed-1/sweep-layer.toml --variant sonic --seed 1 --resume) ;;"
        ),
        "{train}"
    );
    assert!(train.contains("target/release/sonic-train --threads \"$SLURM_CPUS_PER_TASK\""));
    assert!(eval.contains("\n#SBATCH --array=0-3\n"), "{eval}");
    assert!(
        eval.contains("3) args=(--policy onnx:runs/tiny/sonic-seed-2/policy.onnx --scenario social-force --seeds 1 --episodes 2 --first-seed 0 --json runs/tiny/sonic-seed-2/eval-social-force.json) ;;"),
        "{eval}"
    );
    assert!(!table.contains("--array"), "{table}");
    assert!(
        table.contains(&format!(
            "target/release/sonic-train sweep {} --out runs/tiny --table",
            tiny.display()
        )),
        "{table}"
    );
    assert!(submit.contains("cd \"$(dirname \"$0\")/..\""), "{submit}");
    assert!(
        submit.contains("train=$(sbatch --parsable slurm/tiny.sbatch)"),
        "{submit}"
    );
    assert!(
        submit.contains(
            "eval=$(sbatch --parsable --dependency=afterok:\"$train\" --kill-on-invalid-dep=yes slurm/tiny-eval.sbatch)"
        ),
        "{submit}"
    );
    assert!(
        submit.contains(
            "table=$(sbatch --parsable --dependency=afterok:\"$eval\" --kill-on-invalid-dep=yes slurm/tiny-table.sbatch)"
        ),
        "{submit}"
    );
    for s in [
        "slurm/tiny.sbatch",
        "slurm/tiny-eval.sbatch",
        "slurm/tiny-table.sbatch",
        "slurm/tiny-submit.sh",
    ] {
        let st = Command::new("bash")
            .args(["-n", s])
            .current_dir(&dir)
            .status()
            .unwrap();
        assert!(st.success(), "bash -n {s}");
    }
    assert!(dir.join("runs/tiny/sonic-seed-2/sweep-layer.toml").exists());

    // A stand-in sbatch that runs each array task at once, in order, as Slurm would from the
    // directory it was called in, and checks that each dependency is a job it ran.
    let fake = dir.join("fake-bin");
    std::fs::create_dir_all(&fake).unwrap();
    std::fs::write(
        fake.join("sbatch"),
        r#"#!/usr/bin/env bash
set -euo pipefail
state=${FAKE_SBATCH_STATE:?}
script=${@: -1}
for a in "$@"; do
    if [[ $a == --dependency=afterok:* ]]; then
        grep -qx "${a#--dependency=afterok:}" "$state" || { echo "unknown dependency $a" >&2; exit 1; }
    fi
done
id=$(( $(wc -l <"$state") + 100 ))
range=$(sed -n 's/^#SBATCH --array=//p' "$script")
if [[ -n $range ]]; then
    for ((i = ${range%-*}; i <= ${range#*-}; i++)); do
        SLURM_ARRAY_TASK_ID=$i SLURM_CPUS_PER_TASK=1 bash "$script" >&2
    done
else
    SLURM_CPUS_PER_TASK=1 bash "$script" >&2
fi
echo "$id" >>"$state"
echo "$id;cluster"
"#,
    )
    .unwrap();
    {
        use std::os::unix::fs::PermissionsExt;
        let sbatch = fake.join("sbatch");
        let mut perm = std::fs::metadata(&sbatch).unwrap().permissions();
        perm.set_mode(0o755);
        std::fs::set_permissions(&sbatch, perm).unwrap();
    }
    let state = dir.join("sbatch-state");
    std::fs::write(&state, "").unwrap();
    let path = format!("{}:{}", fake.display(), std::env::var("PATH").unwrap());
    let run = Command::new("bash")
        .arg(dir.join("slurm/tiny-submit.sh"))
        .current_dir("/")
        .env("PATH", path)
        .env("FAKE_SBATCH_STATE", &state)
        .output()
        .unwrap();
    let t = text(&run);
    assert!(run.status.success(), "{t}");
    assert_eq!(String::from_utf8_lossy(&run.stdout), "100 101 102\n", "{t}");
    for r in ["sonic-seed-1", "sonic-seed-2"] {
        let d = dir.join("runs/tiny").join(r);
        assert!(d.join("policy.onnx").exists());
        assert!(d.join("eval-social-force.json").exists());
        // The marker the Slurm task writes is the one a local run writes.
        let done = std::fs::read_to_string(d.join("done")).unwrap();
        assert_eq!(
            done,
            format!(
                "train --out runs/tiny/{r} --config runs/tiny/{r}/sweep-layer.toml --variant sonic --seed {} --resume\n",
                &r[r.len() - 1..]
            )
        );
    }
    assert!(dir.join("runs/tiny/table.md").exists(), "{t}");
    // So a local run afterwards finds every job done.
    let local = ok(sonic_train(&dir, &args[..4]));
    assert_eq!(local.matches("done, skipped").count(), 6, "{local}");
}
