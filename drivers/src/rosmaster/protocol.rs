//! The ROSMASTER X3 expansion board's serial protocol, as Yahboom's `Rosmaster_Lib` speaks it
//! (115200 8N1).
//!
//! A frame is `0xFF, id, len, function, payload.., checksum` with `id` = 0xFC from host to board and
//! 0xFB from board to host, `len` = payload length + 3 (it counts itself, the function byte, the
//! payload and the checksum), and `checksum` = (len + function + payload bytes) mod 256. (The
//! library writes the host checksum as `sum(frame, 257 - 0xFC) & 0xFF`, which is the same number:
//! 0xFF + 0xFC + 5 = 0x200.) Multi-byte fields are little-endian.

use thiserror::Error;

/// First byte of every frame (`__HEAD`).
pub const HEAD: u8 = 0xFF;
/// Second byte of host-to-board frames (`__DEVICE_ID`).
pub const ID_TO_BOARD: u8 = 0xFC;
/// Second byte of board-to-host frames (`__DEVICE_ID - 1`).
pub const ID_TO_HOST: u8 = 0xFB;
/// Longest payload this codec handles (the library's longest, the arm command, is 13 bytes).
pub const MAX_PAYLOAD: usize = 32;
/// Longest frame.
pub const MAX_FRAME: usize = MAX_PAYLOAD + 5;

/// Function codes (`FUNC_*` in `Rosmaster_Lib`).
pub mod func {
    /// Turn the board's periodic reports on or off.
    pub const AUTO_REPORT: u8 = 0x01;
    /// Buzzer.
    pub const BEEP: u8 = 0x02;
    /// Report: vx, vy, vz (i16, mm/s and mrad/s) and battery (u8, 0.1 V).
    pub const REPORT_SPEED: u8 = 0x0A;
    /// Report: raw MPU9250 gyro, accel, magnetometer (9 x i16).
    pub const REPORT_MPU_RAW: u8 = 0x0B;
    /// Report: roll, pitch, yaw (i16, 1e-4 rad).
    pub const REPORT_IMU_ATT: u8 = 0x0C;
    /// Report: four encoder counts (4 x i32).
    pub const REPORT_ENCODER: u8 = 0x0D;
    /// Report: raw ICM20948 gyro, accel, magnetometer (9 x i16).
    pub const REPORT_ICM_RAW: u8 = 0x0E;
    /// Four motor duties (4 x i8, -100..100), open loop.
    pub const MOTOR: u8 = 0x10;
    /// Closed-loop body velocity: car type (u8), vx, vy (i16, mm/s), vz (i16, mrad/s).
    pub const MOTION: u8 = 0x12;
    /// Set the car type.
    pub const SET_CAR_TYPE: u8 = 0x15;
    /// Ask the board to send one answer of a function.
    pub const REQUEST_DATA: u8 = 0x50;
    /// Firmware version (u8 major, u8 minor).
    pub const VERSION: u8 = 0x51;
}

/// Car type byte for the X3 (`CARTYPE_X3`).
pub const CARTYPE_X3: u8 = 0x01;

/// What was wrong with a frame.
#[derive(Clone, Copy, Debug, Error, PartialEq, Eq)]
pub enum FrameError {
    /// The length byte is impossible.
    #[error("frame length byte is {0}, expected 3..={max}", max = MAX_PAYLOAD + 3)]
    Length(u8),
    /// The checksum did not match.
    #[error("frame {function:#04x} checksum is {received:#04x}, expected {computed:#04x}")]
    Checksum {
        /// Function byte.
        function: u8,
        /// Checksum computed over len, function and payload.
        computed: u8,
        /// Checksum received.
        received: u8,
    },
    /// A known function with a payload too short for its layout.
    #[error("function {function:#04x} payload is {len} bytes, expected {expected}")]
    Payload {
        /// Function byte.
        function: u8,
        /// Bytes received.
        len: usize,
        /// Bytes its layout needs.
        expected: usize,
    },
    /// A payload longer than a frame carries.
    #[error("payload is {0} bytes, a frame carries at most {max}", max = MAX_PAYLOAD)]
    TooLong(usize),
}

/// A frame as bytes.
pub type FrameBytes = heapless::Vec<u8, MAX_FRAME>;

