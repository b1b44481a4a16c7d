//! Prints the "Perception and uncertainty" table of the README and plots DtACI's estimated radius
//! against the realised error for one person.
//!
//! `cargo run --release -p sonic-tests --bin perception-report -- --episodes 20`

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use plotters::prelude::*;
use plotters::style::{FontStyle, register_font};
use sonic_models::config;
use sonic_models::dtaci::DtAciConfig;
use sonic_models::predict::PRED_STEPS;
use sonic_sim::world::Scenario;
use sonic_tests::{Harness, RadiusSample, Summary, measure};

/// Command-line arguments.
#[derive(Parser, Debug)]
struct Args {
    /// Episodes per scenario for the detector, tracker and predictor figures.
    #[arg(long, default_value_t = 20)]
    episodes: u64,
    /// Steps per episode (196 = 49 s, the reference's episode).
    #[arg(long, default_value_t = 196)]
    steps: usize,
    /// Episodes of the long DtACI runs.
    #[arg(long, default_value_t = 10)]
    long_episodes: u64,
    /// Steps per long DtACI run (800 = 200 s).
    #[arg(long, default_value_t = 800)]
    long_steps: usize,
    /// Where the plot goes.
    #[arg(long, default_value = "target/perception-report")]
    out_dir: PathBuf,
    /// Use the two-leg person model of the LiDAR instead of circles.
    #[arg(long)]
    legs: bool,
    /// A learned predictor (ONNX, `sonic-train gst`): two more columns with it in place of
    /// constant velocity.
    #[arg(long)]
    predictor: Option<PathBuf>,
    /// DtACI settings (TOML, any of the fields of `[perception.dtaci]` in config/sonicd.toml)
    /// in place of the defaults.
    #[arg(long)]
    dtaci: Option<PathBuf>,
}

/// The font the simulator's renderer embeds (DejaVu Sans).
static FONT: &[u8] = include_bytes!("../../../sim/assets/DejaVuSans.ttf");

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let dtaci: DtAciConfig = match &args.dtaci {
        Some(path) => {
            let text = config::read(path)?;
            let origin = path.display().to_string();
            let layer = config::Layer {
                origin: &origin,
                text: &text,
            };
            config::load(layer, &[], &[])?.config
        }
        None => DtAciConfig::default(),
    };
    // Seeds 1000 + k: the test range of the reference is 1042 + 2k; any fixed range will do.
    let seeds = |n: u64| (0..n).map(|k| 1000 + k);
    let harness = |scenario, steps, model: &Option<PathBuf>| {
        let mut h = Harness::new(scenario, steps);
        h.lidar.legs = args.legs;
        h.perception.predictor.model.clone_from(model);
        h.perception.dtaci = dtaci;
        h
    };
    let mut predictors = vec![("CV", None)];
    if let Some(p) = &args.predictor {
        predictors.push(("GST", Some(p.clone())));
    }
    let mut rows = Vec::new();
    let mut longs = Vec::new();
    let mut header = String::from("| Figure |");
    for (name, model) in &predictors {
        for scenario in [
            Scenario::InDistribution,
            Scenario::Rushing,
            Scenario::SocialForce,
            Scenario::Groups,
        ] {
            let h = harness(scenario, args.steps, model);
            rows.push(measure(&h, seeds(args.episodes))?);
            header += &format!(" {}, {name} |", scenario.name());
        }
        let long = harness(Scenario::InDistribution, args.long_steps, model);
        longs.push((*name, measure(&long, seeds(args.long_episodes))?));
    }

    println!("{header}");
    println!("|---{}|", "|---".repeat(rows.len()));
    let both = |name: &str, f: &dyn Fn(&Summary) -> String| {
        let cells: Vec<String> = rows.iter().map(f).collect();
        println!("| {name} | {} |", cells.join(" | "));
    };
    both("Detector precision (people within 5 m, >= 3 beams)", &|s| {
        format!("{:.3}", s.detection.precision())
    });
    both("Detector recall", &|s| {
        format!("{:.3}", s.detection.recall())
    });
    both("Detector median centre error", &|s| {
        format!("{:.3} m", s.detection.median_error_m())
    });
    both("Tracker MOTA", &|s| format!("{:.3}", s.tracking.mota()));
    both("Tracker ID switches per 1000 person-steps", &|s| {
        format!(
            "{:.2} ({} in {})",
            1000.0 * s.tracking.id_switches as f64 / s.tracking.ground_truth.max(1) as f64,
            s.tracking.id_switches,
            s.tracking.ground_truth
        )
    });
    both("Tracker position RMSE", &|s| {
        format!("{:.3} m", s.tracking.rmse_m())
    });
    both("Tracker mean velocity error", &|s| {
        format!("{:.3} m/s", s.tracking.vel_error_mps())
    });
    both("Predictor ADE / FDE (1.25 s), true state", &|s| {
        format!(
            "{:.3} / {:.3} m",
            s.prediction_ground.ade_m(),
            s.prediction_ground.fde_m()
        )
    });
    both("Predictor ADE / FDE, tracks", &|s| {
        format!(
            "{:.3} / {:.3} m",
            s.prediction_perceived.ade_m(),
            s.prediction_perceived.fde_m()
        )
    });
    let cov = |c: &sonic_tests::Coverage| {
        (0..PRED_STEPS)
            .map(|k| format!("{:.3}", c.rate(k)))
            .collect::<Vec<_>>()
            .join(" / ")
    };
    both("DtACI coverage h=1..5, true state", &|s| {
        cov(&s.coverage_ground)
    });
    both(
        "DtACI coverage h=1..5, true state, threshold at scoring time",
        &|s| cov(&s.coverage_ground_at_score),
    );
    both("DtACI coverage h=1..5, tracks (vs own track)", &|s| {
        cov(&s.coverage_own)
    });
    both("DtACI coverage h=1..5, tracks (vs truth)", &|s| {
        cov(&s.coverage_truth)
    });
    println!();
    for (name, long_sum) in &longs {
        println!(
            "Long runs, {name} ({} x {} steps, in-distribution): DtACI coverage h=1..5, true state: {} ({} samples at h=5); at scoring time: {}; tracks vs own track: {}; tracks vs truth: {}",
            long_sum.episodes,
            args.long_steps,
            cov(&long_sum.coverage_ground),
            long_sum.coverage_ground.samples[PRED_STEPS - 1],
            cov(&long_sum.coverage_ground_at_score),
            cov(&long_sum.coverage_own),
            cov(&long_sum.coverage_truth)
        );
    }
    println!(
        "Episodes: {} x {} steps per scenario, seeds 1000.., LiDAR {} model.",
        args.episodes,
        args.steps,
        if args.legs { "two-leg" } else { "circle" }
    );

    std::fs::create_dir_all(&args.out_dir)
        .with_context(|| format!("creating {}", args.out_dir.display()))?;
    let path = args.out_dir.join("dtaci_one_person.png");
    plot(&longs[0].1.first_episode_samples, &path)?;
    println!("Plot: {}", path.display());
    Ok(())
}

