//! The inputs both benchmarks time the stages on: 20 walkers, seen by a 360-beam laser with A1-like
//! noise, and their constant-velocity predictions.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sonic_models::Scan;
use sonic_models::predict::{PersonPrediction, PredictionSet};
use sonic_models::synthetic::{Noise, Scene, Walkers, cast};

/// People in every scene.
pub const PEOPLE: usize = 20;
/// Ticks in a recording (100 s).
pub const TICKS: usize = 400;
/// Seconds between ticks (the policy's dt).
pub const DT_S: f64 = 0.25;

/// `TICKS` scans of `PEOPLE` walkers.
pub fn scans() -> Vec<Scan> {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut walkers = Walkers::new(PEOPLE, 5.0, &mut rng);
    let mut circles = heapless::Vec::new();
    let noise = Noise {
        sigma_m: 0.03,
        dropout_prob: 0.01,
    };
    (0..TICKS)
        .map(|k| {
            walkers.advance(DT_S);
            walkers.circles(&mut circles);
            let mut scan = Scan::default();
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
                &mut scan,
            );
            scan
        })
        .collect()
}

/// The walkers whose predictions DtACI is timed on.
pub fn walkers() -> Walkers {
    Walkers::new(PEOPLE, 5.0, &mut ChaCha8Rng::seed_from_u64(1))
}

/// Fills `set` with every walker, measured now, and its constant-velocity future at each horizon.
pub fn predict(walkers: &Walkers, set: &mut PredictionSet) {
    set.people.clear();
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
        let _ = set.people.push(pp);
    }
}

/// `TICKS` ticks of predictions, advancing `walkers` by one tick before each.
pub fn prediction_frames(walkers: &mut Walkers) -> Vec<PredictionSet> {
    (0..TICKS)
        .map(|_| {
            walkers.advance(DT_S);
            let mut s = PredictionSet::default();
            predict(walkers, &mut s);
            s
        })
        .collect()
}