/// Checksum of a frame body: (len + function + payload) mod 256.
pub fn checksum(len: u8, function: u8, payload: &[u8]) -> u8 {
    payload
        .iter()
        .fold(len.wrapping_add(function), |a, b| a.wrapping_add(*b))
}

/// Encodes one frame for `id` (host-to-board or board-to-host).
pub fn encode_frame(id: u8, function: u8, payload: &[u8]) -> Result<FrameBytes, FrameError> {
    if payload.len() > MAX_PAYLOAD {
        return Err(FrameError::TooLong(payload.len()));
    }
    let len = payload.len() as u8 + 3;
    let mut f = FrameBytes::new();
    // Bounded by MAX_FRAME above.
    let _ = f.extend_from_slice(&[HEAD, id, len, function]);
    let _ = f.extend_from_slice(payload);
    let _ = f.push(checksum(len, function, payload));
    Ok(f)
}

/// Checks that the payload `p` of `function` holds the `expected` bytes of its layout.
fn check_payload(function: u8, p: &[u8], expected: usize) -> Result<(), FrameError> {
    if p.len() < expected {
        Err(FrameError::Payload {
            function,
            len: p.len(),
            expected,
        })
    } else {
        Ok(())
    }
}

/// The little-endian i16 at byte `i` of `p`.
fn i16_at(p: &[u8], i: usize) -> i16 {
    i16::from_le_bytes([p[i], p[i + 1]])
}

/// A host-to-board command.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Command {
    /// Closed-loop body velocity (`set_car_motion`): mm/s, mm/s, mrad/s.
    Motion {
        /// Car type byte.
        car_type: u8,
        /// Forward velocity, mm/s.
        vx_mmps: i16,
        /// Leftward velocity, mm/s.
        vy_mmps: i16,
        /// Yaw rate, mrad/s.
        wz_mradps: i16,
    },
    /// Four motor duties (`set_motor`), -100..100; 127 would mean "keep", which this codec never
    /// sends.
    Motor([i8; 4]),
    /// Periodic reports on or off (`set_auto_report_state`); `forever` stores it in flash.
    AutoReport {
        /// Reports on.
        enable: bool,
        /// Persist.
        forever: bool,
    },
    /// Buzzer for this many ms (0 off, 1 on).
    Beep(u16),
    /// One answer of `function` (`__request_data`).
    Request {
        /// Function asked for.
        function: u8,
        /// Its parameter.
        param: u8,
    },
    /// Any other function.
    Other {
        /// Function byte.
        function: u8,
    },
}

impl Command {
    /// The frame on the wire.
    pub fn encode(&self) -> FrameBytes {
        let mut p: heapless::Vec<u8, 8> = heapless::Vec::new();
        let function = match *self {
            Command::Motion {
                car_type,
                vx_mmps,
                vy_mmps,
                wz_mradps,
            } => {
                let _ = p.push(car_type);
                let _ = p.extend_from_slice(&vx_mmps.to_le_bytes());
                let _ = p.extend_from_slice(&vy_mmps.to_le_bytes());
                let _ = p.extend_from_slice(&wz_mradps.to_le_bytes());
                func::MOTION
            }
            Command::Motor(d) => {
                for v in d {
                    let _ = p.push(v.clamp(-100, 100) as u8);
                }
                func::MOTOR
            }
            Command::AutoReport { enable, forever } => {
                let _ = p.extend_from_slice(&[enable as u8, if forever { 0x5F } else { 0 }]);
                func::AUTO_REPORT
            }
            Command::Beep(ms) => {
                let _ = p.extend_from_slice(&ms.to_le_bytes());
                func::BEEP
            }
            Command::Request { function, param } => {
                let _ = p.extend_from_slice(&[function, param]);
                func::REQUEST_DATA
            }
            Command::Other { function } => function,
        };
        // Payloads here are at most 7 bytes.
        encode_frame(ID_TO_BOARD, function, &p).unwrap_or_default()
    }