/// Radius issued and error realised over time for the person with the most samples, horizons 1
/// and 5, one panel each.
fn plot(samples: &[RadiusSample], path: &std::path::Path) -> anyhow::Result<()> {
    register_font("sans-serif", FontStyle::Normal, FONT)
        .map_err(|_| anyhow::anyhow!("embedded DejaVu font did not parse"))?;
    let mut counts = std::collections::HashMap::new();
    for s in samples.iter().filter(|s| s.horizon == PRED_STEPS) {
        *counts.entry(s.id).or_insert(0usize) += 1;
    }
    let id = counts
        .iter()
        .max_by_key(|&(id, n)| (*n, std::cmp::Reverse(*id)))
        .map(|(id, _)| *id)
        .context("no DtACI samples to plot")?;
    let root = BitMapBackend::new(path, (1000, 700)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((2, 1));
    for (panel, horizon) in panels.iter().zip([1, PRED_STEPS]) {
        let pts: Vec<&RadiusSample> = samples
            .iter()
            .filter(|s| s.id == id && s.horizon == horizon)
            .collect();
        let t0 = pts.iter().map(|s| s.step).min().unwrap_or(0);
        let t1 = pts.iter().map(|s| s.step).max().unwrap_or(1).max(t0 + 1);
        let y_max = pts
            .iter()
            .map(|s| s.radius_m.max(s.error_m))
            .fold(0.1, f64::max)
            * 1.1;
        let time = |s: &RadiusSample| s.step as f64 * 0.25;
        let mut chart = ChartBuilder::on(panel)
            .caption(
                format!(
                    "person {id}, horizon {horizon} ({:.2} s ahead)",
                    horizon as f64 * 0.25
                ),
                ("sans-serif", 20),
            )
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(50)
            .build_cartesian_2d(t0 as f64 * 0.25..t1 as f64 * 0.25, 0.0..y_max)?;
        chart
            .configure_mesh()
            .x_desc("time of prediction (s)")
            .y_desc("metres")
            .label_style(("sans-serif", 14))
            .draw()?;
        chart
            .draw_series(LineSeries::new(
                pts.iter().map(|s| (time(s), s.radius_m)),
                BLUE.stroke_width(2),
            ))?
            .label("DtACI radius (estimated error)")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLUE));
        chart
            .draw_series(pts.iter().map(|s| {
                Circle::new(
                    (time(s), s.error_m),
                    3,
                    if s.error_m <= s.radius_m {
                        GREEN.filled()
                    } else {
                        RED.filled()
                    },
                )
            }))?
            .label("actual CV error (green: covered, red: not)")
            .legend(|(x, y)| Circle::new((x + 10, y), 3, RED.filled()));
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()?;
    }
    root.present()?;
    Ok(())
}
