//! The CrowdNav world of SoNIC in Rust (sonic-reference Part 1b and A.1-A.12).

pub mod config;
pub mod lidar;
pub mod render;
pub mod trace;

pub use config::ConfigError;
