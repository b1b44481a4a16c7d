//! The RPLIDAR serial protocol as an A1 speaks it: requests, response descriptors, the 5-byte scan
//! sample and the legacy express capsule.
//!
//! Every constant cites where it comes from in Slamtec's `rplidar_sdk`
//! (`sdk/include/sl_lidar_protocol.h`, `sdk/include/sl_lidar_cmd.h`); the layouts follow the packed
//! structs of those headers, little-endian on the wire.

use thiserror::Error;

/// First byte of every request (`SL_LIDAR_CMD_SYNC_BYTE`, sl_lidar_protocol.h).
pub const CMD_SYNC: u8 = 0xA5;
/// Command bit that says a size byte, a payload and a checksum follow (`SL_LIDAR_CMDFLAG_HAS_PAYLOAD`).
pub const CMDFLAG_HAS_PAYLOAD: u8 = 0x80;
/// First byte of a response descriptor (`SL_LIDAR_ANS_SYNC_BYTE1`).
pub const ANS_SYNC_1: u8 = 0xA5;
/// Second byte of a response descriptor (`SL_LIDAR_ANS_SYNC_BYTE2`).
pub const ANS_SYNC_2: u8 = 0x5A;
/// Mask of the 30-bit length in the descriptor's size word (`SL_LIDAR_ANS_HEADER_SIZE_MASK`).
pub const ANS_SIZE_MASK: u32 = 0x3FFF_FFFF;
/// Shift of the 2-bit send mode in the size word (`SL_LIDAR_ANS_HEADER_SUBTYPE_SHIFT`).
pub const ANS_MODE_SHIFT: u32 = 30;
/// Length of a response descriptor on the wire (`sl_lidar_ans_header_t`).
pub const DESCRIPTOR_LEN: usize = 7;
/// Length of one standard scan sample (`sl_lidar_response_measurement_node_t`).
pub const SAMPLE_LEN: usize = 5;
/// Length of one legacy express capsule (`sl_lidar_response_capsule_measurement_nodes_t`).
pub const CAPSULE_LEN: usize = 84;
/// Cabins per express capsule (`cabins[16]`), each holding two samples.
pub const CABINS_PER_CAPSULE: usize = 16;
/// Samples per express capsule.
pub const SAMPLES_PER_CAPSULE: usize = 2 * CABINS_PER_CAPSULE;
/// One full turn in the protocol's q6 degrees (1/64 degree).
pub const FULL_TURN_Q6: u32 = 360 << 6;
/// Longest request on the wire: sync, command, size, 255 payload bytes, checksum.
pub const MAX_REQUEST_LEN: usize = 3 + 255 + 1;

/// Command codes (`SL_LIDAR_CMD_*`, sl_lidar_cmd.h).
pub mod cmd {
    /// Leave the scanning state; no response.
    pub const STOP: u8 = 0x25;
    /// Start a standard scan; answered by a 0x81 loop descriptor.
    pub const SCAN: u8 = 0x20;
    /// Start a scan whatever the motor speed; answered like SCAN.
    pub const FORCE_SCAN: u8 = 0x21;
    /// Reboot the core; no descriptor (the A1 prints a text banner).
    pub const RESET: u8 = 0x40;
    /// Read model, firmware, hardware and serial number.
    pub const GET_DEVICE_INFO: u8 = 0x50;
    /// Read the health status and error code.
    pub const GET_DEVICE_HEALTH: u8 = 0x52;
    /// Read the sample durations of standard and express scans (fw 1.17).
    pub const GET_SAMPLERATE: u8 = 0x59;
    /// Start an express scan (fw 1.17); payload `sl_lidar_payload_express_scan_t`.
    pub const EXPRESS_SCAN: u8 = 0x82;
    /// Read one configuration entry (fw 1.24); payload `sl_lidar_payload_get_scan_conf_t`.
    pub const GET_LIDAR_CONF: u8 = 0x84;
    /// Set the motor PWM on models with an accessory board (A2/A3); no response.
    pub const SET_MOTOR_PWM: u8 = 0xF0;
    /// Ask the accessory board whether it drives the motor.
    pub const GET_ACC_BOARD_FLAG: u8 = 0xFF;
    /// Set the motor speed in rpm on models with a built-in controller; no response.
    pub const HQ_MOTOR_SPEED_CTRL: u8 = 0xA8;
}

/// Answer data types (`SL_LIDAR_ANS_TYPE_*`, sl_lidar_cmd.h).
pub mod ans {
    /// Device info, 20 bytes.
    pub const DEVINFO: u8 = 0x04;
    /// Device health, 3 bytes.
    pub const DEVHEALTH: u8 = 0x06;
    /// Standard scan samples, 5 bytes each, loop mode.
    pub const MEASUREMENT: u8 = 0x81;
    /// Legacy express capsules, 84 bytes each, loop mode.
    pub const MEASUREMENT_CAPSULED: u8 = 0x82;
    /// Sample durations, 4 bytes.
    pub const SAMPLE_RATE: u8 = 0x15;
    /// Configuration entry: 4-byte type then the value.
    pub const GET_LIDAR_CONF: u8 = 0x20;
    /// Accessory board flags, 4 bytes.
    pub const ACC_BOARD_FLAG: u8 = 0xFF;
}

