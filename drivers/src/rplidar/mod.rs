//! RPLIDAR A1: protocol codec, streaming decoder, serial driver and a pty emulator.

pub mod decoder;
#[cfg(feature = "io")]
pub mod driver;
#[cfg(feature = "io")]
pub mod emulator;
pub mod protocol;

pub use decoder::{Decoder, DecoderStats, Event};
#[cfg(feature = "io")]
pub use driver::{
    LidarConfig, LidarDriver, LidarError, LidarStatus, LinkState, MotorControl, Rplidar, ScanMeta,
    ScanMode, ScanModeInfo, monotonic_s, thread_cpu_s,
};
#[cfg(feature = "io")]
pub use emulator::{Emulator, EmulatorConfig, EmulatorStats, Faults, ScanSource};
