//! Multi-person tracking: SORT on positions (stage 2; the paper's "Tracker"; reference: sort_max_hit_streak.py).
//!
//! Each track is a constant-velocity Kalman filter on (x, y, vx, vy) in the world frame. Per step:
//! every track is predicted to the detections' stamp; detections are associated to the predicted
//! positions by minimum total distance (Hungarian method, [`crate::hungarian`]) and pairs farther
//! apart than `gate_m` are rejected; matched tracks are corrected, unmatched ones coast on their
//! prediction, unmatched detections start new tracks.
//!
//! Differences from the reference tracker (sort_max_hit_streak.py), on purpose:
//! * the state is the position and velocity, not a 1.2 m box: IoU of fixed boxes is a distance in
//!   disguise, and the gate is now stated in metres;
//! * the valid-detection ratio counts each frame once (detections / frames since birth), so the
//!   paper's "> 0.9" filter works; in the reference both the predict and the update call count,
//!   the ratio is at most 0.5 and the filter is dead code;
//! * the output test is the reference's: a track is reported while it has coasted fewer than
//!   `max_age` frames and it is either confirmed (its best hit streak reached `min_hits`) or
//!   reliably detected (ratio > 0.9). With the ratio fixed, a track detected in every frame is
//!   reported from its first frame, and one that keeps missing (clutter, a flickering reflection)
//!   stays hidden until it has a streak of `min_hits`. The reference's start-up clause "or fewer
//!   than min_hits frames since the node started" is left out: it reports every track of the first
//!   frames whatever its history. (Measured alternative: requiring both confirmation and the ratio
//!   hides most real people after their first occlusion; notes/models.md gives the MOTA of each.)
//! * identities are never recycled (a 64-bit counter), so downstream state (DtACI) can never be
//!   inherited by another person (the reference predictor keys its state by recycled ids).
//!
//! Capacity: [`MAX_TRACKS`] live tracks. When full, unmatched detections start no new track until
//! a track dies; existing tracks are never evicted. Nothing is allocated after construction.

use nalgebra::{Matrix2, Matrix2x4, Matrix4, Vector2, Vector4};
use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, check_range};
use crate::detect::DetectionSet;
use crate::error::Error;
use crate::hungarian::{Hungarian, MAX_ASSIGN, UNASSIGNED};

/// Most live tracks.
pub const MAX_TRACKS: usize = 64;

// The solver's rows are tracks and its columns detections.
const _: () = assert!(MAX_TRACKS <= MAX_ASSIGN && crate::detect::MAX_DETECTIONS <= MAX_ASSIGN);

/// Settings of the [`Tracker`].
///
/// `max_age` and `min_hits` are the reference's (8 and 4). The noise figures follow the
/// paper's recipe (large position process noise to absorb detection jitter, large initial velocity
/// covariance since a new track's velocity is unknown), scaled to SI units for a position-only
/// state; the reference's R = 10, Q = diag(2, 1), P0 = 10 diag(1, 1000) are in its box-state units.
/// The velocity process noise was chosen in closed loop (docs/perception.md): 5 (m/s)^2/s with R std
/// 0.05 m lets a velocity follow a turn within a scan or two, and raises the stack's SR by 5-9
/// points on three test seeds against the smoother 0.2 with R 0.1 m, which had the better MOTA
/// (0.875 against 0.791) and half the ID switches.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackerConfig {
    /// A track is deleted after more than this many frames without a detection.
    pub max_age: u32,
    /// A track is confirmed once it has been detected in this many consecutive frames.
    pub min_hits: u32,
    /// A track without `min_hits` detections in a row is reported only while detections / frames
    /// since birth is above this (the paper's 0.9).
    pub min_detection_ratio: f64,
    /// Largest distance between a predicted track and a detection that may be associated.
    pub gate_m: f64,
    /// Measurement noise standard deviation of a detection, per axis.
    pub measurement_std_m: f64,
    /// Position process noise density: variance added per second, per axis, in m^2/s.
    pub position_noise_m2ps: f64,
    /// Velocity process noise density: variance added per second, per axis, in (m/s)^2/s.
    pub velocity_noise_m2ps3: f64,
    /// Initial position standard deviation of a new track, per axis.
    pub initial_position_std_m: f64,
    /// Initial velocity standard deviation of a new track, per axis.
    pub initial_velocity_std_mps: f64,
    /// Longest prediction step; a longer gap between two inputs is treated as this long, so a
    /// stalled input cannot fling tracks away.
    pub max_dt_s: f64,
    /// Radius reported for every tracked person (a laser track has no size); 0.3 m is CrowdNav's
    /// nominal human radius, the one the reference's danger test uses.
    pub person_radius_m: f64,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        Self {
            max_age: 8,
            min_hits: 4,
            min_detection_ratio: 0.9,
            gate_m: 1.0,
            measurement_std_m: 0.05,
            position_noise_m2ps: 0.1,
            velocity_noise_m2ps3: 5.0,
            initial_position_std_m: 0.1,
            initial_velocity_std_mps: 2.0,
            max_dt_s: 1.0,
            person_radius_m: 0.3,
        }
    }
}