    /// Interprets a host frame (the board side).
    pub fn parse(function: u8, p: &[u8]) -> Result<Command, FrameError> {
        let need = |expected| check_payload(function, p, expected);
        Ok(match function {
            func::MOTION => {
                need(7)?;
                Command::Motion {
                    car_type: p[0],
                    vx_mmps: i16_at(p, 1),
                    vy_mmps: i16_at(p, 3),
                    wz_mradps: i16_at(p, 5),
                }
            }
            func::MOTOR => {
                need(4)?;
                Command::Motor([p[0] as i8, p[1] as i8, p[2] as i8, p[3] as i8])
            }
            func::AUTO_REPORT => {
                need(2)?;
                Command::AutoReport {
                    enable: p[0] != 0,
                    forever: p[1] == 0x5F,
                }
            }
            func::BEEP => {
                need(2)?;
                Command::Beep(u16::from_le_bytes([p[0], p[1]]))
            }
            func::REQUEST_DATA => {
                need(2)?;
                Command::Request {
                    function: p[0],
                    param: p[1],
                }
            }
            other => Command::Other { function: other },
        })
    }
}

/// A board-to-host report.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Report {
    /// Body velocity and battery (`FUNC_REPORT_SPEED`).
    Speed {
        /// Forward velocity, mm/s.
        vx_mmps: i16,
        /// Leftward velocity, mm/s.
        vy_mmps: i16,
        /// Yaw rate, mrad/s.
        wz_mradps: i16,
        /// Battery voltage, 0.1 V.
        battery_dv: u8,
    },
    /// Attitude (`FUNC_REPORT_IMU_ATT`), 1e-4 rad.
    Attitude {
        /// Roll.
        roll: i16,
        /// Pitch.
        pitch: i16,
        /// Yaw.
        yaw: i16,
    },
    /// Encoder counts of motors 1-4 (`FUNC_REPORT_ENCODER`).
    Encoders([i32; 4]),
    /// Raw IMU (`FUNC_REPORT_MPU_RAW` / `FUNC_REPORT_ICM_RAW`): gyro, accel, magnetometer.
    ImuRaw {
        /// Which function carried it.
        function: u8,
        /// Nine raw values.
        values: [i16; 9],
    },
    /// Firmware version (`FUNC_VERSION`).
    Version {
        /// Major.
        major: u8,
        /// Minor.
        minor: u8,
    },
}

impl Report {
    /// The frame on the wire.
    pub fn encode(&self) -> FrameBytes {
        let mut p: heapless::Vec<u8, 18> = heapless::Vec::new();
        let function = match *self {
            Report::Speed {
                vx_mmps,
                vy_mmps,
                wz_mradps,
                battery_dv,
            } => {
                for v in [vx_mmps, vy_mmps, wz_mradps] {
                    let _ = p.extend_from_slice(&v.to_le_bytes());
                }
                let _ = p.push(battery_dv);
                func::REPORT_SPEED
            }
            Report::Attitude { roll, pitch, yaw } => {
                for v in [roll, pitch, yaw] {
                    let _ = p.extend_from_slice(&v.to_le_bytes());
                }
                func::REPORT_IMU_ATT
            }
            Report::Encoders(e) => {
                for v in e {
                    let _ = p.extend_from_slice(&v.to_le_bytes());
                }
                func::REPORT_ENCODER
            }
            Report::ImuRaw { function, values } => {
                for v in values {
                    let _ = p.extend_from_slice(&v.to_le_bytes());
                }
                function
            }
            Report::Version { major, minor } => {
                let _ = p.extend_from_slice(&[major, minor]);
                func::VERSION
            }
        };
        encode_frame(ID_TO_HOST, function, &p).unwrap_or_default()
    }

