//! Best-case tick times of DtACI and of the whole chain, as the minimum over repeated batches of
//! 400 ticks. On a shared machine criterion's mean includes the time the thread waits for a core;
//! the minimum batch is the figure to compare with the goals (DtACI < 5 us, chain < 100 us).
//!
//! `cargo bench -p sonic-models --bench min_tick`

use std::hint::black_box;
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sonic_models::Scan;
use sonic_models::dtaci::{DtAci, DtAciConfig, RadiusSet};
use sonic_models::frames::Pose2;
use sonic_models::observation::RobotState;
use sonic_models::pipeline::{Perception, PerceptionConfig, PerceptionInput, PerceptionOutput};
use sonic_models::predict::{PersonPrediction, PredictionSet};
use sonic_models::synthetic::{Noise, Scene, Walkers, cast};

const TICKS: usize = 400;
const DT_S: f64 = 0.25;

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
    let mut walkers = Walkers::new(20, 5.0, &mut ChaCha8Rng::seed_from_u64(1));
    let frames: Vec<PredictionSet> = (0..TICKS)
        .map(|_| {
            walkers.advance(DT_S);
            let mut s = PredictionSet::default();
            for (i, &(p, v, r)) in walkers.people.iter().enumerate() {
                let future = core::array::from_fn(|k| p + v * (DT_S * (k + 1) as f64));
                let pp = PersonPrediction {
                    id: i as u64,
                    pos: p,
                    radius_m: r,
                    observed: true,
                    reported: true,
                    future,
                };
                let _ = s.people.push(pp);
            }
            s
        })
        .collect();
    let mut dtaci = DtAci::new(&DtAciConfig::default()).expect("default config is valid");
    let mut radii = RadiusSet::default();
    let dtaci_s = min_per_tick(200, || {
        for f in &frames {
            dtaci.step(black_box(f), &mut radii);
        }
    });
    println!(
        "dtaci_20_people_5_horizons: {:.2} us per tick (min of 200 batches)",
        dtaci_s * 1e6
    );

    // The chain on 20 walkers and a 360-point scan, restarted at each batch.
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut walkers = Walkers::new(20, 5.0, &mut rng);
    let mut circles = heapless::Vec::new();
    let noise = Noise {
        sigma_m: 0.03,
        dropout_prob: 0.01,
    };
    let scans: Vec<Scan> = (0..TICKS)
        .map(|k| {
            walkers.advance(DT_S);
            walkers.circles(&mut circles);
            let mut s = Scan::default();
            cast(
                &Scene {
                    circles: &circles,
                    walls: &[],
                },
                360,
                12.0,
                noise,
                &mut rng,
                k as f64 * DT_S,
                &mut s,
            );
            s
        })
        .collect();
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
            chain.step(black_box(&input), &mut out);
        }
    });
    println!(
        "chain_detect_track_predict_dtaci_observation: {:.2} us per tick (min of 30 batches)",
        chain_s * 1e6
    );
}