impl TrackerConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        check_range("tracker.max_age", f64::from(self.max_age), 1.0, 1000.0)?;
        check_range("tracker.min_hits", f64::from(self.min_hits), 1.0, 1000.0)?;
        check_range(
            "tracker.min_detection_ratio",
            self.min_detection_ratio,
            0.0,
            1.0,
        )?;
        if self.min_detection_ratio >= 1.0 {
            return Err(ConfigError::range(
                "tracker.min_detection_ratio",
                self.min_detection_ratio,
                "a number in [0, 1)",
            ));
        }
        check_range("tracker.gate_m", self.gate_m, 1e-3, 100.0)?;
        check_range(
            "tracker.measurement_std_m",
            self.measurement_std_m,
            1e-4,
            10.0,
        )?;
        check_range(
            "tracker.position_noise_m2ps",
            self.position_noise_m2ps,
            0.0,
            100.0,
        )?;
        check_range(
            "tracker.velocity_noise_m2ps3",
            self.velocity_noise_m2ps3,
            0.0,
            100.0,
        )?;
        check_range(
            "tracker.initial_position_std_m",
            self.initial_position_std_m,
            1e-4,
            10.0,
        )?;
        check_range(
            "tracker.initial_velocity_std_mps",
            self.initial_velocity_std_mps,
            1e-4,
            100.0,
        )?;
        check_range("tracker.max_dt_s", self.max_dt_s, 1e-3, 60.0)?;
        check_range("tracker.person_radius_m", self.person_radius_m, 0.0, 2.0)?;
        Ok(())
    }
}

/// One track as the tracker reports it (world frame).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Track {
    /// Identity, unique for the tracker's lifetime (never recycled). In ground-truth mode, the
    /// simulator's person id.
    pub id: u64,
    /// Estimated position (the prediction while coasting).
    pub pos: Vector2<f64>,
    /// Estimated velocity.
    pub vel: Vector2<f64>,
    /// Radius used for this person by the cost (the config's nominal radius for laser tracks).
    pub radius_m: f64,
    /// Whether a detection was associated in this step (false while coasting).
    pub observed: bool,
    /// Whether the track passes the output test (confirmed and ratio above threshold); only
    /// reported tracks reach the policy's observation.
    pub reported: bool,
}

/// All live tracks after one step.
#[derive(Clone, Debug, Default)]
pub struct TrackSet {
    /// Stamp of the detections of this step.
    pub stamp_s: f64,
    /// The live tracks, in order of birth.
    pub tracks: heapless::Vec<Track, MAX_TRACKS>,
    /// Whether the states are exact (the simulator's own), not a tracker's estimates.
    pub exact: bool,
}

/// One constant-velocity Kalman filter and its SORT bookkeeping.
#[derive(Clone, Copy, Debug)]
struct Filter {
    id: u64,
    x: Vector4<f64>,
    p: Matrix4<f64>,
    hits: u32,
    frames: u32,
    hit_streak: u32,
    max_hit_streak: u32,
    time_since_update: u32,
}

/// The SORT tracker (see the module documentation).
#[derive(Clone, Debug)]
pub struct Tracker {
    config: TrackerConfig,
    filters: heapless::Vec<Filter, MAX_TRACKS>,
    solver: Hungarian,
    assignment: [usize; MAX_ASSIGN],
    /// Detections already used by a track this step.
    detection_used: [bool; MAX_ASSIGN],
    next_id: u64,
    last_stamp_s: Option<f64>,
    r: Matrix2<f64>,
    p0: Matrix4<f64>,
}

impl Tracker {
    /// Validates `config`; the first track will get id 1.
    pub fn new(config: &TrackerConfig) -> Result<Self, Error> {
        config.validate()?;
        let pos_var = config.initial_position_std_m.powi(2);
        let vel_var = config.initial_velocity_std_mps.powi(2);
        Ok(Self {
            config: *config,
            filters: heapless::Vec::new(),
            solver: Hungarian::new(),
            assignment: [UNASSIGNED; MAX_ASSIGN],
            detection_used: [false; MAX_ASSIGN],
            next_id: 1,
            last_stamp_s: None,
            r: Matrix2::identity() * config.measurement_std_m.powi(2),
            p0: Matrix4::from_diagonal(&Vector4::new(pos_var, pos_var, vel_var, vel_var)),
        })
    }

