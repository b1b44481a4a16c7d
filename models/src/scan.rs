//! The 2D laser scan: the one scan type shared by the simulated LiDAR, the RPLIDAR driver and the
//! detector.

/// Most points one revolution may hold (an RPLIDAR A1 in express mode gives about 1,450 at 5.5 Hz).
pub const MAX_SCAN_POINTS: usize = 2048;

/// One range reading in the laser frame (REP-103: x forward, y left, angles counter-clockwise).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ScanPoint {
    /// Bearing of the beam, counter-clockwise from the laser's x axis, in [0, 2 pi).
    pub angle_rad: f32,
    /// Measured range; 0 means no return (what the RPLIDAR reports for a dropout or out of range).
    pub range_m: f32,
    /// Signal quality as the device reports it (0-63 on an A1; the simulator writes 47 for a return).
    pub quality: u8,
}

/// One full revolution of the laser.
#[derive(Clone, Debug, Default)]
pub struct Scan {
    /// Time of the revolution's first point, in seconds on the producer's clock.
    pub stamp_s: f64,
    /// The readings in the order they were measured.
    pub points: heapless::Vec<ScanPoint, MAX_SCAN_POINTS>,
}

/// One full turn in the RPLIDAR's angle unit, 1/64 degree.
pub const FULL_TURN_Q6: u32 = 360 * 64;

/// `range_m` in the A1's range unit, a quarter millimetre (what a standard-scan sample carries),
/// rounded to the nearest; for a finite, non-negative range (saturates beyond `u32`).
pub fn range_q2(range_m: f32) -> u32 {
    (f64::from(range_m) * 4000.0).round() as u32
}

/// The bearing `angle_rad` (counter-clockwise, any turn) in 1/64 degree, rounded to the nearest,
/// in `[0, FULL_TURN_Q6)`; for a finite angle.
pub fn angle_q6(angle_rad: f32) -> u32 {
    let turns = (f64::from(angle_rad) / std::f64::consts::TAU).rem_euclid(1.0);
    (turns * f64::from(FULL_TURN_Q6)).round() as u32 % FULL_TURN_Q6
}