/// Configuration entry types for GET_LIDAR_CONF (`SL_LIDAR_CONF_*`, sl_lidar_cmd.h).
pub mod conf {
    /// Desired rotation: rpm (u16) and PWM reference (u16).
    pub const DESIRED_ROT_FREQ: u32 = 0x0000_0001;
    /// Number of scan modes (u16).
    pub const SCAN_MODE_COUNT: u32 = 0x0000_0070;
    /// Microseconds per sample of a mode, q8 (u32); the request carries the mode id (u16).
    pub const SCAN_MODE_US_PER_SAMPLE: u32 = 0x0000_0071;
    /// Maximum distance of a mode in metres, q8 (u32).
    pub const SCAN_MODE_MAX_DISTANCE: u32 = 0x0000_0074;
    /// Answer type a mode streams (u8, one of the `ans::MEASUREMENT*` codes).
    pub const SCAN_MODE_ANS_TYPE: u32 = 0x0000_0075;
    /// The mode the device recommends (u16).
    pub const SCAN_MODE_TYPICAL: u32 = 0x0000_007C;
    /// NUL-terminated name of a mode.
    pub const SCAN_MODE_NAME: u32 = 0x0000_007F;
}

/// Health status codes (`SL_LIDAR_STATUS_*`, sl_lidar_cmd.h).
pub mod status {
    /// Working normally.
    pub const OK: u8 = 0x0;
    /// Working, but something is off.
    pub const WARNING: u8 = 0x1;
    /// Protection stop; needs a reset.
    pub const ERROR: u8 = 0x2;
}

/// Express scan sync nibbles in the capsule's first two bytes (`SL_LIDAR_RESP_MEASUREMENT_EXP_SYNC_1/2`).
pub const EXP_SYNC_1: u8 = 0xA;
/// See [`EXP_SYNC_1`].
pub const EXP_SYNC_2: u8 = 0x5;
/// Start-of-stream bit in the capsule's start angle word (`SL_LIDAR_RESP_MEASUREMENT_EXP_SYNCBIT`).
pub const EXP_START_BIT: u16 = 1 << 15;

/// What was wrong with a frame; each variant names the byte or field and what was expected.
#[derive(Clone, Copy, Debug, Error, PartialEq, Eq)]
pub enum ProtocolError {
    /// A descriptor did not start with 0xA5 0x5A.
    #[error("descriptor sync bytes are {found:#04x} {found2:#04x}, expected 0xa5 0x5a")]
    DescriptorSync {
        /// Byte 0 as received.
        found: u8,
        /// Byte 1 as received.
        found2: u8,
    },
    /// The descriptor's send mode (bits 30-31 of its size word) is reserved.
    #[error("descriptor send mode is {0}, expected 0 (single) or 1 (loop)")]
    DescriptorMode(u8),
    /// Byte 0 of a standard sample must hold the start flag and its inverse.
    #[error("sample byte 0 is {0:#04x}: start flag (bit 0) and its inverse (bit 1) must differ")]
    StartBits(u8),
    /// Byte 1 of a standard sample must have its check bit (bit 0) set.
    #[error("sample byte 1 is {0:#04x}: check bit (bit 0) must be 1")]
    CheckBit(u8),
    /// The sample's angle is beyond a full turn.
    #[error("sample angle is {0} q6 degrees, expected below 23040 (360 degrees)")]
    AngleRange(u16),
    /// A capsule's first two bytes must carry the sync nibbles 0xA and 0x5.
    #[error("capsule sync nibbles are {hi0:#x} {hi1:#x}, expected 0xa 0x5")]
    CapsuleSync {
        /// High nibble of byte 0.
        hi0: u8,
        /// High nibble of byte 1.
        hi1: u8,
    },
    /// A capsule's XOR checksum over bytes 2..84 did not match the nibbles of bytes 0 and 1.
    #[error("capsule checksum is {computed:#04x}, the capsule says {received:#04x}")]
    CapsuleChecksum {
        /// XOR of bytes 2..84.
        computed: u8,
        /// Checksum carried in the low nibbles of bytes 0 and 1.
        received: u8,
    },
    /// A request's XOR checksum did not match.
    #[error("request {cmd:#04x} checksum is {received:#04x}, expected {computed:#04x}")]
    RequestChecksum {
        /// Command byte.
        cmd: u8,
        /// XOR of sync, command, size and payload.
        computed: u8,
        /// Checksum byte received.
        received: u8,
    },
    /// A request or answer payload is shorter than its fixed layout.
    #[error("payload of {what} is {len} bytes, expected at least {expected}")]
    ShortPayload {
        /// Which payload.
        what: &'static str,
        /// Bytes received.
        len: usize,
        /// Bytes the layout needs.
        expected: usize,
    },
    /// A payload is longer than a request may carry (one size byte).
    #[error("payload is {0} bytes, a request carries at most 255")]
    PayloadTooLong(usize),
}

