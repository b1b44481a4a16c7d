//! Mecanum forward kinematics of a four-wheel base with rollers at 45 degrees in the X layout (the
//! ROSMASTER X3). Kept small and local: the controller-side inverse lives in sonic-models; the
//! simulated base needs only the forward map and the board firmware's own inverse for its
//! closed-loop MOTION command.
//!
//! Wheel order is the board's motor order: M1 front left, M2 rear left, M3 front right, M4 rear
//! right; a positive wheel speed drives the base forward.

use serde::{Deserialize, Serialize};

/// Geometry of the base. The defaults are ROSMASTER X3-class (approximate: measure your robot).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MecanumGeometry {
    /// Wheel radius (X3: 65 mm wheels).
    pub wheel_radius_m: f64,
    /// Half the distance between front and rear axles.
    pub half_wheelbase_m: f64,
    /// Half the distance between left and right wheel centres.
    pub half_track_m: f64,
}

impl Default for MecanumGeometry {
    fn default() -> Self {
        Self {
            wheel_radius_m: 0.0325,
            half_wheelbase_m: 0.080,
            half_track_m: 0.085,
        }
    }
}

/// Body velocity in the base frame (REP-103: x forward, y left, yaw counter-clockwise).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BodyTwist {
    /// Forward velocity, m/s.
    pub vx_mps: f64,
    /// Leftward velocity, m/s.
    pub vy_mps: f64,
    /// Yaw rate, rad/s.
    pub wz_radps: f64,
}

impl MecanumGeometry {
    /// Body twist from the four wheel speeds (rad/s, order M1..M4).
    pub fn forward(&self, w: [f64; 4]) -> BodyTwist {
        let [fl, rl, fr, rr] = w;
        let r4 = self.wheel_radius_m / 4.0;
        let k = self.half_wheelbase_m + self.half_track_m;
        BodyTwist {
            vx_mps: r4 * (fl + rl + fr + rr),
            vy_mps: r4 * (-fl + rl + fr - rr),
            wz_radps: r4 / k * (-fl - rl + fr + rr),
        }
    }

    /// Wheel speeds (rad/s, order M1..M4) for a body twist: what the board's MOTION command does.
    pub fn inverse(&self, t: &BodyTwist) -> [f64; 4] {
        let k = self.half_wheelbase_m + self.half_track_m;
        let r = self.wheel_radius_m;
        [
            (t.vx_mps - t.vy_mps - k * t.wz_radps) / r,
            (t.vx_mps + t.vy_mps - k * t.wz_radps) / r,
            (t.vx_mps + t.vy_mps + k * t.wz_radps) / r,
            (t.vx_mps - t.vy_mps + k * t.wz_radps) / r,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn forward_inverts_inverse(vx in -1.0f64..1.0, vy in -1.0f64..1.0, wz in -5.0f64..5.0) {
            let g = MecanumGeometry::default();
            let t = g.forward(g.inverse(&BodyTwist { vx_mps: vx, vy_mps: vy, wz_radps: wz }));
            prop_assert!((t.vx_mps - vx).abs() < 1e-9);
            prop_assert!((t.vy_mps - vy).abs() < 1e-9);
            prop_assert!((t.wz_radps - wz).abs() < 1e-9);
        }
    }

    #[test]
    fn pure_motions() {
        let g = MecanumGeometry::default();
        let fwd = g.forward([10.0; 4]);
        assert!(
            (fwd.vx_mps - 0.325).abs() < 1e-12
                && fwd.vy_mps.abs() < 1e-12
                && fwd.wz_radps.abs() < 1e-12
        );
        let left = g.forward([-10.0, 10.0, 10.0, -10.0]);
        assert!(left.vx_mps.abs() < 1e-12 && (left.vy_mps - 0.325).abs() < 1e-12);
        let ccw = g.forward([-10.0, -10.0, 10.0, 10.0]);
        assert!(ccw.wz_radps > 0.0 && ccw.vx_mps.abs() < 1e-12);
    }
}
