//! Best-case tick times of DtACI and of the whole chain, as the minimum over repeated batches of
//! 400 ticks. On a shared machine criterion's mean includes the time the thread waits for a core;
//! the minimum batch is the figure to compare with the goals (DtACI < 5 us, chain < 100 us).
//!
//! `cargo bench -p sonic-models --bench min_tick`

mod common;

use std::hint::black_box;
use std::time::Instant;

use common::TICKS;
use sonic_models::dtaci::{DtAci, DtAciConfig, RadiusSet};
use sonic_models::frames::Pose2;
use sonic_models::observation::RobotState;
use sonic_models::pipeline::{Perception, PerceptionConfig, PerceptionInput, PerceptionOutput};

/// Smallest time per tick over `batches` runs of `run` (which does `TICKS` ticks).
fn min_per_tick(batches: usize, mut run: impl FnMut()) -> f64 {
    (0..batches)
        .map(|_| {
            let t = Instant::now();
            run();
            t.elapsed().as_secs_f64() / TICKS as f64
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    // DtACI: 20 people measured every tick, all 5 horizons scored.
    // Also with the population prior and the issued thresholds scored, and calibrated.
    let frames = common::prediction_frames(&mut common::walkers());
    let variants = [
        ("", DtAciConfig::default()),
        (
            ", population prior and issued thresholds",
            DtAciConfig {
                population_prior: true,
                score_issued: true,
                ..DtAciConfig::default()
            },
        ),
        (
            ", calibrated (quantile loss, population prior, calibration rate 0.01)",
            DtAciConfig {
                quantile_loss: true,
                population_prior: true,
                calibration_rate: 0.01,
                ..DtAciConfig::default()
            },
        ),
    ];
    for (name, config) in variants {
        let mut dtaci = DtAci::new(&config).expect("the config is valid");
        let mut radii = RadiusSet::default();
        let dtaci_s = min_per_tick(200, || {
            for f in &frames {
                dtaci.step(black_box(f), &mut radii);
            }
        });
        println!(
            "dtaci_20_people_5_horizons{name}: {:.2} us per tick (min of 200 batches)",
            dtaci_s * 1e6
        );
    }

    // The chain on 20 walkers and a 360-point scan, restarted at each batch.
    let scans = common::scans();
    let mut chain = Perception::new(&PerceptionConfig::default()).expect("default config is valid");
    let mut out = PerceptionOutput::default();
    let chain_s = min_per_tick(30, || {
        chain.reset(0);
        for scan in &scans {
            let input = PerceptionInput {
                scan,
                laser_pose: Pose2::default(),
                robot: RobotState::default(),
            };
            chain.step(black_box(&input), &mut out).unwrap();
        }
    });
    println!(
        "chain_detect_track_predict_dtaci_observation: {:.2} us per tick (min of 30 batches)",
        chain_s * 1e6
    );
}
