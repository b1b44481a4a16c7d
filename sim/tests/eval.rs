//! The evaluation protocol end to end: determinism across runs and thread counts, and the
//! `sonic-eval` command line's handling of bad input.

use std::process::Command;

use sonic_sim::eval::evaluate;
use sonic_sim::policy::{OrcaRobot, RobotPolicy};
use sonic_sim::world::{Scenario, WorldConfig};

fn eval_json(cfg: &WorldConfig, threads: usize) -> String {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    let make = || Box::new(OrcaRobot::default()) as Box<dyn RobotPolicy>;
    let eval = pool.install(|| evaluate(cfg, &make, 0, 2, 6, &|| {}).unwrap());
    serde_json::to_string(&eval).unwrap()
}

#[test]
fn same_seeds_give_identical_json_for_any_thread_count() {
    for scenario in Scenario::ALL {
        let cfg = WorldConfig {
            scenario,
            ..WorldConfig::default()
        };
        let one = eval_json(&cfg, 1);
        assert_eq!(one, eval_json(&cfg, 1), "{scenario:?}: two runs differ");
        assert_eq!(
            one,
            eval_json(&cfg, 3),
            "{scenario:?}: 1 and 3 threads differ"
        );
    }
}

#[test]
fn a_later_first_seed_draws_that_seeds_episodes_and_no_earlier_ones() {
    let cfg = WorldConfig::default();
    let make = || Box::new(OrcaRobot::default()) as Box<dyn RobotPolicy>;
    let both = evaluate(&cfg, &make, 0, 2, 4, &|| {}).unwrap();
    let second = evaluate(&cfg, &make, 1, 1, 4, &|| {}).unwrap();
    assert_eq!(second.first_seed, 1);
    let seeds = |e: &sonic_sim::eval::Evaluation| -> Vec<u64> {
        e.episodes.iter().map(|m| m.seed).collect()
    };
    assert_eq!(seeds(&second), seeds(&both)[4..]);
    assert_eq!(
        serde_json::to_string(&second.episodes).unwrap(),
        serde_json::to_string(&both.episodes[4..]).unwrap()
    );
}

fn sonic_eval(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_sonic-eval"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

#[test]
fn bad_arguments_exit_2_with_one_line_naming_the_field() {
    let dir = std::env::temp_dir().join(format!("sonic-eval-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad_radius = dir.join("bad.toml");
    std::fs::write(&bad_radius, "[robot]\nradius_m = -0.3\n").unwrap();
    let unknown_field = dir.join("unknown.toml");
    std::fs::write(&unknown_field, "speed_of_light = 3\n").unwrap();
    let cases: [(&[&str], &str); 8] = [
        (&["--scenario", "moon"], "scenario"),
        (&["--policy", "teleport"], "policy"),
        (&["--humans", "500"], "humans.count"),
        (&["--arena-half", "NaN"], "arena_half_m"),
        (
            &["--config", bad_radius.to_str().unwrap()],
            "robot.radius_m",
        ),
        (
            &["--config", unknown_field.to_str().unwrap()],
            "speed_of_light",
        ),
        (&["--render", "first", "x.png"], "render EPISODE"),
        (&["--first-seed", "4294967295"], "first-seed"),
    ];
    for (args, field) in cases {
        let (code, _, stderr) = sonic_eval(args);
        assert_eq!(code, 2, "{args:?}: exit code {code}, stderr {stderr}");
        assert_eq!(
            stderr.trim_end().lines().count(),
            1,
            "{args:?}: not one line: {stderr}"
        );
        assert!(
            stderr.contains(field),
            "{args:?}: {stderr} does not name {field}"
        );
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
    }
}

#[test]
fn a_small_run_prints_the_table_row_and_writes_json_and_a_picture() {
    let dir = std::env::temp_dir().join(format!("sonic-eval-run-{}", std::process::id()));
    let json = dir.join("r.json");
    let (code, stdout, stderr) = sonic_eval(&[
        "--policy",
        "sf",
        "--seeds",
        "2",
        "--episodes",
        "3",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stderr}");
    assert!(stdout.contains("| sf | in-distribution |"), "{stdout}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["episodes"].as_array().unwrap().len(), 6);
    assert_eq!(v["per_seed"].as_array().unwrap().len(), 2);
    let png = dir.join("ep.png");
    let (code, _, stderr) =
        sonic_eval(&["--policy", "orca", "--render", "3", png.to_str().unwrap()]);
    assert_eq!(code, 0, "{stderr}");
    assert!(std::fs::metadata(&png).unwrap().len() > 10_000);
}
