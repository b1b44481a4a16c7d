//! The host-side RPLIDAR driver on `serialport`.
//!
//! [`Rplidar`] is the synchronous device: open at 115200 baud, stop, reset, info, health, scan modes,
//! motor, start a scan, read measurements with a deadline. [`LidarDriver`] runs it on its own thread:
//! it assembles full revolutions on the start flag, timestamps them, estimates the scan rate and
//! hands the latest revolution to the caller without allocating; on unplug, read timeouts or
//! repeated errors it reports, backs off and reconnects. No call blocks the caller longer than the
//! timeout it passes.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use serialport::{ClearBuffer, SerialPort, TTYPort};
use sonic_models::scan::{Scan, ScanPoint};
use thiserror::Error;
use tracing::{debug, info, warn};

use super::decoder::{Decoder, DecoderStats, Event};
use super::protocol::{
    DeviceInfo, FULL_TURN_Q6, Health, Measurement, ProtocolError, Request, SampleRate, ans, conf,
    q6_cw_to_ccw_rad, status,
};
use crate::serial::{self, Backoff, SerialError, out_of_range};
use crate::worker::{Shared, Worker};

/// Which scan the driver starts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScanMode {
    /// SCAN: 5-byte samples with quality (A1: 2000 samples/s).
    Standard,
    /// EXPRESS_SCAN, legacy capsules (A1: 4000 samples/s); falls back to standard on firmware
    /// older than 1.17.
    #[default]
    Express,
}

/// How the motor is switched on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MotorControl {
    /// The A1's USB adapter wires MOTOCTL to DTR, inverted: DTR cleared = motor on
    /// (`setMotorSpeed`, sl_lidar_driver.cpp).
    #[default]
    Dtr,
    /// SET_MOTOR_PWM (0xF0) with this duty for models with an accessory board (A2/A3).
    Pwm(u16),
    /// Leave the motor alone (it is powered externally).
    None,
}

/// Driver settings. The defaults are those of an RPLIDAR A1 on `/dev/rplidar` (the udev link).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LidarConfig {
    /// Serial device (`/dev/ttyUSB0`, or the udev symlink).
    pub port: PathBuf,
    /// Baud rate; the A1 talks at 115200.
    pub baud_rate: u32,
    /// Scan to start.
    pub mode: ScanMode,
    /// Motor switch.
    pub motor: MotorControl,
    /// Reset the device on every connect (clears a protection stop).
    pub reset_on_connect: bool,
    /// Wait after RESET before talking to the device again.
    pub reset_settle_s: f64,
    /// Longest wait for an answer to a request.
    pub answer_timeout_s: f64,
    /// Reconnect when no measurement arrives for this long while scanning.
    pub stall_timeout_s: f64,
    /// Reconnect when this many decode errors happen within one second.
    pub max_errors_per_s: u64,
    /// First reconnect delay; doubles on each failure up to `backoff_max_s`.
    pub backoff_min_s: f64,
    /// Longest reconnect delay.
    pub backoff_max_s: f64,
}

impl Default for LidarConfig {
    fn default() -> Self {
        Self {
            port: PathBuf::from("/dev/rplidar"),
            baud_rate: 115_200,
            mode: ScanMode::Express,
            motor: MotorControl::Dtr,
            reset_on_connect: true,
            reset_settle_s: 0.5,
            answer_timeout_s: 1.0,
            stall_timeout_s: 1.0,
            max_errors_per_s: 200,
            backoff_min_s: 0.05,
            backoff_max_s: 2.0,
        }
    }
}

impl LidarConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), LidarError> {
        let bad = |field: &'static str, value: String, expected: &'static str| {
            Err(LidarError::Config {
                field,
                value,
                expected,
            })
        };
        if self.baud_rate == 0 {
            return bad("baud_rate", "0".into(), "a positive baud rate (115200)");
        }
        let times = out_of_range(&[
            ("reset_settle_s", self.reset_settle_s, 0.0, 60.0),
            ("answer_timeout_s", self.answer_timeout_s, 1e-3, 60.0),
            ("stall_timeout_s", self.stall_timeout_s, 1e-3, 60.0),
            ("backoff_min_s", self.backoff_min_s, 1e-3, 60.0),
            (
                "backoff_max_s",
                self.backoff_max_s,
                self.backoff_min_s,
                60.0,
            ),
        ]);
        match times {
            Some((field, v)) => bad(field, v.to_string(), "seconds in [min, 60]"),
            None => Ok(()),
        }
    }
}