    /// Interprets a board frame; `Ok(None)` for functions the host does not use.
    pub fn parse(function: u8, p: &[u8]) -> Result<Option<Report>, FrameError> {
        let need = |expected| check_payload(function, p, expected);
        Ok(Some(match function {
            func::REPORT_SPEED => {
                need(7)?;
                Report::Speed {
                    vx_mmps: i16_at(p, 0),
                    vy_mmps: i16_at(p, 2),
                    wz_mradps: i16_at(p, 4),
                    battery_dv: p[6],
                }
            }
            func::REPORT_IMU_ATT => {
                need(6)?;
                Report::Attitude {
                    roll: i16_at(p, 0),
                    pitch: i16_at(p, 2),
                    yaw: i16_at(p, 4),
                }
            }
            func::REPORT_ENCODER => {
                need(16)?;
                let e = |k: usize| i32::from_le_bytes([p[k], p[k + 1], p[k + 2], p[k + 3]]);
                Report::Encoders([e(0), e(4), e(8), e(12)])
            }
            func::REPORT_MPU_RAW | func::REPORT_ICM_RAW => {
                need(18)?;
                let mut values = [0i16; 9];
                for (k, v) in values.iter_mut().enumerate() {
                    *v = i16_at(p, 2 * k);
                }
                Report::ImuRaw { function, values }
            }
            func::VERSION => {
                need(2)?;
                Report::Version {
                    major: p[0],
                    minor: p[1],
                }
            }
            _ => return Ok(None),
        }))
    }
}

/// What a [`FrameDecoder`] has seen.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FrameStats {
    /// Bytes fed.
    pub bytes: u64,
    /// Frames with a good checksum.
    pub frames: u64,
    /// Bytes skipped looking for a frame head.
    pub garbage_bytes: u64,
    /// Impossible length bytes.
    pub bad_lengths: u64,
    /// Checksum mismatches.
    pub bad_checksums: u64,
    /// Frames of functions the receiver does not use, or payloads too short for their layout.
    pub unknown: u64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum FState {
    Head,
    Id,
    Len,
    Body,
}

/// Streaming frame decoder for one direction (`id`): resynchronises on the next 0xFF after garbage,
/// a bad length or a bad checksum, and counts each.
#[derive(Clone, Debug)]
pub struct FrameDecoder {
    id: u8,
    state: FState,
    len: u8,
    buf: [u8; MAX_PAYLOAD + 2],
    pos: usize,
    stats: FrameStats,
}

impl FrameDecoder {
    /// A decoder for frames carrying `id` ([`ID_TO_HOST`] on the host, [`ID_TO_BOARD`] on the board).
    pub fn new(id: u8) -> Self {
        Self {
            id,
            state: FState::Head,
            len: 0,
            buf: [0; MAX_PAYLOAD + 2],
            pos: 0,
            stats: FrameStats::default(),
        }
    }

    /// Counters so far.
    pub fn stats(&self) -> FrameStats {
        self.stats
    }

    /// Counts a frame the receiver could not use (unknown function or short payload).
    pub fn count_unknown(&mut self) {
        self.stats.unknown += 1;
    }

