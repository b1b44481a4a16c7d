//! RPLIDAR A1: protocol codec, streaming decoder, serial driver and a pty emulator.

pub mod decoder;
pub mod driver;
pub mod emulator;
pub mod protocol;

pub use decoder::{Decoder, DecoderStats, Event};
pub use driver::{
    LidarConfig, LidarDriver, LidarError, LidarStatus, LinkState, MotorControl, Rplidar, ScanMeta,
    ScanMode, ScanModeInfo, monotonic_s, thread_cpu_s,
};
pub use emulator::{Emulator, EmulatorConfig, EmulatorStats, Faults, ScanSource};