/// Everything that can go wrong talking to the device.
#[derive(Clone, Debug, Error, PartialEq)]
pub enum LidarError {
    /// The port could not be opened, or a read or write failed (unplugged, hung up).
    #[error(transparent)]
    Serial(#[from] SerialError),
    /// The device did not answer a request in time.
    #[error("no {what} answer (data type {data_type:#04x}) within {timeout_ms} ms")]
    NoAnswer {
        /// The request.
        what: &'static str,
        /// Expected answer type.
        data_type: u8,
        /// How long the driver waited.
        timeout_ms: u64,
    },
    /// An answer was malformed.
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
    /// The device reports an error state that a reset did not clear.
    #[error(
        "device health is {status} (0 ok, 1 warning, 2 error), error code {error_code:#06x}, \
         still after a reset; refusing to scan"
    )]
    DeviceFault {
        /// Health status.
        status: u8,
        /// Device error code.
        error_code: u16,
    },
    /// A GET_LIDAR_CONF answer was for another entry than the one asked.
    #[error("GET_LIDAR_CONF answer is for entry {got:#x}, expected {expected:#x}")]
    ConfMismatch {
        /// Entry asked.
        expected: u32,
        /// Entry answered.
        got: u32,
    },
    /// No measurement for too long while scanning.
    #[error("no measurement for {ms} ms while scanning (limit {limit_ms} ms)")]
    Stalled {
        /// Time since the last measurement.
        ms: u64,
        /// Configured limit.
        limit_ms: u64,
    },
    /// Too many decode errors.
    #[error("{errors} decode errors within one second (limit {limit})")]
    TooManyErrors {
        /// Errors in the last second.
        errors: u64,
        /// Configured limit.
        limit: u64,
    },
    /// No new revolution within the caller's timeout.
    #[error("no new revolution within {timeout_ms} ms (link {state:?})")]
    Timeout {
        /// The caller's timeout.
        timeout_ms: u64,
        /// What the driver thread was doing.
        state: LinkState,
    },
    /// A config field is out of range.
    #[error("lidar config {field} = {value}: expected {expected}")]
    Config {
        /// The field.
        field: &'static str,
        /// Its value.
        value: String,
        /// What is allowed.
        expected: &'static str,
    },
    /// The driver thread is gone.
    #[error("the lidar driver thread has stopped")]
    Stopped,
}

/// Seconds on CLOCK_MONOTONIC: the clock of every stamp the drivers write, shared with the daemon.
pub fn monotonic_s() -> f64 {
    clock_s(libc::CLOCK_MONOTONIC)
}

/// CPU seconds the calling thread has used (CLOCK_THREAD_CPUTIME_ID).
pub fn thread_cpu_s() -> f64 {
    clock_s(libc::CLOCK_THREAD_CPUTIME_ID)
}

