//! The service names, in one place.

use crate::msg::*;
use crate::port::Topic;

/// Laser revolutions (lidar node).
pub const SCAN: Topic<Scan> = Topic::new("sonic/scan", 2);
/// Robot odometry (actuation node, from the base).
pub const ODOM: Topic<Odometry> = Topic::new("sonic/odom", 4);
/// People detected in the last scan (perception node).
pub const DETECTIONS: Topic<Detections> = Topic::new("sonic/detections", 2);
/// Confirmed tracks (perception node).
pub const TRACKS: Topic<Tracks> = Topic::new("sonic/tracks", 2);
/// Predictions with DtACI radii (prediction node).
pub const PREDICTIONS: Topic<Predictions> = Topic::new("sonic/predictions", 2);
/// Policy decisions (decision node).
pub const DECISION: Topic<Decision> = Topic::new("sonic/decision", 2);
/// Wheel commands (actuation node).
pub const WHEELS: Topic<WheelCommand> = Topic::new("sonic/wheels", 4);
/// Operator commands (`sonicctl`); every one matters, so the buffer is deep.
pub const COMMAND: Topic<Command> = Topic::new("sonic/command", 16);
/// Node health and the supervisor's fault state.
pub const HEALTH: Topic<Health> = Topic::new("sonic/health", 16);
/// The simulated clock under `sonicd --sim`: one tick per control period, in lockstep with the
/// world (absent on the robot, where nodes use the monotonic clock).
pub const CLOCK: Topic<Header> = Topic::new("sonic/clock", 16);
/// The recorder's progress under `sonicd --sim`: the stamp of the newest wheel command it has
/// written (with everything before it). The simulator waits for it each control period, so the
/// recorder loses nothing however fast the simulation runs.
pub const RECORDED: Topic<Header> = Topic::new("sonic/recorded", 16);
