//! ROSMASTER X3 expansion board: frame codec, Mecanum forward kinematics, the wheel driver with its
//! command timeout, and a simulated base over a pty.

#[cfg(feature = "io")]
pub mod driver;
pub mod kinematics;
pub mod protocol;
#[cfg(feature = "io")]
pub mod sim_base;

#[cfg(feature = "io")]
pub use driver::{BaseState, MotorConfig, MotorDriver, MotorError, WheelCommand, duty_for};
pub use kinematics::{BodyTwist, MecanumGeometry};
pub use protocol::{Command, FrameDecoder, FrameError, FrameStats, Report};
#[cfg(feature = "io")]
pub use sim_base::{SimBase, SimBaseConfig, SimBaseState};