fn clock_s(clock: libc::clockid_t) -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; both clocks exist on every Linux.
    let rc = unsafe { libc::clock_gettime(clock, &mut ts) };
    if rc != 0 {
        return 0.0;
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// One scan mode as GET_LIDAR_CONF describes it.
#[derive(Clone, Debug, PartialEq)]
pub struct ScanModeInfo {
    /// Mode id.
    pub id: u16,
    /// Microseconds per sample.
    pub us_per_sample: f32,
    /// Maximum distance, metres.
    pub max_distance_m: f32,
    /// Answer type it streams ([`ans::MEASUREMENT`], [`ans::MEASUREMENT_CAPSULED`], ...).
    pub answer_type: u8,
    /// Name ("Standard", "Express", ...).
    pub name: heapless::String<32>,
}

/// The synchronous device on an open port.
pub struct Rplidar {
    port: TTYPort,
    decoder: Decoder,
    buf: [u8; 4096],
    answer_timeout: Duration,
    baud_rate: u32,
}

impl Rplidar {
    /// Opens `path` at `baud_rate` (8N1, no flow control) and flushes what is pending.
    pub fn open(
        path: &std::path::Path,
        baud_rate: u32,
        answer_timeout: Duration,
    ) -> Result<Self, LidarError> {
        let port = serial::open(path, baud_rate, Duration::from_millis(20))?;
        Ok(Self {
            port,
            decoder: Decoder::new(),
            buf: [0; 4096],
            answer_timeout,
            baud_rate,
        })
    }

    /// Decoder counters of this connection.
    pub fn decoder_stats(&self) -> DecoderStats {
        self.decoder.stats()
    }

    fn send(&mut self, r: &Request) -> Result<(), LidarError> {
        // A new command ends whatever the decoder was in the middle of (`exitLoopMode` in the SDK).
        self.decoder.reset();
        serial::write(&mut self.port, &r.encode(), "sending a request")?;
        Ok(())
    }

    /// STOP, then drops whatever the device still had in flight.
    pub fn stop(&mut self) -> Result<(), LidarError> {
        self.send(&Request::Stop)?;
        // The A1 needs about 1 ms to leave the scanning state (protocol document); give it 5.
        std::thread::sleep(Duration::from_millis(5));
        let _ = self.port.clear(ClearBuffer::Input);
        self.decoder.reset();
        Ok(())
    }

    /// RESET, waits `settle`, and drops the banner the device prints.
    pub fn reset(&mut self, settle: Duration) -> Result<(), LidarError> {
        self.send(&Request::Reset)?;
        let until = Instant::now() + settle;
        // Read rather than sleep so that the banner does not sit in the kernel buffer.
        while Instant::now() < until {
            serial::read(&mut self.port, &mut self.buf, "waiting for the reset")?;
        }
        let _ = self.port.clear(ClearBuffer::Input);
        self.decoder.reset();
        Ok(())
    }

    /// Sends `r` and waits for a single answer of `data_type`, copying its payload into `out`.
    fn query(
        &mut self,
        r: &Request,
        what: &'static str,
        data_type: u8,
        out: &mut [u8],
    ) -> Result<usize, LidarError> {
        self.send(r)?;
        let deadline = Instant::now() + self.answer_timeout;
        loop {
            let n = serial::read(&mut self.port, &mut self.buf, "waiting for an answer")?;
            let mut got = None;
            let (decoder, buf) = (&mut self.decoder, &self.buf[..n]);
            decoder.feed(buf, |e| {
                if let Event::Response {
                    data_type: t,
                    payload,
                } = e
                    && t == data_type
                    && got.is_none()
                {
                    let k = payload.len().min(out.len());
                    out[..k].copy_from_slice(&payload[..k]);
                    got = Some(k);
                }
            });
            if let Some(k) = got {
                return Ok(k);
            }
            if Instant::now() >= deadline {
                return Err(LidarError::NoAnswer {
                    what,
                    data_type,
                    timeout_ms: self.answer_timeout.as_millis() as u64,
                });
            }
        }
    }

    /// GET_INFO.
    pub fn info(&mut self) -> Result<DeviceInfo, LidarError> {
        let mut b = [0u8; DeviceInfo::LEN];
        let n = self.query(&Request::GetInfo, "GET_INFO", ans::DEVINFO, &mut b)?;
        Ok(DeviceInfo::decode(&b[..n])?)
    }

    /// GET_HEALTH.
    pub fn health(&mut self) -> Result<Health, LidarError> {
        let mut b = [0u8; Health::LEN];
        let n = self.query(&Request::GetHealth, "GET_HEALTH", ans::DEVHEALTH, &mut b)?;
        Ok(Health::decode(&b[..n])?)
    }

    /// GET_SAMPLERATE.
    pub fn sample_rate(&mut self) -> Result<SampleRate, LidarError> {
        let mut b = [0u8; SampleRate::LEN];
        let n = self.query(
            &Request::GetSampleRate,
            "GET_SAMPLERATE",
            ans::SAMPLE_RATE,
            &mut b,
        )?;
        Ok(SampleRate::decode(&b[..n])?)
    }

    /// GET_LIDAR_CONF of `conf_type` (for mode `mode`); copies the value (after the echoed type)
    /// into `out` and returns its length.
    pub fn lidar_conf(
        &mut self,
        conf_type: u32,
        mode: Option<u16>,
        out: &mut [u8],
    ) -> Result<usize, LidarError> {
        let mut b = [0u8; 64];
        let r = Request::GetLidarConf { conf_type, mode };
        let n = self.query(&r, "GET_LIDAR_CONF", ans::GET_LIDAR_CONF, &mut b)?;
        if n < 4 {
            return Err(ProtocolError::ShortPayload {
                what: "GET_LIDAR_CONF answer",
                len: n,
                expected: 4,
            }
            .into());
        }
        let got = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        if got != conf_type {
            return Err(LidarError::ConfMismatch {
                expected: conf_type,
                got,
            });
        }
        let k = (n - 4).min(out.len());
        out[..k].copy_from_slice(&b[4..4 + k]);
        Ok(k)
    }

    fn conf_u32(
        &mut self,
        conf_type: u32,
        mode: Option<u16>,
        width: usize,
    ) -> Result<u32, LidarError> {
        let mut v = [0u8; 4];
        let n = self.lidar_conf(conf_type, mode, &mut v)?;
        if n < width {
            return Err(ProtocolError::ShortPayload {
                what: "GET_LIDAR_CONF value",
                len: n,
                expected: width,
            }
            .into());
        }
        Ok(u32::from_le_bytes(v))
    }

    /// The recommended scan mode (GET_LIDAR_CONF SCAN_MODE_TYPICAL).
    pub fn typical_mode(&mut self) -> Result<u16, LidarError> {
        Ok(self.conf_u32(conf::SCAN_MODE_TYPICAL, None, 2)? as u16)
    }

    /// Every scan mode the device offers (firmware 1.24 and later).
    pub fn scan_modes(&mut self) -> Result<heapless::Vec<ScanModeInfo, 8>, LidarError> {
        let count = self.conf_u32(conf::SCAN_MODE_COUNT, None, 2)? as u16;
        let mut modes = heapless::Vec::new();
        for id in 0..count.min(8) {
            let us = self.conf_u32(conf::SCAN_MODE_US_PER_SAMPLE, Some(id), 4)?;
            let dist = self.conf_u32(conf::SCAN_MODE_MAX_DISTANCE, Some(id), 4)?;
            let ty = self.conf_u32(conf::SCAN_MODE_ANS_TYPE, Some(id), 1)? as u8;
            let mut raw = [0u8; 32];
            let n = self.lidar_conf(conf::SCAN_MODE_NAME, Some(id), &mut raw)?;
            let end = raw[..n].iter().position(|&c| c == 0).unwrap_or(n);
            let mut name = heapless::String::new();
            for &c in &raw[..end] {
                let _ = name.push(if c.is_ascii_graphic() { c as char } else { '?' });
            }
            let _ = modes.push(ScanModeInfo {
                id,
                // q8 fixed point (`getLidarSampleDuration`, `getMaxDistance`).
                us_per_sample: us as f32 / 256.0,
                max_distance_m: (dist >> 8) as f32,
                answer_type: ty,
                name,
            });
        }
        Ok(modes)
    }

    /// Switches the motor. Modem-line calls fail on a pty (the emulator); that is logged, not fatal.
    pub fn set_motor(&mut self, control: MotorControl, on: bool) -> Result<(), LidarError> {
        match control {
            MotorControl::Dtr => {
                if let Err(e) = self.port.write_data_terminal_ready(!on) {
                    debug!(error = %e, "DTR not supported on this port (a pty?); motor left as is");
                }
            }
            MotorControl::Pwm(pwm) => {
                self.send(&Request::SetMotorPwm(if on { pwm } else { 0 }))?;
            }
            MotorControl::None => {}
        }
        Ok(())
    }

    /// Starts a scan and waits for its loop descriptor.
    pub fn start_scan(&mut self, mode: ScanMode) -> Result<(), LidarError> {
        let (r, want) = match mode {
            ScanMode::Standard => (Request::Scan, ans::MEASUREMENT),
            ScanMode::Express => (
                Request::ExpressScan {
                    working_mode: 0,
                    working_flags: 0,
                    param: 0,
                },
                ans::MEASUREMENT_CAPSULED,
            ),
        };
        self.send(&r)?;
        let deadline = Instant::now() + self.answer_timeout;
        while !self.decoder.streaming() {
            let n = serial::read(
                &mut self.port,
                &mut self.buf,
                "waiting for the scan descriptor",
            )?;
            // Measurements that arrive with the descriptor are dropped: the first revolution is
            // partial anyway.
            self.decoder.feed(&self.buf[..n], |_| {});
            if Instant::now() >= deadline {
                return Err(LidarError::NoAnswer {
                    what: "scan start",
                    data_type: want,
                    timeout_ms: self.answer_timeout.as_millis() as u64,
                });
            }
        }
        Ok(())
    }

    /// One read (waiting at most until `deadline`), feeding every measurement to `on_measurement`
    /// with the time the read returned. Returns the bytes read.
    pub fn read_measurements(
        &mut self,
        deadline: Instant,
        mut on_measurement: impl FnMut(Measurement),
    ) -> Result<usize, LidarError> {
        let wait = deadline.saturating_duration_since(Instant::now());
        let _ = self.port.set_timeout(wait.max(Duration::from_millis(1)));
        let n = serial::read(&mut self.port, &mut self.buf, "reading scan data")?;
        self.decoder.feed(&self.buf[..n], |e| {
            if let Event::Measurement(m) = e {
                on_measurement(m);
            }
        });
        Ok(n)
    }

    /// Seconds one byte takes on the wire (10 bits at the baud rate).
    pub fn byte_time_s(&self) -> f64 {
        10.0 / f64::from(self.baud_rate)
    }
}

/// What the driver thread is doing.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum LinkState {
    /// Opening the port and probing the device.
    #[default]
    Connecting,
    /// Streaming revolutions.
    Streaming,
    /// Waiting before the next connect after a failure.
    Backoff,
    /// Stopped.
    Stopped,
}

