//! Simulated 2D LiDAR shaped like an RPLIDAR A1 (contract only; the ray caster is being written).

use nalgebra::Vector2;
/// What the LiDAR sees of one person, in the world frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PersonShape {
    /// Centre of the person.
    pub pos: Vector2<f64>,
    /// Walking velocity (sets the legs' heading and swing amplitude in the two-leg model).
    pub vel: Vector2<f64>,
    /// Body radius (the circle model's radius; bounds the two-leg model).
    pub radius_m: f64,
    /// Distance walked so far (the gait phase of the two-leg model).
    pub walked_m: f64,
}

/// Pose of the laser in the world frame.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct LaserPose {
    /// Position of the laser's centre.
    pub pos: Vector2<f64>,
    /// Heading of the laser's x axis, counter-clockwise from the world x axis.
    pub yaw_rad: f64,
}