/// XOR of all bytes: the request checksum (`RPLidarProtocolCodec::onEncodeData`, sl_lidarprotocol_codec.cpp).
pub fn xor_checksum(bytes: &[u8]) -> u8 {
    bytes.iter().fold(0, |acc, b| acc ^ b)
}

/// A host-to-device request.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Request {
    /// STOP.
    Stop,
    /// RESET.
    Reset,
    /// SCAN.
    Scan,
    /// FORCE_SCAN.
    ForceScan,
    /// EXPRESS_SCAN (`sl_lidar_payload_express_scan_t`); working mode 0 asks for legacy capsules.
    ExpressScan {
        /// Scan mode id (0 = legacy express).
        working_mode: u8,
        /// Boost / sunlight flags.
        working_flags: u16,
        /// Reserved.
        param: u16,
    },
    /// GET_INFO.
    GetInfo,
    /// GET_HEALTH.
    GetHealth,
    /// GET_SAMPLERATE.
    GetSampleRate,
    /// GET_LIDAR_CONF of entry `conf_type`; per-mode entries carry the mode id.
    GetLidarConf {
        /// One of [`conf`].
        conf_type: u32,
        /// Mode id for per-mode entries.
        mode: Option<u16>,
    },
    /// SET_MOTOR_PWM (`sl_lidar_payload_motor_pwm_t`).
    SetMotorPwm(u16),
    /// GET_ACC_BOARD_FLAG.
    GetAccBoardFlag,
    /// HQ_MOTOR_SPEED_CTRL (rpm).
    MotorSpeedRpm(u16),
    /// Any other command, kept so a device can ignore it knowingly.
    Other {
        /// Command byte.
        cmd: u8,
        /// Payload length.
        len: u8,
    },
}

/// A request as bytes on the wire.
pub type RequestBytes = heapless::Vec<u8, MAX_REQUEST_LEN>;

impl Request {
    /// Command byte of this request.
    pub fn command(&self) -> u8 {
        match self {
            Request::Stop => cmd::STOP,
            Request::Reset => cmd::RESET,
            Request::Scan => cmd::SCAN,
            Request::ForceScan => cmd::FORCE_SCAN,
            Request::ExpressScan { .. } => cmd::EXPRESS_SCAN,
            Request::GetInfo => cmd::GET_DEVICE_INFO,
            Request::GetHealth => cmd::GET_DEVICE_HEALTH,
            Request::GetSampleRate => cmd::GET_SAMPLERATE,
            Request::GetLidarConf { .. } => cmd::GET_LIDAR_CONF,
            Request::SetMotorPwm(_) => cmd::SET_MOTOR_PWM,
            Request::GetAccBoardFlag => cmd::GET_ACC_BOARD_FLAG,
            Request::MotorSpeedRpm(_) => cmd::HQ_MOTOR_SPEED_CTRL,
            Request::Other { cmd, .. } => *cmd,
        }
    }

    /// The request on the wire: 0xA5, command and, for commands with bit 7 set, size, payload and
    /// the XOR checksum of everything before it.
    pub fn encode(&self) -> RequestBytes {
        let mut payload: heapless::Vec<u8, 8> = heapless::Vec::new();
        // The capacity (8) covers every fixed layout below, so the pushes cannot fail.
        let mut put = |bytes: &[u8]| {
            let _ = payload.extend_from_slice(bytes);
        };
        match self {
            Request::ExpressScan {
                working_mode,
                working_flags,
                param,
            } => {
                put(&[*working_mode]);
                put(&working_flags.to_le_bytes());
                put(&param.to_le_bytes());
            }
            Request::GetLidarConf { conf_type, mode } => {
                put(&conf_type.to_le_bytes());
                if let Some(m) = mode {
                    put(&m.to_le_bytes());
                }
            }
            Request::SetMotorPwm(pwm) => put(&pwm.to_le_bytes()),
            Request::MotorSpeedRpm(rpm) => put(&rpm.to_le_bytes()),
            Request::GetAccBoardFlag => put(&[0; 4]),
            _ => {}
        }
        let mut out = RequestBytes::new();
        // All pushes are bounded by MAX_REQUEST_LEN (payload <= 8 bytes here).
        let _ = out.push(CMD_SYNC);
        let command = self.command();
        let _ = out.push(command);
        if command & CMDFLAG_HAS_PAYLOAD != 0 {
            let _ = out.push(payload.len() as u8);
            let _ = out.extend_from_slice(&payload);
            let sum = xor_checksum(&out);
            let _ = out.push(sum);
        }
        out
    }