    /// Forgets every track (new episode). Identities keep counting up.
    pub fn reset(&mut self) {
        self.filters.clear();
        self.last_stamp_s = None;
    }

    /// Tracks the world-frame `detections` (transform the detector's laser-frame output with
    /// [`DetectionSet::transform`] first) and writes every live track into `out`.
    pub fn step(&mut self, detections: &DetectionSet, out: &mut TrackSet) {
        let cfg = self.config;
        let stamp = detections.stamp_s;
        // A repeated or backwards stamp predicts nothing; a long gap is clamped (see max_dt_s).
        let dt = match self.last_stamp_s {
            Some(last) if stamp.is_finite() => (stamp - last).clamp(0.0, cfg.max_dt_s),
            _ => 0.0,
        };
        if stamp.is_finite() {
            self.last_stamp_s = Some(stamp);
        }
        // Predict: x <- F x, P <- F P F^T + Q, with Q = dt diag(q_p, q_p, q_v, q_v).
        let f = Matrix4::new(
            1.0, 0.0, dt, 0.0, 0.0, 1.0, 0.0, dt, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        );
        let q = Matrix4::from_diagonal(&Vector4::new(
            cfg.position_noise_m2ps * dt,
            cfg.position_noise_m2ps * dt,
            cfg.velocity_noise_m2ps3 * dt,
            cfg.velocity_noise_m2ps3 * dt,
        ));
        for t in self.filters.iter_mut() {
            t.x = f * t.x;
            t.p = f * t.p * f.transpose() + q;
        }
        // Associate: rows = tracks, columns = detections, cost = distance; pairs beyond the gate
        // get a large cost so that they are chosen only when nothing else is left, then rejected.
        let dets = &detections.detections;
        let n_tracks = self.filters.len();
        let n_dets = dets.len();
        let infeasible = cfg.gate_m * 1e3;
        for (i, t) in self.filters.iter().enumerate() {
            for (j, d) in dets.iter().enumerate() {
                let dist = (Vector2::new(t.x.x, t.x.y) - d.pos).norm();
                let cost = if dist.is_finite() && dist <= cfg.gate_m {
                    dist
                } else {
                    infeasible
                };
                self.solver.set(i, j, cost);
            }
        }
        self.solver.solve(n_tracks, n_dets, &mut self.assignment);
        self.detection_used[..n_dets].fill(false);
        let h = Matrix2x4::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0);
        for (i, t) in self.filters.iter_mut().enumerate() {
            t.frames = t.frames.saturating_add(1);
            let j = self.assignment[i];
            let matched = j != UNASSIGNED && {
                let z = dets[j].pos;
                let dist = (Vector2::new(t.x.x, t.x.y) - z).norm();
                dist.is_finite() && dist <= cfg.gate_m
            };
            if matched {
                self.detection_used[j] = true;
                // Update: K = P H^T (H P H^T + R)^-1, x <- x + K (z - H x), P <- (I - K H) P.
                let z = dets[j].pos;
                let s = h * t.p * h.transpose() + self.r;
                if let Some(s_inv) = s.try_inverse() {
                    let k = t.p * h.transpose() * s_inv;
                    t.x += k * (z - h * t.x);
                    t.p = (Matrix4::identity() - k * h) * t.p;
                    // Keep P symmetric against rounding.
                    t.p = (t.p + t.p.transpose()) * 0.5;
                }
                t.hits = t.hits.saturating_add(1);
                t.hit_streak = t.hit_streak.saturating_add(1);
                t.max_hit_streak = t.max_hit_streak.max(t.hit_streak);
                t.time_since_update = 0;
            } else {
                t.hit_streak = 0;
                t.time_since_update = t.time_since_update.saturating_add(1);
            }
        }
        // Delete tracks that coasted too long (as the reference: time_since_update > max_age).
        self.filters.retain(|t| t.time_since_update <= cfg.max_age);
        // Birth: every unused, finite detection starts a track while there is room.
        for (j, d) in dets.iter().enumerate() {
            if self.detection_used[j] || !(d.pos.x.is_finite() && d.pos.y.is_finite()) {
                continue;
            }
            let filter = Filter {
                id: self.next_id,
                x: Vector4::new(d.pos.x, d.pos.y, 0.0, 0.0),
                p: self.p0,
                hits: 1,
                frames: 1,
                hit_streak: 1,
                max_hit_streak: 1,
                time_since_update: 0,
            };
            if self.filters.push(filter).is_ok() {
                self.next_id += 1;
            }
        }
        out.stamp_s = stamp;
        out.exact = false;
        out.tracks.clear();
        for t in &self.filters {
            // Detections / frames since birth, each frame counted once (the reference's, fixed).
            let ratio = f64::from(t.hits) / f64::from(t.frames.max(1));
            // The reference's test with the ratio fixed: coasting less than max_age, and either
            // confirmed (best streak >= min_hits) or reliably detected (ratio above threshold).
            let reported = t.time_since_update < cfg.max_age
                && (t.max_hit_streak >= cfg.min_hits || ratio > cfg.min_detection_ratio);
            let _ = out.tracks.push(Track {
                id: t.id,
                pos: Vector2::new(t.x.x, t.x.y),
                vel: Vector2::new(t.x.z, t.x.w),
                radius_m: cfg.person_radius_m,
                observed: t.time_since_update == 0,
                reported,
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detect::Detection;

    fn dets(stamp_s: f64, pts: &[(f64, f64)]) -> DetectionSet {
        let mut d = DetectionSet {
            stamp_s,
            ..Default::default()
        };
        for &(x, y) in pts {
            d.detections
                .push(Detection {
                    pos: Vector2::new(x, y),
                    confidence: 1.0,
                })
                .unwrap();
        }
        d
    }

    #[test]
    fn straight_walkers_get_stable_ids_and_velocities() {
        let mut tracker = Tracker::new(&TrackerConfig::default()).unwrap();
        let mut out = TrackSet::default();
        for k in 0..40 {
            let t = k as f64 * 0.25;
            tracker.step(
                &dets(t, &[(t * 1.0, 0.0), (5.0, t * -0.5), (-3.0, 2.0)]),
                &mut out,
            );
        }
        assert_eq!(out.tracks.len(), 3);
        let ids: Vec<u64> = out.tracks.iter().map(|t| t.id).collect();
        assert_eq!(ids, vec![1, 2, 3]);
        assert!(out.tracks.iter().all(|t| t.reported && t.observed));
        assert!(
            (out.tracks[0].vel - Vector2::new(1.0, 0.0)).norm() < 0.05,
            "{:?}",
            out.tracks[0].vel
        );
        assert!((out.tracks[1].vel - Vector2::new(0.0, -0.5)).norm() < 0.05);
        assert!(out.tracks[2].vel.norm() < 0.05);
    }

    #[test]
    fn a_track_with_misses_needs_min_hits_in_a_row() {
        let mut tracker = Tracker::new(&TrackerConfig::default()).unwrap();
        let mut out = TrackSet::default();
        // Detected at frame 0 (ratio 1: reported), missed at frame 1 (ratio 0.5: hidden), then
        // detected again: hidden until the streak reaches min_hits = 4 at frame 5.
        let seen = [true, false, true, true, true, true];
        let expect = [true, false, false, false, false, true];
        for (k, (&s, &e)) in seen.iter().zip(&expect).enumerate() {
            let pts: &[(f64, f64)] = if s { &[(1.0, 1.0)] } else { &[] };
            tracker.step(&dets(k as f64 * 0.25, pts), &mut out);
            assert_eq!(out.tracks[0].reported, e, "frame {k}");
        }
    }

    #[test]
    fn coasts_through_misses_then_dies_and_ids_are_not_recycled() {
        let cfg = TrackerConfig::default();
        let mut tracker = Tracker::new(&cfg).unwrap();
        let mut out = TrackSet::default();
        let mut k = 0;
        let mut step = |tracker: &mut Tracker, pts: &[(f64, f64)], out: &mut TrackSet| {
            tracker.step(&dets(k as f64 * 0.25, pts), out);
            k += 1;
        };
        for i in 0..40 {
            step(&mut tracker, &[(i as f64 * 0.25, 0.0)], &mut out);
        }
        // One miss: still reported (ratio 40/41 > 0.9), coasting on the prediction.
        step(&mut tracker, &[], &mut out);
        let t = out.tracks[0];
        assert!(t.reported && !t.observed);
        assert!((t.pos.x - 10.0).abs() < 0.1, "coasted to {}", t.pos.x);
        // Back on the predicted path: same id.
        step(&mut tracker, &[(10.25, 0.0)], &mut out);
        assert_eq!(out.tracks[0].id, 1);
        assert!(out.tracks[0].observed);
        for _ in 0..=cfg.max_age {
            step(&mut tracker, &[], &mut out);
        }
        assert!(out.tracks.is_empty(), "deleted after max_age misses");
        step(&mut tracker, &[(0.0, 0.0)], &mut out);
        assert_eq!(out.tracks[0].id, 2, "ids are never recycled");
    }

    #[test]
    fn flickering_detection_is_never_reported() {
        let mut tracker = Tracker::new(&TrackerConfig::default()).unwrap();
        let mut out = TrackSet::default();
        for k in 0..40 {
            // A steady person, and a clutter point present 3 frames out of 4.
            let mut pts = vec![(0.0, 0.0)];
            if k % 4 != 3 {
                pts.push((3.0, 3.0));
            }
            tracker.step(&dets(k as f64 * 0.25, &pts), &mut out);
        }
        let clutter = out
            .tracks
            .iter()
            .find(|t| (t.pos - Vector2::new(3.0, 3.0)).norm() < 0.5)
            .unwrap();
        assert!(!clutter.reported, "ratio 0.75 must fail the 0.9 filter");
        assert!(out.tracks.iter().any(|t| t.pos.norm() < 0.5 && t.reported));
    }

    #[test]
    fn gate_rejects_far_detections() {
        let mut tracker = Tracker::new(&TrackerConfig::default()).unwrap();
        let mut out = TrackSet::default();
        tracker.step(&dets(0.0, &[(0.0, 0.0)]), &mut out);
        tracker.step(&dets(0.25, &[(3.0, 0.0)]), &mut out);
        assert_eq!(out.tracks.len(), 2, "a jump of 3 m starts a new track");
        assert!(!out.tracks[0].observed);
    }

    #[test]
    fn capacity_is_respected() {
        let mut tracker = Tracker::new(&TrackerConfig::default()).unwrap();
        let mut out = TrackSet::default();
        let pts: Vec<(f64, f64)> = (0..64).map(|i| (i as f64 * 2.0, 0.0)).collect();
        tracker.step(&dets(0.0, &pts), &mut out);
        tracker.step(
            &dets(
                0.25,
                &pts.iter().map(|&(x, y)| (x, y + 50.0)).collect::<Vec<_>>(),
            ),
            &mut out,
        );
        assert_eq!(
            out.tracks.len(),
            MAX_TRACKS,
            "full: no new tracks, old ones coast"
        );
    }

    #[test]
    fn bad_config_names_the_field() {
        let cfg = TrackerConfig {
            gate_m: -1.0,
            ..Default::default()
        };
        let err = Tracker::new(&cfg).unwrap_err();
        assert!(err.to_string().contains("tracker.gate_m"), "{err}");
    }
}

#[cfg(test)]
mod properties {
    use proptest::prelude::*;

    use super::*;
    use crate::detect::Detection;

    proptest! {
        /// Whatever the detections (clutter, NaN, repeated or backwards stamps): states stay
        /// finite, capacity holds, and an id once gone never comes back.
        #[test]
        fn ids_never_recycled_and_states_finite(frames in prop::collection::vec((prop::collection::vec((-10.0f64..10.0, -10.0f64..10.0), 0..30), -0.5f64..1.0, any::<bool>()), 1..60)) {
            let mut tracker = Tracker::new(&TrackerConfig::default()).unwrap();
            let mut out = TrackSet::default();
            let mut stamp = 0.0;
            let mut gone = std::collections::HashSet::new();
            let mut alive = std::collections::HashSet::new();
            for (pts, dt, poison) in frames {
                stamp += dt;
                let mut d = DetectionSet { stamp_s: stamp, ..Default::default() };
                for (x, y) in pts {
                    d.detections.push(Detection { pos: Vector2::new(x, y), confidence: 1.0 }).unwrap();
                }
                if poison {
                    d.detections.push(Detection { pos: Vector2::new(f64::NAN, 0.0), confidence: 1.0 }).unwrap();
                }
                tracker.step(&d, &mut out);
                prop_assert!(out.tracks.len() <= MAX_TRACKS);
                let now: std::collections::HashSet<u64> = out.tracks.iter().map(|t| t.id).collect();
                for t in &out.tracks {
                    prop_assert!(t.pos.iter().chain(t.vel.iter()).all(|v| v.is_finite()));
                    prop_assert!(!gone.contains(&t.id), "id {} recycled", t.id);
                }
                gone.extend(alive.difference(&now).copied());
                alive = now;
            }
        }
    }
}