/// What the driver has done, for health monitoring.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LidarStatus {
    /// Current state.
    pub state: LinkState,
    /// Successful connects (scan started).
    pub connects: u64,
    /// Failed connects or broken links.
    pub failures: u64,
    /// Revolutions published.
    pub revolutions: u64,
    /// Estimated revolutions per second.
    pub scan_rate_hz: f64,
    /// Decoder counters summed over every connection.
    pub decoder: DecoderStats,
    /// Points dropped because a revolution exceeded the scan capacity.
    pub overflow_points: u64,
    /// Measurements dropped as implausible (an angle off the sweep: misframed after line noise).
    pub rejected_points: u64,
    /// The most recent error.
    pub last_error: Option<LidarError>,
    /// The device, once probed.
    pub info: Option<DeviceInfo>,
    /// CPU seconds the driver thread has used.
    pub thread_cpu_s: f64,
}

/// About the revolution [`LidarDriver::next_scan`] returned.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScanMeta {
    /// Sequence number of the revolution (1 for the first).
    pub seq: u64,
    /// Revolutions published since the previous call but never returned (the caller was slow).
    pub skipped: u64,
    /// Estimated revolutions per second.
    pub scan_rate_hz: f64,
}

#[derive(Default)]
struct Inner {
    latest: Scan,
    seq: u64,
    status: LidarStatus,
}