    /// Interprets a received command and its payload (the device side).
    pub fn parse(command: u8, payload: &[u8]) -> Result<Request, ProtocolError> {
        let need = |what: &'static str, expected: usize| {
            if payload.len() < expected {
                Err(ProtocolError::ShortPayload {
                    what,
                    len: payload.len(),
                    expected,
                })
            } else {
                Ok(())
            }
        };
        let u16_at = |i: usize| u16::from_le_bytes([payload[i], payload[i + 1]]);
        Ok(match command {
            cmd::STOP => Request::Stop,
            cmd::RESET => Request::Reset,
            cmd::SCAN => Request::Scan,
            cmd::FORCE_SCAN => Request::ForceScan,
            cmd::GET_DEVICE_INFO => Request::GetInfo,
            cmd::GET_DEVICE_HEALTH => Request::GetHealth,
            cmd::GET_SAMPLERATE => Request::GetSampleRate,
            cmd::EXPRESS_SCAN => {
                need("EXPRESS_SCAN", 5)?;
                Request::ExpressScan {
                    working_mode: payload[0],
                    working_flags: u16_at(1),
                    param: u16_at(3),
                }
            }
            cmd::GET_LIDAR_CONF => {
                need("GET_LIDAR_CONF", 4)?;
                let conf_type =
                    u32::from_le_bytes([payload[0], payload[1], payload[2], payload[3]]);
                let mode = (payload.len() >= 6).then(|| u16_at(4));
                Request::GetLidarConf { conf_type, mode }
            }
            cmd::SET_MOTOR_PWM => {
                need("SET_MOTOR_PWM", 2)?;
                Request::SetMotorPwm(u16_at(0))
            }
            cmd::HQ_MOTOR_SPEED_CTRL => {
                need("HQ_MOTOR_SPEED_CTRL", 2)?;
                Request::MotorSpeedRpm(u16_at(0))
            }
            cmd::GET_ACC_BOARD_FLAG => Request::GetAccBoardFlag,
            other => Request::Other {
                cmd: other,
                len: payload.len().min(255) as u8,
            },
        })
    }
}

/// How a response is sent: once, or repeated until the next command (scan data).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SendMode {
    /// One answer of `len` bytes.
    Single,
    /// Answers of `len` bytes each, until STOP (`SL_LIDAR_ANS_PKTFLAG_LOOP`).
    Loop,
}

/// A response descriptor (`sl_lidar_ans_header_t`): 0xA5 0x5A, 30-bit length with a 2-bit send mode,
/// data type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Descriptor {
    /// Length of one answer (30 bits).
    pub len: u32,
    /// Single or loop.
    pub mode: SendMode,
    /// One of [`ans`].
    pub data_type: u8,
}

impl Descriptor {
    /// What opens a standard scan: 5-byte samples ([`ans::MEASUREMENT`]) until the next command.
    pub const STANDARD_SCAN: Descriptor = Descriptor {
        len: SAMPLE_LEN as u32,
        mode: SendMode::Loop,
        data_type: ans::MEASUREMENT,
    };
    /// What opens an express scan: 84-byte legacy capsules ([`ans::MEASUREMENT_CAPSULED`]) until
    /// the next command.
    pub const EXPRESS_SCAN: Descriptor = Descriptor {
        len: CAPSULE_LEN as u32,
        mode: SendMode::Loop,
        data_type: ans::MEASUREMENT_CAPSULED,
    };

    /// Descriptor on the wire.
    pub fn encode(&self) -> [u8; DESCRIPTOR_LEN] {
        let mode = match self.mode {
            SendMode::Single => 0u32,
            SendMode::Loop => 1u32,
        };
        let word = (self.len & ANS_SIZE_MASK) | (mode << ANS_MODE_SHIFT);
        let w = word.to_le_bytes();
        [
            ANS_SYNC_1,
            ANS_SYNC_2,
            w[0],
            w[1],
            w[2],
            w[3],
            self.data_type,
        ]
    }

    /// Parses a descriptor.
    pub fn decode(b: &[u8; DESCRIPTOR_LEN]) -> Result<Descriptor, ProtocolError> {
        if b[0] != ANS_SYNC_1 || b[1] != ANS_SYNC_2 {
            return Err(ProtocolError::DescriptorSync {
                found: b[0],
                found2: b[1],
            });
        }
        Self::from_word(u32::from_le_bytes([b[2], b[3], b[4], b[5]]), b[6])
    }

