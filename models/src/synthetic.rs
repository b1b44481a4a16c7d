//! Hand-made scans for unit tests, benchmarks and the allocation test: exact ray casting against
//! circles and wall segments, with optional Gaussian-like range noise and dropouts. The simulator's
//! LiDAR (`sonic_sim::lidar`) is the realistic model; this one exists so that the stages can be
//! tested without depending on the simulator (which depends on this crate).

use std::f64::consts::TAU;

use nalgebra::Vector2;
use rand::Rng;

use crate::scan::{MAX_SCAN_POINTS, Scan, ScanPoint};

/// A scene in the laser frame: circles (people, legs) and wall segments.
#[derive(Clone, Copy, Debug, Default)]
pub struct Scene<'a> {
    /// Circles as (centre, radius).
    pub circles: &'a [(Vector2<f64>, f64)],
    /// Wall segments as (end a, end b).
    pub walls: &'a [(Vector2<f64>, Vector2<f64>)],
}

/// Noise of a synthetic scan.
#[derive(Clone, Copy, Debug, Default)]
pub struct Noise {
    /// Range noise standard deviation (approximated by the sum of four uniforms).
    pub sigma_m: f64,
    /// Probability that a beam returns nothing.
    pub dropout_prob: f64,
}

/// Casts `beams` evenly spaced beams (at most [`MAX_SCAN_POINTS`]) from the laser origin into
/// `scene` and writes the scan into `out`; beams that hit nothing within `range_max_m` read 0.
pub fn cast(
    scene: &Scene<'_>,
    beams: usize,
    range_max_m: f64,
    noise: Noise,
    rng: &mut impl Rng,
    stamp_s: f64,
    out: &mut Scan,
) {
    out.stamp_s = stamp_s;
    out.points.clear();
    for i in 0..beams.min(MAX_SCAN_POINTS) {
        let angle = i as f64 * TAU / beams as f64;
        let dir = Vector2::new(angle.cos(), angle.sin());
        let mut best = f64::INFINITY;
        for &(c, r) in scene.circles {
            // |t dir - c|^2 = r^2 -> t^2 - 2 t (dir.c) + |c|^2 - r^2 = 0, nearest positive root.
            let b = dir.dot(&c);
            let disc = b * b - (c.norm_squared() - r * r);
            if disc >= 0.0 {
                let t = b - disc.sqrt();
                if t > 0.0 {
                    best = best.min(t);
                }
            }
        }
        for &(a, b) in scene.walls {
            let e = b - a;
            let denom = dir.x * e.y - dir.y * e.x;
            if denom.abs() > 1e-12 {
                let t = (a.x * e.y - a.y * e.x) / denom;
                let u = (a.x * dir.y - a.y * dir.x) / denom;
                if t > 0.0 && (0.0..=1.0).contains(&u) {
                    best = best.min(t);
                }
            }
        }
        let mut range = 0.0;
        if best <= range_max_m && rng.random::<f64>() >= noise.dropout_prob {
            // Sum of four U(-0.5, 0.5) has variance 1/3: scale to sigma.
            let z: f64 = (0..4).map(|_| rng.random::<f64>() - 0.5).sum::<f64>() * 3f64.sqrt();
            range = (best + noise.sigma_m * z).max(0.0);
        }
        let _ = out.points.push(ScanPoint {
            angle_rad: angle as f32,
            range_m: range as f32,
            quality: if range > 0.0 { 47 } else { 0 },
        });
    }
}

/// People walking straight lines at constant speed inside a square, bouncing off its sides: the
/// synthetic crowd of the benchmarks and the allocation test.
#[derive(Clone, Debug)]
pub struct Walkers {
    /// Centre, velocity and radius of each walker (laser at the origin).
    pub people: heapless::Vec<(Vector2<f64>, Vector2<f64>, f64), 64>,
    half_m: f64,
}

impl Walkers {
    /// `n` (at most 64) walkers in the square [-half_m, half_m]^2, placed on a ring around the
    /// origin so that they start apart, with speeds up to 1.5 m/s.
    pub fn new(n: usize, half_m: f64, rng: &mut impl Rng) -> Self {
        let mut people = heapless::Vec::new();
        for i in 0..n.min(64) {
            let a = i as f64 * TAU / n as f64;
            let ring = 1.5 + (i % 3) as f64 * 1.2;
            let pos = Vector2::new(a.cos(), a.sin()) * ring.min(half_m);
            let h = rng.random::<f64>() * TAU;
            let vel = Vector2::new(h.cos(), h.sin()) * (0.5 + rng.random::<f64>());
            let _ = people.push((pos, vel, 0.3 + 0.2 * rng.random::<f64>()));
        }
        Self { people, half_m }
    }

    /// Moves everybody by `dt_s`, reflecting at the square's sides.
    pub fn advance(&mut self, dt_s: f64) {
        for (p, v, _) in self.people.iter_mut() {
            *p += *v * dt_s;
            for k in 0..2 {
                if p[k].abs() > self.half_m {
                    p[k] = p[k].signum() * self.half_m;
                    v[k] = -v[k];
                }
            }
        }
    }

    /// Writes the circles of the walkers into `out` (for [`Scene::circles`]).
    pub fn circles(&self, out: &mut heapless::Vec<(Vector2<f64>, f64), 64>) {
        out.clear();
        for &(p, _, r) in &self.people {
            let _ = out.push((p, r));
        }
    }

    /// Every walker as a measured, reported track with its index as id (ground-truth tracks).
    pub fn tracks(&self, out: &mut crate::track::TrackSet) {
        out.tracks.clear();
        for (i, &(pos, vel, radius_m)) in self.people.iter().enumerate() {
            let _ = out.tracks.push(crate::track::Track {
                id: i as u64,
                pos,
                vel,
                radius_m,
                observed: true,
                reported: true,
            });
        }
    }
}