/// The threaded driver: spawn it, then take revolutions with [`LidarDriver::next_scan`].
pub struct LidarDriver {
    worker: Worker<Inner>,
    last_seq: u64,
}

/// A revolution needs at least this many points before a start flag or an angle wrap ends it:
/// guards against a start flag and the wrap a few samples apart splitting one revolution twice.
const MIN_POINTS_PER_REVOLUTION: usize = 16;

impl LidarDriver {
    /// Validates `config` and starts the driver thread (which connects in the background).
    pub fn spawn(config: LidarConfig) -> Result<LidarDriver, LidarError> {
        config.validate()?;
        let worker = Worker::spawn("rplidar", Inner::default(), move |shared| {
            run(config, &shared)
        })
        .map_err(|e| SerialError::io("starting the driver thread", &e))?;
        Ok(LidarDriver {
            worker,
            last_seq: 0,
        })
    }

    /// Waits at most `timeout` for a revolution newer than the last one returned and copies it
    /// into `out` (no allocation).
    pub fn next_scan(&mut self, out: &mut Scan, timeout: Duration) -> Result<ScanMeta, LidarError> {
        let deadline = Instant::now() + timeout;
        let shared = self.worker.shared();
        let mut g = shared.lock();
        while g.seq == self.last_seq {
            if g.status.state == LinkState::Stopped {
                return Err(LidarError::Stopped);
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(LidarError::Timeout {
                    timeout_ms: timeout.as_millis() as u64,
                    state: g.status.state,
                });
            }
            g = shared.wait(g, left);
        }
        out.stamp_s = g.latest.stamp_s;
        out.points.clear();
        // Same capacity on both sides: cannot fail.
        let _ = out.points.extend_from_slice(&g.latest.points);
        let meta = ScanMeta {
            seq: g.seq,
            skipped: g.seq - self.last_seq - 1,
            scan_rate_hz: g.status.scan_rate_hz,
        };
        self.last_seq = g.seq;
        Ok(meta)
    }