    /// Builds a descriptor from its size word and data type.
    pub fn from_word(word: u32, data_type: u8) -> Result<Descriptor, ProtocolError> {
        let mode = match (word >> ANS_MODE_SHIFT) as u8 {
            0 => SendMode::Single,
            1 => SendMode::Loop,
            other => return Err(ProtocolError::DescriptorMode(other)),
        };
        Ok(Descriptor {
            len: word & ANS_SIZE_MASK,
            mode,
            data_type,
        })
    }
}

/// GET_INFO answer (`sl_lidar_response_device_info_t`, 20 bytes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DeviceInfo {
    /// Model id: major series in the high nibble (1 = A1), sub-model in the low one (0x18 = A1M8).
    pub model: u8,
    /// Firmware version, major in the high byte, minor in the low byte (0x011D = 1.29).
    pub firmware: u16,
    /// Hardware revision.
    pub hardware: u8,
    /// Serial number.
    pub serial: [u8; 16],
}

impl DeviceInfo {
    /// Length on the wire.
    pub const LEN: usize = 20;

    /// Answer payload.
    pub fn encode(&self) -> [u8; Self::LEN] {
        let mut b = [0u8; Self::LEN];
        b[0] = self.model;
        b[1..3].copy_from_slice(&self.firmware.to_le_bytes());
        b[3] = self.hardware;
        b[4..20].copy_from_slice(&self.serial);
        b
    }

    /// Parses the answer payload.
    pub fn decode(b: &[u8]) -> Result<DeviceInfo, ProtocolError> {
        if b.len() < Self::LEN {
            return Err(ProtocolError::ShortPayload {
                what: "GET_INFO answer",
                len: b.len(),
                expected: Self::LEN,
            });
        }
        let mut serial = [0u8; 16];
        serial.copy_from_slice(&b[4..20]);
        Ok(DeviceInfo {
            model: b[0],
            firmware: u16::from_le_bytes([b[1], b[2]]),
            hardware: b[3],
            serial,
        })
    }

    /// Whether the firmware answers GET_LIDAR_CONF (1.24 and later, `checkSupportConfigCommands`).
    pub fn supports_lidar_conf(&self) -> bool {
        self.firmware >= (1 << 8 | 24)
    }
}

/// GET_HEALTH answer (`sl_lidar_response_device_health_t`, 3 bytes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Health {
    /// One of [`status`].
    pub status: u8,
    /// Device-specific error code.
    pub error_code: u16,
}

impl Health {
    /// Length on the wire.
    pub const LEN: usize = 3;

    /// Answer payload.
    pub fn encode(&self) -> [u8; Self::LEN] {
        let e = self.error_code.to_le_bytes();
        [self.status, e[0], e[1]]
    }

    /// Parses the answer payload.
    pub fn decode(b: &[u8]) -> Result<Health, ProtocolError> {
        if b.len() < Self::LEN {
            return Err(ProtocolError::ShortPayload {
                what: "GET_HEALTH answer",
                len: b.len(),
                expected: Self::LEN,
            });
        }
        Ok(Health {
            status: b[0],
            error_code: u16::from_le_bytes([b[1], b[2]]),
        })
    }
}

/// GET_SAMPLERATE answer (`sl_lidar_response_sample_rate_t`, 4 bytes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SampleRate {
    /// Microseconds per sample in a standard scan.
    pub std_us: u16,
    /// Microseconds per sample in an express scan.
    pub express_us: u16,
}

impl SampleRate {
    /// Length on the wire.
    pub const LEN: usize = 4;

    /// Answer payload.
    pub fn encode(&self) -> [u8; Self::LEN] {
        let a = self.std_us.to_le_bytes();
        let b = self.express_us.to_le_bytes();
        [a[0], a[1], b[0], b[1]]
    }

    /// Parses the answer payload.
    pub fn decode(b: &[u8]) -> Result<SampleRate, ProtocolError> {
        if b.len() < Self::LEN {
            return Err(ProtocolError::ShortPayload {
                what: "GET_SAMPLERATE answer",
                len: b.len(),
                expected: Self::LEN,
            });
        }
        Ok(SampleRate {
            std_us: u16::from_le_bytes([b[0], b[1]]),
            express_us: u16::from_le_bytes([b[2], b[3]]),
        })
    }
}

/// One standard scan sample (`sl_lidar_response_measurement_node_t`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Sample {
    /// First sample of a new revolution.
    pub start: bool,
    /// Signal quality, 0-63.
    pub quality: u8,
    /// Clockwise angle in 1/64 degree, 15 bits.
    pub angle_q6: u16,
    /// Distance in 1/4 mm; 0 means no return.
    pub distance_q2: u16,
}

