//! The hardware edge of sonicd: the RPLIDAR A1 (LiDAR in) and the ROSMASTER X3 expansion board
//! (Mecanum wheels out), each as a protocol codec, a serial driver and a pty emulator that speaks
//! the same protocol so that tests and `sonicd --sim` exercise the real byte path.
//!
//! The codecs build without the `io` feature (no serial port, threads or shared types): that is
//! what the fuzz targets in `drivers/fuzz` use.

#[cfg(feature = "io")]
pub mod pty;
pub mod rosmaster;
pub mod rplidar;
#[cfg(feature = "io")]
pub mod serial;
#[cfg(feature = "io")]
mod worker;