    /// A snapshot of the driver's status.
    pub fn status(&self) -> LidarStatus {
        self.worker.shared().lock().status.clone()
    }
}

fn secs(s: f64) -> Duration {
    Duration::from_secs_f64(s.max(0.0))
}

fn run(config: LidarConfig, shared: &Shared<Inner>) {
    let mut backoff = Backoff::new(config.backoff_min_s, config.backoff_max_s);
    let mut totals = DecoderStats::default();
    while !shared.stopping() {
        shared.lock().status.state = LinkState::Connecting;
        let mut streamed = false;
        let result = session(&config, shared, &mut totals, &mut streamed);
        if shared.stopping() {
            break;
        }
        if streamed {
            backoff.reset();
        }
        if let Err(e) = result {
            warn!(error = %e, backoff_s = backoff.delay_s(), "lidar link failed; reconnecting");
            let mut g = shared.lock();
            g.status.failures += 1;
            g.status.last_error = Some(e);
            g.status.state = LinkState::Backoff;
        }
        backoff.wait(shared);
    }
    shared.lock().status.state = LinkState::Stopped;
    shared.notify();
}

fn add_stats(a: &mut DecoderStats, b: &DecoderStats) {
    a.bytes += b.bytes;
    a.responses += b.responses;
    a.streams += b.streams;
    a.measurements += b.measurements;
    a.capsules += b.capsules;
    a.garbage_bytes += b.garbage_bytes;
    a.bad_descriptors += b.bad_descriptors;
    a.bad_start_bits += b.bad_start_bits;
    a.bad_check_bits += b.bad_check_bits;
    a.bad_angles += b.bad_angles;
    a.bad_capsule_sync += b.bad_capsule_sync;
    a.bad_checksums += b.bad_checksums;
    a.truncated += b.truncated;
}

/// Builds revolutions from measurements.
struct Assembler {
    cur: Scan,
    started: bool,
    prev_angle_q6: Option<u16>,
    rejected_in_a_row: u32,
    overflow: u64,
    rejected: u64,
}

/// Largest clockwise step between consecutive samples that is still plausible: a few lost samples
/// (dropped bytes) stay well below it; a misframed sample after line noise has a random angle.
const MAX_STEP_Q6: u32 = 15 * 64;
/// Backward steps this small are angle jitter, not misframing.
const MAX_BACKSTEP_Q6: u32 = 5 * 64;
/// After this many implausible samples in a row, the previous angle was the odd one: re-anchor.
const MAX_REJECTED_IN_A_ROW: u32 = 3;