impl Sample {
    /// Sample on the wire: byte 0 = quality << 2 | !start << 1 | start; bytes 1-2 = angle_q6 << 1 |
    /// check bit; bytes 3-4 = distance_q2 (`SL_LIDAR_RESP_MEASUREMENT_*`, sl_lidar_cmd.h).
    pub fn encode(&self) -> [u8; SAMPLE_LEN] {
        let s = self.start as u8;
        let b0 = (self.quality & 0x3F) << 2 | (s ^ 1) << 1 | s;
        let a = ((self.angle_q6 & 0x7FFF) << 1 | 1).to_le_bytes();
        let d = self.distance_q2.to_le_bytes();
        [b0, a[0], a[1], d[0], d[1]]
    }

    /// Whether byte 0 holds a start flag and its inverse.
    #[inline]
    pub fn start_bits_ok(b0: u8) -> bool {
        ((b0 >> 1) ^ b0) & 1 == 1
    }

    /// Parses a sample, checking start bits, check bit and angle range.
    #[inline]
    pub fn decode(b: &[u8; SAMPLE_LEN]) -> Result<Sample, ProtocolError> {
        if !Self::start_bits_ok(b[0]) {
            return Err(ProtocolError::StartBits(b[0]));
        }
        if b[1] & 1 == 0 {
            return Err(ProtocolError::CheckBit(b[1]));
        }
        let angle_q6 = u16::from_le_bytes([b[1], b[2]]) >> 1;
        if u32::from(angle_q6) >= FULL_TURN_Q6 {
            return Err(ProtocolError::AngleRange(angle_q6));
        }
        Ok(Sample {
            start: b[0] & 1 == 1,
            quality: b[0] >> 2,
            angle_q6,
            distance_q2: u16::from_le_bytes([b[3], b[4]]),
        })
    }
}

/// One cabin of an express capsule (`sl_lidar_response_cabin_nodes_t`): two distances and their angle
/// compensations.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Cabin {
    /// Distances in mm, 14 bits each; 0 means no return.
    pub distance_mm: [u16; 2],
    /// Angle compensation in 1/8 degree, 6 bits each, subtracted from the interpolated angle.
    pub offset_q3: [u8; 2],
}

/// A legacy express capsule (`sl_lidar_response_capsule_measurement_nodes_t`, 84 bytes).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Capsule {
    /// First capsule after the scan started (`SL_LIDAR_RESP_MEASUREMENT_EXP_SYNCBIT`).
    pub start: bool,
    /// Clockwise angle of the capsule's first sample in 1/64 degree, 15 bits.
    pub start_angle_q6: u16,
    /// The 16 cabins, 32 samples.
    pub cabins: [Cabin; CABINS_PER_CAPSULE],
}

impl Capsule {
    /// Capsule on the wire. Byte 0 = 0xA << 4 | checksum low nibble, byte 1 = 0x5 << 4 | checksum
    /// high nibble, checksum = XOR of bytes 2..84 (`UnpackerHandler_CapsuleNode::onData`).
    pub fn encode(&self) -> [u8; CAPSULE_LEN] {
        let mut b = [0u8; CAPSULE_LEN];
        let word = (self.start_angle_q6 & 0x7FFF) | if self.start { EXP_START_BIT } else { 0 };
        b[2..4].copy_from_slice(&word.to_le_bytes());
        for (i, c) in self.cabins.iter().enumerate() {
            let o = 4 + 5 * i;
            // Distance in the top 14 bits, the offset's top 2 bits in the bottom 2 (`[distance_sync
            // flags]`, sl_lidar_cmd.h); the offsets' low nibbles share the fifth byte.
            let d1 = (c.distance_mm[0] & 0x3FFF) << 2 | u16::from((c.offset_q3[0] >> 4) & 0x3);
            let d2 = (c.distance_mm[1] & 0x3FFF) << 2 | u16::from((c.offset_q3[1] >> 4) & 0x3);
            b[o..o + 2].copy_from_slice(&d1.to_le_bytes());
            b[o + 2..o + 4].copy_from_slice(&d2.to_le_bytes());
            b[o + 4] = (c.offset_q3[0] & 0xF) | (c.offset_q3[1] & 0xF) << 4;
        }
        let sum = xor_checksum(&b[2..]);
        b[0] = EXP_SYNC_1 << 4 | (sum & 0xF);
        b[1] = EXP_SYNC_2 << 4 | (sum >> 4);
        b
    }

    /// Whether two bytes can start a capsule.
    #[inline]
    pub fn sync_ok(b0: u8, b1: Option<u8>) -> bool {
        b0 >> 4 == EXP_SYNC_1 && b1.is_none_or(|b| b >> 4 == EXP_SYNC_2)
    }

