//! Cost of one simulated RPLIDAR A1 revolution (360 beams) among 20 people, for both person models.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sonic_models::Scan;
use sonic_sim::lidar::{LaserPose, Lidar, LidarConfig, PersonShape};

/// Twenty people spread over the 12 m x 12 m arena, walking, with the CrowdNav radii.
fn crowd(rng: &mut ChaCha8Rng) -> Vec<PersonShape> {
    (0..20)
        .map(|_| PersonShape {
            pos: Vector2::new(rng.random_range(-6.0..6.0), rng.random_range(-6.0..6.0)),
            vel: Vector2::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)),
            radius_m: rng.random_range(0.3..0.5),
            walked_m: rng.random_range(0.0..10.0),
        })
        .collect()
}

fn bench_scan(c: &mut Criterion) {
    let mut setup_rng = ChaCha8Rng::seed_from_u64(1);
    let people = crowd(&mut setup_rng);
    let pose = LaserPose {
        pos: Vector2::new(0.3, -0.2),
        yaw_rad: 0.4,
    };
    for (name, legs) in [
        ("scan_360_beams_20_people_circles", false),
        ("scan_360_beams_20_people_legs", true),
    ] {
        let lidar = match Lidar::new(&LidarConfig {
            legs,
            ..LidarConfig::default()
        }) {
            Ok(lidar) => lidar,
            Err(err) => panic!("default LiDAR config rejected: {err}"),
        };
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut out = Scan::default();
        c.bench_function(name, |b| {
            b.iter(|| {
                lidar.scan(
                    black_box(&pose),
                    black_box(&people),
                    &mut rng,
                    0.0,
                    &mut out,
                );
                black_box(&out);
            })
        });
    }
}

criterion_group!(benches, bench_scan);
criterion_main!(benches);