impl Assembler {
    /// Whether `m` continues the sweep. The standard sample's framing is weak (two check bits), so
    /// after line noise a misframed sample can slip through with a random angle and start flag; it
    /// must neither split the revolution nor land in it.
    fn plausible(&mut self, m: &Measurement) -> bool {
        let Some(p) = self.prev_angle_q6 else {
            return true;
        };
        let step = (u32::from(m.angle_q6) + FULL_TURN_Q6 - u32::from(p)) % FULL_TURN_Q6;
        if step <= MAX_STEP_Q6 || step >= FULL_TURN_Q6 - MAX_BACKSTEP_Q6 {
            self.rejected_in_a_row = 0;
            return true;
        }
        self.rejected_in_a_row += 1;
        if self.rejected_in_a_row > MAX_REJECTED_IN_A_ROW {
            self.rejected_in_a_row = 0;
            return true;
        }
        false
    }

    /// Whether `m` begins a new revolution: its start flag, or the angle wrapping past 0 when a
    /// start flag was lost.
    fn boundary(&self, m: &Measurement) -> bool {
        // Clockwise angles grow; a drop of more than half a turn is the wrap past 0.
        let wrapped = self
            .prev_angle_q6
            .is_some_and(|p| u32::from(p) > u32::from(m.angle_q6) + 180 * 64);
        m.start || wrapped
    }
}

fn session(
    config: &LidarConfig,
    shared: &Shared<Inner>,
    totals: &mut DecoderStats,
    streamed: &mut bool,
) -> Result<(), LidarError> {
    let mut dev = Rplidar::open(
        &config.port,
        config.baud_rate,
        secs(config.answer_timeout_s),
    )?;
    let result = stream(config, shared, &mut dev, streamed, totals);
    let s = dev.decoder_stats();
    add_stats(totals, &s);
    shared.lock().status.decoder = *totals;
    // Best effort: leave the device quiet and the motor off.
    if shared.stopping() {
        let _ = dev.stop();
        let _ = dev.set_motor(config.motor, false);
    }
    result
}