    /// Parses a capsule, checking the sync nibbles and the checksum.
    pub fn decode(b: &[u8; CAPSULE_LEN]) -> Result<Capsule, ProtocolError> {
        if !Self::sync_ok(b[0], Some(b[1])) {
            return Err(ProtocolError::CapsuleSync {
                hi0: b[0] >> 4,
                hi1: b[1] >> 4,
            });
        }
        let received = (b[0] & 0xF) | (b[1] & 0xF) << 4;
        let computed = xor_checksum(&b[2..]);
        if received != computed {
            return Err(ProtocolError::CapsuleChecksum { computed, received });
        }
        let word = u16::from_le_bytes([b[2], b[3]]);
        let mut cabins = [Cabin::default(); CABINS_PER_CAPSULE];
        for (i, c) in cabins.iter_mut().enumerate() {
            let o = 4 + 5 * i;
            let d1 = u16::from_le_bytes([b[o], b[o + 1]]);
            let d2 = u16::from_le_bytes([b[o + 2], b[o + 3]]);
            let off = b[o + 4];
            c.distance_mm = [d1 >> 2, d2 >> 2];
            c.offset_q3 = [
                (off & 0xF) | ((d1 & 0x3) as u8) << 4,
                (off >> 4) | ((d2 & 0x3) as u8) << 4,
            ];
        }
        Ok(Capsule {
            start: word & EXP_START_BIT != 0,
            start_angle_q6: word & 0x7FFF,
            cabins,
        })
    }
}

/// One decoded measurement, whatever the scan mode.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Measurement {
    /// First measurement of a new revolution.
    pub start: bool,
    /// Signal quality, 0-63 (express capsules carry none: 47 for a return, 0 without, as the SDK does).
    pub quality: u8,
    /// Clockwise angle in 1/64 degree, in [0, 23040).
    pub angle_q6: u16,
    /// Distance in 1/4 mm; 0 means no return.
    pub distance_q2: u32,
}

/// Quality the SDK reports for express samples with a return (`0x2F`, handler_capsules.cpp).
pub const EXPRESS_QUALITY: u8 = 0x2F;

/// Expands capsule `prev` into its 32 measurements, interpolating each sample's angle between
/// `prev.start_angle_q6` and `next_start_angle_q6` and subtracting its compensation (the legacy
/// express decoding of `UnpackerHandler_CapsuleNode::_onScanNodeCapsuleData`). A measurement is
/// flagged `start` when its interpolated angle is the first one past 0 degrees.
#[inline]
pub fn expand_capsule(prev: &Capsule, next_start_angle_q6: u16, mut out: impl FnMut(Measurement)) {
    const FULL_Q16: i64 = (360i64) << 16;
    let prev_q6 = i64::from(prev.start_angle_q6);
    let mut diff_q6 = i64::from(next_start_angle_q6) - prev_q6;
    if diff_q6 < 0 {
        diff_q6 += i64::from(FULL_TURN_Q6);
    }
    // q6 -> q16 is << 10; one of 32 samples is >> 5.
    let inc_q16 = diff_q6 << 5;
    let mut pos_q16 = prev_q6 << 10;
    for cabin in &prev.cabins {
        for k in 0..2 {
            let wrapped = pos_q16.rem_euclid(FULL_Q16);
            let start = inc_q16 > 0 && wrapped < inc_q16;
            // q3 -> q16 is << 13.
            let angle_q16 = pos_q16 - (i64::from(cabin.offset_q3[k]) << 13);
            let angle_q6 = (angle_q16 >> 10).rem_euclid(i64::from(FULL_TURN_Q6)) as u16;
            let d = cabin.distance_mm[k];
            out(Measurement {
                start,
                quality: if d != 0 { EXPRESS_QUALITY } else { 0 },
                angle_q6,
                distance_q2: u32::from(d) << 2,
            });
            pos_q16 += inc_q16;
        }
    }
}

/// Converts a device angle (clockwise, q6 degrees) to the laser frame (REP-103, counter-clockwise
/// radians in [0, 2 pi)).
#[inline]
pub fn q6_cw_to_ccw_rad(angle_q6: u16) -> f32 {
    let cw = u32::from(angle_q6) % FULL_TURN_Q6;
    let ccw = (FULL_TURN_Q6 - cw) % FULL_TURN_Q6;
    (ccw as f32) * (core::f32::consts::TAU / FULL_TURN_Q6 as f32)
}

