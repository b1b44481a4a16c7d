//! The CrowdNav world of SoNIC in Rust (sonic-reference Part 1b and A.1-A.12).

pub mod config;
pub mod eval;
pub mod lidar;
pub mod metrics;
pub mod oracle;
pub mod orca;
pub mod policy;
pub mod render;
pub mod social_force;
pub mod sonic_env;
pub mod trace;
pub mod world;

pub use config::ConfigError;

use nalgebra::Vector2;

/// A disc moving in the plane: what one agent knows of another.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Body {
    /// Centre (world frame).
    pub pos: Vector2<f64>,
    /// Velocity.
    pub vel: Vector2<f64>,
    /// Radius.
    pub radius_m: f64,
}