fn stream(
    config: &LidarConfig,
    shared: &Shared<Inner>,
    dev: &mut Rplidar,
    streamed: &mut bool,
    totals: &DecoderStats,
) -> Result<(), LidarError> {
    dev.stop()?;
    if config.reset_on_connect {
        dev.reset(secs(config.reset_settle_s))?;
    }
    let info = dev.info()?;
    let mut health = dev.health()?;
    if health.status == status::ERROR {
        warn!(
            code = health.error_code,
            "device reports an error state; resetting"
        );
        dev.reset(secs(config.reset_settle_s))?;
        health = dev.health()?;
        if health.status == status::ERROR {
            return Err(LidarError::DeviceFault {
                status: health.status,
                error_code: health.error_code,
            });
        }
    }
    if health.status == status::WARNING {
        warn!(code = health.error_code, "device reports a warning");
    }
    // Express needs firmware 1.17 (`SL_LIDAR_CMD_EXPRESS_SCAN`, sl_lidar_cmd.h).
    let mode = match config.mode {
        ScanMode::Express if info.firmware < (1 << 8 | 17) => ScanMode::Standard,
        m => m,
    };
    let us_per_sample = match dev.sample_rate() {
        Ok(r) if mode == ScanMode::Express => f64::from(r.express_us),
        Ok(r) => f64::from(r.std_us),
        Err(_) => 476.0, // the SDK's legacy default (`_getLegacySampleDuration_uS`)
    };
    dev.set_motor(config.motor, true)?;
    dev.start_scan(mode)?;
    info!(
        model = info.model,
        firmware = info.firmware,
        ?mode,
        "lidar scanning"
    );
    {
        let mut g = shared.lock();
        g.status.connects += 1;
        g.status.info = Some(info);
        g.status.state = LinkState::Streaming;
    }
    // Samples reach the host this long after they were measured: one sample duration, and in
    // express mode two capsules (a capsule is expanded when its successor arrives).
    let mode_delay_s = us_per_sample
        * 1e-6
        * match mode {
            ScanMode::Standard => 1.0,
            ScanMode::Express => 64.0,
        };
    let mut asm = Assembler {
        cur: Scan::default(),
        started: false,
        prev_angle_q6: None,
        rejected_in_a_row: 0,
        overflow: 0,
        rejected: 0,
    };
    let mut last_measurement = Instant::now();
    let mut window_start = Instant::now();
    let mut window_errors_base = dev.decoder_stats().errors();
    let mut prev_stamp: Option<f64> = None;
    let mut rate_hz = 0.0f64;
    let stall = secs(config.stall_timeout_s);
    while !shared.stopping() {
        let deadline = Instant::now() + Duration::from_millis(50);
        let mut got = false;
        let mut published = false;
        let n = dev.read_measurements(deadline, |m| {
            got = true;
            if !asm.plausible(&m) {
                asm.rejected += 1;
                return;
            }
            let boundary = asm.boundary(&m)
                && (asm.cur.points.len() >= MIN_POINTS_PER_REVOLUTION || !asm.started);
            if boundary {
                if asm.started && !asm.cur.points.is_empty() {
                    publish(shared, &mut asm, &mut prev_stamp, &mut rate_hz);
                    published = true;
                }
                asm.started = true;
                asm.cur.points.clear();
                asm.cur.stamp_s = f64::NAN;
            }
            asm.prev_angle_q6 = Some(m.angle_q6);
            if !asm.started {
                return;
            }
            let p = ScanPoint {
                angle_rad: q6_cw_to_ccw_rad(m.angle_q6),
                range_m: m.distance_q2 as f32 / 4000.0,
                quality: m.quality,
            };
            if asm.cur.points.push(p).is_err() {
                asm.overflow += 1;
            }
        })?;
        // Stamp a revolution that began in this read: the read returned now, after `n` bytes on
        // the wire and the mode's pipeline delay.
        if asm.started && asm.cur.stamp_s.is_nan() && !asm.cur.points.is_empty() {
            asm.cur.stamp_s = monotonic_s() - n as f64 * dev.byte_time_s() - mode_delay_s;
        }
        if published {
            *streamed = true;
            let mut total = *totals;
            add_stats(&mut total, &dev.decoder_stats());
            let mut g = shared.lock();
            g.status.decoder = total;
            g.status.rejected_points = asm.rejected;
            drop(g);
            shared.notify();
        }
        let now = Instant::now();
        if got {
            last_measurement = now;
        } else if now.duration_since(last_measurement) > stall {
            return Err(LidarError::Stalled {
                ms: now.duration_since(last_measurement).as_millis() as u64,
                limit_ms: stall.as_millis() as u64,
            });
        }
        if now.duration_since(window_start) >= Duration::from_secs(1) {
            let current = dev.decoder_stats();
            let errors = current.errors() - window_errors_base;
            let mut total = *totals;
            add_stats(&mut total, &current);
            let mut g = shared.lock();
            g.status.decoder = total;
            g.status.thread_cpu_s = thread_cpu_s();
            g.status.overflow_points = asm.overflow;
            g.status.rejected_points = asm.rejected;
            drop(g);
            if errors > config.max_errors_per_s {
                return Err(LidarError::TooManyErrors {
                    errors,
                    limit: config.max_errors_per_s,
                });
            }
            window_start = now;
            window_errors_base = current.errors();
        }
    }
    Ok(())
}

/// Hands the finished revolution in `asm.cur` to the caller's side (a swap, no allocation).
fn publish(
    shared: &Shared<Inner>,
    asm: &mut Assembler,
    prev_stamp: &mut Option<f64>,
    rate_hz: &mut f64,
) {
    let stamp = asm.cur.stamp_s;
    if let Some(p) = *prev_stamp {
        let dt = stamp - p;
        if dt > 1e-3 && dt.is_finite() {
            let r = 1.0 / dt;
            // Exponential average over about five revolutions.
            *rate_hz = if *rate_hz == 0.0 {
                r
            } else {
                *rate_hz + 0.2 * (r - *rate_hz)
            };
        }
    }
    *prev_stamp = Some(stamp);
    let mut g = shared.lock();
    std::mem::swap(&mut g.latest, &mut asm.cur);
    g.seq += 1;
    g.status.revolutions = g.seq;
    g.status.scan_rate_hz = *rate_hz;
    g.status.thread_cpu_s = thread_cpu_s();
}