    /// Decodes `data`, calling `on_frame(function, payload)` for each frame with a good checksum.
    pub fn feed(&mut self, data: &[u8], mut on_frame: impl FnMut(u8, &[u8])) {
        self.stats.bytes += data.len() as u64;
        for &b in data {
            match self.state {
                FState::Head => {
                    if b == HEAD {
                        self.state = FState::Id;
                    } else {
                        self.stats.garbage_bytes += 1;
                    }
                }
                FState::Id => {
                    if b == self.id {
                        self.state = FState::Len;
                    } else if b != HEAD {
                        self.stats.garbage_bytes += 2;
                        self.state = FState::Head;
                    } else {
                        self.stats.garbage_bytes += 1;
                    }
                }
                FState::Len => {
                    if (3..=MAX_PAYLOAD as u8 + 3).contains(&b) {
                        self.len = b;
                        self.pos = 0;
                        self.state = FState::Body;
                    } else {
                        self.stats.bad_lengths += 1;
                        self.state = if b == HEAD { FState::Id } else { FState::Head };
                    }
                }
                FState::Body => {
                    self.buf[self.pos] = b;
                    self.pos += 1;
                    // Body = function, payload, checksum: len - 1 bytes.
                    if self.pos == self.len as usize - 1 {
                        self.state = FState::Head;
                        let function = self.buf[0];
                        let payload = &self.buf[1..self.pos - 1];
                        let received = self.buf[self.pos - 1];
                        if checksum(self.len, function, payload) == received {
                            self.stats.frames += 1;
                            on_frame(function, payload);
                        } else {
                            self.stats.bad_checksums += 1;
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn matches_the_library_checksum() {
        // set_beep(100) in Rosmaster_Lib: [0xFF, 0xFC, 0x05, 0x02, 100, 0] + sum(.., 5) & 0xFF.
        let f = Command::Beep(100).encode();
        let lib = [0xFFu32, 0xFC, 0x05, 0x02, 100, 0].iter().sum::<u32>() + 5;
        assert_eq!(
            f.as_slice(),
            &[0xFF, 0xFC, 0x05, 0x02, 100, 0, (lib & 0xFF) as u8]
        );
    }

    fn command() -> impl Strategy<Value = Command> {
        prop_oneof![
            (any::<u8>(), any::<i16>(), any::<i16>(), any::<i16>()).prop_map(|(c, a, b, d)| {
                Command::Motion {
                    car_type: c,
                    vx_mmps: a,
                    vy_mmps: b,
                    wz_mradps: d,
                }
            }),
            proptest::array::uniform4(-100i8..=100).prop_map(Command::Motor),
            (any::<bool>(), any::<bool>())
                .prop_map(|(enable, forever)| Command::AutoReport { enable, forever }),
            any::<u16>().prop_map(Command::Beep),
            (any::<u8>(), any::<u8>())
                .prop_map(|(function, param)| Command::Request { function, param }),
        ]
    }

    fn report() -> impl Strategy<Value = Report> {
        prop_oneof![
            (any::<i16>(), any::<i16>(), any::<i16>(), any::<u8>()).prop_map(|(a, b, c, d)| {
                Report::Speed {
                    vx_mmps: a,
                    vy_mmps: b,
                    wz_mradps: c,
                    battery_dv: d,
                }
            }),
            (any::<i16>(), any::<i16>(), any::<i16>())
                .prop_map(|(roll, pitch, yaw)| Report::Attitude { roll, pitch, yaw }),
            any::<[i32; 4]>().prop_map(Report::Encoders),
            any::<[i16; 9]>().prop_map(|values| Report::ImuRaw {
                function: func::REPORT_MPU_RAW,
                values
            }),
            (any::<u8>(), any::<u8>()).prop_map(|(major, minor)| Report::Version { major, minor }),
        ]
    }

    proptest! {
        #[test]
        fn commands_round_trip(cmds in proptest::collection::vec(command(), 1..10),
                               noise in proptest::collection::vec(0u8..0xFF, 0..20)) {
            let mut data = noise.clone();
            for c in &cmds { data.extend_from_slice(&c.encode()); }
            let mut dec = FrameDecoder::new(ID_TO_BOARD);
            let mut got = Vec::new();
            dec.feed(&data, |f, p| got.push(Command::parse(f, p)));
            // Noise without a head byte is skipped whole; every frame after it survives.
            let got: Vec<Command> = got.into_iter().filter_map(Result::ok).collect();
            prop_assert_eq!(got, cmds);
            prop_assert_eq!(dec.stats().garbage_bytes, noise.len() as u64);
        }

        #[test]
        fn reports_round_trip(r in report()) {
            let f = r.encode();
            let mut dec = FrameDecoder::new(ID_TO_HOST);
            let mut got = None;
            dec.feed(&f, |func, p| got = Report::parse(func, p).ok().flatten());
            prop_assert_eq!(got, Some(r));
        }

        #[test]
        fn arbitrary_bytes_never_panic(data in proptest::collection::vec(any::<u8>(), 0..1000)) {
            let mut dec = FrameDecoder::new(ID_TO_HOST);
            dec.feed(&data, |f, p| { let _ = Report::parse(f, p); });
            prop_assert_eq!(dec.stats().bytes, data.len() as u64);
        }
    }

    #[test]
    fn counts_a_bad_checksum_and_resyncs() {
        let mut data = Report::Encoders([1, 2, 3, 4]).encode().to_vec();
        let n = data.len();
        data[n - 1] ^= 1;
        data.extend_from_slice(&Report::Version { major: 1, minor: 2 }.encode());
        let mut dec = FrameDecoder::new(ID_TO_HOST);
        let mut got = Vec::new();
        dec.feed(&data, |f, p| got.push(Report::parse(f, p)));
        assert_eq!(got, vec![Ok(Some(Report::Version { major: 1, minor: 2 }))]);
        assert_eq!(dec.stats().bad_checksums, 1);
    }
}