/// Converts a laser-frame angle (counter-clockwise radians) to the device's clockwise q6 degrees.
#[inline]
pub fn ccw_rad_to_q6_cw(angle_rad: f32) -> u16 {
    let turns = (angle_rad / core::f32::consts::TAU).rem_euclid(1.0);
    let ccw = (turns * FULL_TURN_Q6 as f32).round() as u32 % FULL_TURN_Q6;
    ((FULL_TURN_Q6 - ccw) % FULL_TURN_Q6) as u16
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn cabin() -> impl Strategy<Value = Cabin> {
        (0u16..0x4000, 0u16..0x4000, 0u8..64, 0u8..64).prop_map(|(a, b, c, d)| Cabin {
            distance_mm: [a, b],
            offset_q3: [c, d],
        })
    }

    proptest! {
        #[test]
        fn sample_round_trips(start: bool, quality in 0u8..64, angle in 0u16..23040, dist: u16) {
            let s = Sample { start, quality, angle_q6: angle, distance_q2: dist };
            prop_assert_eq!(Sample::decode(&s.encode()), Ok(s));
        }

        #[test]
        fn capsule_round_trips(start: bool, angle in 0u16..23040,
                               cabins in proptest::array::uniform16(cabin())) {
            let c = Capsule { start, start_angle_q6: angle, cabins };
            prop_assert_eq!(Capsule::decode(&c.encode()), Ok(c));
        }

        #[test]
        fn descriptor_round_trips(len in 0u32..0x4000_0000, lp: bool, ty: u8) {
            let d = Descriptor { len, mode: if lp { SendMode::Loop } else { SendMode::Single }, data_type: ty };
            prop_assert_eq!(Descriptor::decode(&d.encode()), Ok(d));
        }

        #[test]
        fn request_round_trips(which in 0usize..12, a: u32, b: u16, c: u16, m: u8, has_mode: bool) {
            let r = match which {
                0 => Request::Stop, 1 => Request::Reset, 2 => Request::Scan, 3 => Request::ForceScan,
                4 => Request::ExpressScan { working_mode: m, working_flags: b, param: c },
                5 => Request::GetInfo, 6 => Request::GetHealth, 7 => Request::GetSampleRate,
                8 => Request::GetLidarConf { conf_type: a, mode: has_mode.then_some(b) },
                9 => Request::SetMotorPwm(b), 10 => Request::GetAccBoardFlag,
                _ => Request::MotorSpeedRpm(c),
            };
            let bytes = r.encode();
            prop_assert_eq!(bytes[0], CMD_SYNC);
            let payload: &[u8] = if bytes[1] & CMDFLAG_HAS_PAYLOAD != 0 {
                let n = bytes[2] as usize;
                prop_assert_eq!(bytes.len(), n + 4);
                prop_assert_eq!(xor_checksum(&bytes), 0, "checksum makes the XOR of all bytes zero");
                &bytes[3..3 + n]
            } else {
                prop_assert_eq!(bytes.len(), 2);
                &[]
            };
            prop_assert_eq!(Request::parse(bytes[1], payload), Ok(r));
        }

        #[test]
        fn info_health_rate_round_trip(model: u8, fw: u16, hw: u8, serial: [u8; 16], st: u8, code: u16, a: u16, b: u16) {
            let i = DeviceInfo { model, firmware: fw, hardware: hw, serial };
            prop_assert_eq!(DeviceInfo::decode(&i.encode()), Ok(i));
            let h = Health { status: st, error_code: code };
            prop_assert_eq!(Health::decode(&h.encode()), Ok(h));
            let r = SampleRate { std_us: a, express_us: b };
            prop_assert_eq!(SampleRate::decode(&r.encode()), Ok(r));
        }

        #[test]
        fn angle_conversion_round_trips(q6 in 0u16..23040) {
            prop_assert_eq!(ccw_rad_to_q6_cw(q6_cw_to_ccw_rad(q6)), q6);
        }
    }

    #[test]
    fn express_interpolation_spreads_samples_evenly() {
        let c = Capsule {
            start: false,
            start_angle_q6: 100 * 64,
            cabins: [Cabin {
                distance_mm: [1000, 2000],
                offset_q3: [0, 8],
            }; 16],
        };
        let mut got = heapless::Vec::<Measurement, 32>::new();
        expand_capsule(&c, 132 * 64, |m| {
            let _ = got.push(m);
        });
        assert_eq!(got.len(), 32);
        // 32 degrees over 32 samples: one degree apart; odd samples are compensated by 8/8 = 1 degree.
        for (i, m) in got.iter().enumerate() {
            let expected = (100 + i as u16) * 64 - if i % 2 == 1 { 64 } else { 0 };
            assert_eq!(m.angle_q6, expected, "sample {i}");
            assert!(!m.start);
        }
        assert_eq!(got[1].distance_q2, 8000);
    }

    #[test]
    fn express_flags_the_sample_past_zero() {
        let c = Capsule {
            start: false,
            start_angle_q6: 350 * 64,
            cabins: [Cabin::default(); 16],
        };
        let mut starts = heapless::Vec::<usize, 32>::new();
        let mut i = 0;
        expand_capsule(&c, 14 * 64, |m| {
            if m.start {
                let _ = starts.push(i);
            }
            i += 1;
        });
        // 24 degrees over 32 samples: 0.75 degree apart; sample 14 is at 360.5 degrees.
        assert_eq!(starts.as_slice(), &[14]);
    }
}
