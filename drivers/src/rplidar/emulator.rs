//! The device side of the RPLIDAR protocol over a pty: an emulated A1 that answers every command of
//! [`super::protocol`], streams standard or express scans at the configured rate from a
//! [`ScanSource`], and injects faults (noise, dropped bytes, bad checksums, stalls, unplug).
//!
//! It behaves as a real A1M8 with firmware 1.29 does, so host software that probes the device
//! (Slamtec's SDK: GET_INFO, GET_HEALTH, GET_LIDAR_CONF for the scan modes, then SCAN or
//! EXPRESS_SCAN) scans from it unchanged.

use std::io::{self, Read, Write};
use std::path::PathBuf;
use std::sync::{Arc, MutexGuard};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sonic_models::scan::{Scan, range_q2};
use tracing::{debug, info, warn};

use super::protocol::{
    CABINS_PER_CAPSULE, CMD_SYNC, CMDFLAG_HAS_PAYLOAD, Cabin, Capsule, Descriptor, DeviceInfo,
    FULL_TURN_Q6, Health, Request, SAMPLES_PER_CAPSULE, Sample, SampleRate, SendMode, ans,
    ccw_rad_to_q6_cw, conf, status, xor_checksum,
};
use crate::pty::{Link, PtyDevice, is_hangup};
use crate::worker::{Shared, Worker};

/// Where the emulator's revolutions come from: fill `scan` (laser frame, counter-clockwise angles)
/// with what the device sees at `stamp_s`.
pub trait ScanSource: Send + 'static {
    /// Fills one revolution.
    fn fill(&mut self, stamp_s: f64, scan: &mut Scan);
}

impl<F: FnMut(f64, &mut Scan) + Send + 'static> ScanSource for F {
    fn fill(&mut self, stamp_s: f64, scan: &mut Scan) {
        self(stamp_s, scan)
    }
}

/// Settings of the emulated device.
#[derive(Clone, Debug)]
pub struct EmulatorConfig {
    /// What GET_INFO answers (default: A1M8, firmware 1.29, hardware 7).
    pub info: DeviceInfo,
    /// What GET_HEALTH answers until a reset (a reset clears an error state, as on the A1).
    pub health: Health,
    /// Revolutions per second.
    pub scan_rate_hz: f64,
    /// Microseconds per sample in a standard scan (A1: 2000 samples/s).
    pub standard_us_per_sample: u16,
    /// Microseconds per sample in an express scan (A1: 4000 samples/s).
    pub express_us_per_sample: u16,
    /// Maximum distance reported through GET_LIDAR_CONF, metres.
    pub max_distance_m: f32,
    /// Seed of the fault injector's RNG.
    pub seed: u64,
    /// Keep a symlink here pointing at the current pty (what a udev rule does for a real device);
    /// needed to reconnect after an emulated unplug, which creates a new pty.
    pub link: Option<PathBuf>,
    /// Time the device needs to reboot after RESET before it prints its banner.
    pub reset_time: Duration,
    /// Keep an error health state through RESET (a hardware fault rather than a protection stop).
    pub error_survives_reset: bool,
}

impl Default for EmulatorConfig {
    fn default() -> Self {
        let mut serial = [0u8; 16];
        for (i, b) in serial.iter_mut().enumerate() {
            *b = 0x50 + i as u8;
        }
        Self {
            info: DeviceInfo {
                model: 0x18,
                firmware: 1 << 8 | 29,
                hardware: 7,
                serial,
            },
            health: Health {
                status: status::OK,
                error_code: 0,
            },
            scan_rate_hz: 10.0,
            standard_us_per_sample: 500,
            express_us_per_sample: 250,
            max_distance_m: 12.0,
            seed: 1,
            link: None,
            reset_time: Duration::from_millis(20),
            error_survives_reset: false,
        }
    }
}

/// Faults injected into what the device sends. Probabilities are per byte (`drop_byte_prob`) or per
/// frame (the others); all draws come from the seeded RNG.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Faults {
    /// Probability of a burst of random bytes before a frame.
    pub noise_prob: f64,
    /// Length of each noise burst.
    pub noise_burst: usize,
    /// Probability that a byte is lost on the wire.
    pub drop_byte_prob: f64,
    /// Probability that a frame is corrupted: a standard sample loses its check bit, a capsule's
    /// payload has a bit flipped so that its checksum fails.
    pub bad_checksum_prob: f64,
}

/// What the emulator has done.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EmulatorStats {
    /// Well-formed requests handled.
    pub requests: u64,
    /// Requests with a wrong checksum or payload.
    pub bad_requests: u64,
    /// Scans started.
    pub scans: u64,
    /// Revolutions streamed.
    pub revolutions: u64,
    /// Bytes sent.
    pub bytes_sent: u64,
    /// Times a client went away (closed the port).
    pub hangups: u64,
    /// Emulated unplugs.
    pub unplugs: u64,
    /// Last SET_MOTOR_PWM value.
    pub motor_pwm: u16,
}

#[derive(Default)]
struct Control {
    faults: Faults,
    stall_until: Option<Instant>,
    unplugged: bool,
    health: Option<Health>,
    client_path: PathBuf,
    stats: EmulatorStats,
}

/// A running emulated RPLIDAR. Dropping it stops the thread and closes the pty.
pub struct Emulator {
    worker: Worker<Control>,
    /// Removed after `worker` has stopped the thread (fields drop in order), so that a replug in
    /// flight cannot put it back.
    link: Link,
}

impl Emulator {
    /// Opens a pty and starts the device thread.
    pub fn spawn(config: EmulatorConfig, source: impl ScanSource) -> io::Result<Emulator> {
        if !(config.scan_rate_hz > 0.0 && config.scan_rate_hz <= 50.0) {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!(
                    "scan_rate_hz is {}, expected in (0, 50]",
                    config.scan_rate_hz
                ),
            ));
        }
        let pty = PtyDevice::open(config.link.as_deref(), POLL)?;
        let link = Link::new(config.link.clone());
        let control = Control {
            client_path: pty.client_path().to_path_buf(),
            health: Some(config.health),
            ..Control::default()
        };
        let worker = Worker::spawn("rplidar-emu", control, move |control| {
            Device::new(config, Box::new(source), pty, control).run()
        })?;
        Ok(Emulator { worker, link })
    }

    fn control(&self) -> MutexGuard<'_, Control> {
        self.worker.shared().lock()
    }

    /// The path a client should open: the symlink if configured, else the current pty.
    pub fn path(&self) -> PathBuf {
        self.link.or_pty(|| self.pty_path())
    }

    /// The current pty (`/dev/pts/N`); it changes on every replug.
    pub fn pty_path(&self) -> PathBuf {
        self.control().client_path.clone()
    }

    /// Replaces the injected faults.
    pub fn set_faults(&self, faults: Faults) {
        self.control().faults = faults;
    }

    /// Sets what GET_HEALTH answers (until the next RESET clears an error).
    pub fn set_health(&self, health: Health) {
        self.control().health = Some(health);
    }

    /// Freezes the device for `duration`: it neither answers nor streams; samples due meanwhile are
    /// lost, as on a device that hiccups.
    pub fn stall(&self, duration: Duration) {
        self.control().stall_until = Some(Instant::now() + duration);
    }

    /// Emulates pulling the USB cable: the pty closes (clients read a hang-up) and the symlink goes.
    pub fn unplug(&self) {
        self.control().unplugged = true;
    }

    /// Plugs the device back in: a new pty (new path), the symlink points at it again.
    pub fn replug(&self) {
        self.control().unplugged = false;
    }

    /// Counters so far.
    pub fn stats(&self) -> EmulatorStats {
        self.control().stats
    }
}

/// How long one loop of the device thread waits for a request.
const POLL: Duration = Duration::from_millis(2);

/// The banner an A1 prints after RESET (text the host's decoder must skip).
const BANNER: &[u8] = b"RP LIDAR System.\r\nFirmware Ver 1.29 - rc9, HW Ver 7\r\nModel: 18\r\n";

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Streaming {
    Idle,
    Standard,
    Express,
}

/// Device-side request parser: 0xA5, command, and for commands with bit 7 set a size, the payload
/// and the XOR checksum.
struct RequestParser {
    buf: [u8; 260],
    pos: usize,
}

enum Parsed {
    Request(Request),
    Bad,
}

impl RequestParser {
    fn push(&mut self, b: u8) -> Option<Parsed> {
        if self.pos == 0 && b != CMD_SYNC {
            return None;
        }
        self.buf[self.pos] = b;
        self.pos += 1;
        let command = self.buf.get(1).copied().unwrap_or(0);
        if self.pos < 2 {
            return None;
        }
        if command & CMDFLAG_HAS_PAYLOAD == 0 {
            self.pos = 0;
            return Some(match Request::parse(command, &[]) {
                Ok(r) => Parsed::Request(r),
                Err(_) => Parsed::Bad,
            });
        }
        if self.pos < 3 {
            return None;
        }
        let n = self.buf[2] as usize;
        if self.pos < 4 + n {
            return None;
        }
        self.pos = 0;
        if xor_checksum(&self.buf[..4 + n]) != 0 {
            return Some(Parsed::Bad);
        }
        Some(match Request::parse(command, &self.buf[3..3 + n]) {
            Ok(r) => Parsed::Request(r),
            Err(_) => Parsed::Bad,
        })
    }
}

struct Device {
    config: EmulatorConfig,
    source: Box<dyn ScanSource>,
    pty: Option<PtyDevice>,
    control: Arc<Shared<Control>>,
    rng: ChaCha8Rng,
    parser: RequestParser,
    streaming: Streaming,
    /// When sample 0 of the running stream was due.
    stream_t0: Instant,
    /// Samples sent since the stream started.
    sent: u64,
    samples_per_rev: u64,
    us_per_sample: u64,
    /// Revolution whose ranges `grid` holds.
    grid_rev: Option<u64>,
    grid: Vec<(u16, u8)>,
    scan: Scan,
    out: Vec<u8>,
    frame: Vec<u8>,
    reset_at: Option<Instant>,
    epoch: Instant,
    was_stalled: bool,
}

impl Device {
    fn new(
        config: EmulatorConfig,
        source: Box<dyn ScanSource>,
        pty: PtyDevice,
        control: Arc<Shared<Control>>,
    ) -> Device {
        Device {
            rng: ChaCha8Rng::seed_from_u64(config.seed),
            config,
            source,
            pty: Some(pty),
            control,
            parser: RequestParser {
                buf: [0; 260],
                pos: 0,
            },
            streaming: Streaming::Idle,
            stream_t0: Instant::now(),
            sent: 0,
            samples_per_rev: 1,
            us_per_sample: 500,
            grid_rev: None,
            grid: Vec::new(),
            scan: Scan::default(),
            out: Vec::with_capacity(8192),
            frame: Vec::with_capacity(128),
            reset_at: None,
            epoch: Instant::now(),
            was_stalled: false,
        }
    }

    fn run(&mut self) {
        let mut buf = [0u8; 512];
        while !self.control.stopping() {
            if !self.handle_plug() {
                std::thread::sleep(Duration::from_millis(5));
                continue;
            }
            if self.stalled() {
                std::thread::sleep(POLL);
                continue;
            }
            let Some(pty) = self.pty.as_mut() else {
                continue;
            };
            match pty.port().read(&mut buf) {
                Ok(n) => {
                    for &b in &buf[..n] {
                        match self.parser.push(b) {
                            Some(Parsed::Request(r)) => self.handle(r),
                            Some(Parsed::Bad) => {
                                self.control.lock().stats.bad_requests += 1;
                            }
                            None => {}
                        }
                    }
                }
                Err(e) if e.kind() == io::ErrorKind::TimedOut => {}
                Err(e) if is_hangup(&e) => {
                    if self.streaming != Streaming::Idle {
                        debug!("client went away; stopping the scan");
                        self.control.lock().stats.hangups += 1;
                    }
                    self.streaming = Streaming::Idle;
                    self.parser.pos = 0;
                    std::thread::sleep(Duration::from_millis(5));
                    continue;
                }
                Err(e) => {
                    warn!(error = %e, "emulator read failed");
                    std::thread::sleep(Duration::from_millis(5));
                }
            }
            if let Some(t) = self.reset_at
                && Instant::now() >= t
            {
                self.reset_at = None;
                self.out.extend_from_slice(BANNER);
            }
            self.stream();
            self.flush();
        }
    }

    /// Applies unplug/replug requests; false while unplugged.
    fn handle_plug(&mut self) -> bool {
        let unplugged = self.control.lock().unplugged;
        match (unplugged, self.pty.is_some()) {
            (true, true) => {
                info!("emulated unplug");
                self.pty = None;
                self.streaming = Streaming::Idle;
                self.out.clear();
                if let Some(link) = &self.config.link {
                    let _ = std::fs::remove_file(link);
                }
                self.control.lock().stats.unplugs += 1;
                false
            }
            (true, false) => false,
            (false, false) => match PtyDevice::open(self.config.link.as_deref(), POLL) {
                Ok(pty) => {
                    info!(path = %pty.client_path().display(), "emulated replug");
                    self.control.lock().client_path = pty.client_path().to_path_buf();
                    self.pty = Some(pty);
                    self.parser.pos = 0;
                    true
                }
                Err(e) => {
                    warn!(error = %e, "cannot open a new pty");
                    false
                }
            },
            (false, true) => true,
        }
    }

    fn stalled(&mut self) -> bool {
        let mut c = self.control.lock();
        match c.stall_until {
            Some(t) if Instant::now() < t => {
                self.was_stalled = true;
                true
            }
            Some(_) => {
                c.stall_until = None;
                drop(c);
                if self.was_stalled {
                    self.was_stalled = false;
                    // Samples due during the stall are lost: restart the pacing from here.
                    let us = self.us_per_sample.max(1);
                    self.stream_t0 =
                        Instant::now() - Duration::from_micros(self.sent.saturating_mul(us));
                }
                false
            }
            None => false,
        }
    }

    fn respond(&mut self, data_type: u8, payload: &[u8]) {
        let d = Descriptor {
            len: payload.len() as u32,
            mode: SendMode::Single,
            data_type,
        };
        self.out.extend_from_slice(&d.encode());
        self.out.extend_from_slice(payload);
    }

    fn conf_answer(&mut self, conf_type: u32, value: &[u8]) {
        let mut p = conf_type.to_le_bytes().to_vec();
        p.extend_from_slice(value);
        self.respond(ans::GET_LIDAR_CONF, &p);
    }

    fn handle(&mut self, r: Request) {
        debug!(request = ?r, "request");
        self.control.lock().stats.requests += 1;
        match r {
            Request::Stop => self.streaming = Streaming::Idle,
            Request::Reset => {
                self.streaming = Streaming::Idle;
                self.out.clear();
                let mut c = self.control.lock();
                if !self.config.error_survives_reset
                    && c.health.is_some_and(|h| h.status == status::ERROR)
                {
                    c.health = Some(Health {
                        status: status::OK,
                        error_code: 0,
                    });
                }
                drop(c);
                self.reset_at = Some(Instant::now() + self.config.reset_time);
            }
            Request::GetInfo => {
                let b = self.config.info.encode();
                self.respond(ans::DEVINFO, &b);
            }
            Request::GetHealth => {
                let h = self.control.lock().health.unwrap_or(self.config.health);
                self.respond(ans::DEVHEALTH, &h.encode());
            }
            Request::GetSampleRate => {
                let r = SampleRate {
                    std_us: self.config.standard_us_per_sample,
                    express_us: self.config.express_us_per_sample,
                };
                self.respond(ans::SAMPLE_RATE, &r.encode());
            }
            Request::GetLidarConf { conf_type, mode } => self.lidar_conf(conf_type, mode),
            Request::GetAccBoardFlag => {
                // An A1 has no accessory board: the motor runs from DTR, no PWM support bit.
                self.respond(ans::ACC_BOARD_FLAG, &0u32.to_le_bytes());
            }
            Request::SetMotorPwm(pwm) => self.control.lock().stats.motor_pwm = pwm,
            Request::MotorSpeedRpm(_) | Request::Other { .. } => {}
            Request::Scan | Request::ForceScan => self.start(Streaming::Standard),
            Request::ExpressScan { working_mode, .. } => {
                // Mode 0 is the legacy express scan; 1 is this device's "Express" mode id; both
                // stream legacy capsules. Standard (0 as a conf id is ambiguous, the SDK sends
                // SCAN for it instead).
                if working_mode <= 1 {
                    self.start(Streaming::Express);
                }
            }
        }
    }

    fn lidar_conf(&mut self, conf_type: u32, mode: Option<u16>) {
        let m = mode.unwrap_or(0);
        let us = match m {
            0 => self.config.standard_us_per_sample,
            _ => self.config.express_us_per_sample,
        };
        match conf_type {
            conf::SCAN_MODE_COUNT => self.conf_answer(conf_type, &2u16.to_le_bytes()),
            conf::SCAN_MODE_TYPICAL => self.conf_answer(conf_type, &1u16.to_le_bytes()),
            conf::SCAN_MODE_US_PER_SAMPLE if m <= 1 => {
                self.conf_answer(conf_type, &(u32::from(us) << 8).to_le_bytes())
            }
            conf::SCAN_MODE_MAX_DISTANCE if m <= 1 => {
                let q8 = (self.config.max_distance_m * 256.0) as u32;
                self.conf_answer(conf_type, &q8.to_le_bytes())
            }
            conf::SCAN_MODE_ANS_TYPE if m <= 1 => {
                let t = if m == 0 {
                    ans::MEASUREMENT
                } else {
                    ans::MEASUREMENT_CAPSULED
                };
                self.conf_answer(conf_type, &[t])
            }
            conf::SCAN_MODE_NAME if m <= 1 => {
                let name: &[u8] = if m == 0 { b"Standard\0" } else { b"Express\0" };
                self.conf_answer(conf_type, name)
            }
            conf::DESIRED_ROT_FREQ => {
                let rpm = (self.config.scan_rate_hz * 60.0) as u16;
                let mut v = rpm.to_le_bytes().to_vec();
                v.extend_from_slice(&660u16.to_le_bytes());
                self.conf_answer(conf_type, &v)
            }
            // Unknown entries: the type alone, no value (the SDK then sees an empty answer).
            _ => self.conf_answer(conf_type, &[]),
        }
    }

    fn start(&mut self, mode: Streaming) {
        if self
            .control
            .lock()
            .health
            .is_some_and(|h| h.status == status::ERROR)
        {
            // Protection stop: the device ignores scan requests until reset.
            return;
        }
        let (d, us) = match mode {
            Streaming::Express => (Descriptor::EXPRESS_SCAN, self.config.express_us_per_sample),
            _ => (
                Descriptor::STANDARD_SCAN,
                self.config.standard_us_per_sample,
            ),
        };
        self.out.extend_from_slice(&d.encode());
        self.streaming = mode;
        self.us_per_sample = u64::from(us.max(1));
        let per_rev = 1e6 / (self.us_per_sample as f64 * self.config.scan_rate_hz);
        self.samples_per_rev = (per_rev.round() as u64).clamp(32, 2048);
        self.stream_t0 = Instant::now();
        self.sent = 0;
        self.grid_rev = None;
        self.control.lock().stats.scans += 1;
    }

    /// Ranges (quarter millimetres) and qualities of revolution `rev` on this stream's angle grid.
    fn ensure_grid(&mut self, rev: u64) {
        if self.grid_rev == Some(rev) {
            return;
        }
        let m = self.samples_per_rev as usize;
        let stamp = self.epoch.elapsed().as_secs_f64();
        self.scan.points.clear();
        self.source.fill(stamp, &mut self.scan);
        // Nearest source point for each grid bearing, by clockwise q6 angle.
        let mut pts: Vec<(u32, u16, u8)> = self
            .scan
            .points
            .iter()
            .map(|p| {
                // A standard sample carries a quarter millimetre (express capsules whole ones), to
                // at most 16.383 m.
                let q2 = if p.range_m.is_finite() && p.range_m > 0.0 {
                    range_q2(p.range_m).min(16383 * 4) as u16
                } else {
                    0
                };
                (u32::from(ccw_rad_to_q6_cw(p.angle_rad)), q2, p.quality)
            })
            .collect();
        pts.sort_unstable_by_key(|p| p.0);
        self.grid.clear();
        for j in 0..m {
            let a = self.grid_angle(j as u64);
            let v = nearest(&pts, u32::from(a))
                .map(|p| (p.1, if p.1 == 0 { 0 } else { p.2.min(63) }))
                .unwrap_or((0, 0));
            self.grid.push(v);
        }
        self.grid_rev = Some(rev);
        self.control.lock().stats.revolutions += 1;
    }

    fn grid_angle(&self, j: u64) -> u16 {
        ((j % self.samples_per_rev) * u64::from(FULL_TURN_Q6) / self.samples_per_rev) as u16
    }

    fn sample_value(&mut self, i: u64) -> (u16, u8) {
        self.ensure_grid(i / self.samples_per_rev);
        self.grid[(i % self.samples_per_rev) as usize]
    }

    fn stream(&mut self) {
        if self.streaming == Streaming::Idle {
            return;
        }
        let due = self.stream_t0.elapsed().as_micros() as u64 / self.us_per_sample;
        // Never queue more than a quarter revolution at once (after a stall the pacing restarts).
        let due = due.min(self.sent + self.samples_per_rev / 4 + 64);
        let faults = self.control.lock().faults;
        match self.streaming {
            Streaming::Standard => {
                while self.sent < due {
                    let i = self.sent;
                    let (q2, q) = self.sample_value(i);
                    let s = Sample {
                        start: i.is_multiple_of(self.samples_per_rev),
                        quality: q,
                        angle_q6: self.grid_angle(i),
                        distance_q2: q2,
                    };
                    let mut f = s.encode();
                    if self
                        .rng
                        .random_bool(faults.bad_checksum_prob.clamp(0.0, 1.0))
                    {
                        f[1] &= !1;
                    }
                    self.put_frame(&f, &faults);
                    self.sent += 1;
                }
            }
            Streaming::Express => {
                let n = SAMPLES_PER_CAPSULE as u64;
                while self.sent + n <= due {
                    let i0 = self.sent;
                    let mut cabins = [Cabin::default(); CABINS_PER_CAPSULE];
                    for (k, c) in cabins.iter_mut().enumerate() {
                        let a = self.sample_value(i0 + 2 * k as u64).0;
                        let b = self.sample_value(i0 + 2 * k as u64 + 1).0;
                        c.distance_mm = [a, b].map(|q2| (q2 + 2) / 4);
                    }
                    let cap = Capsule {
                        start: i0 == 0,
                        start_angle_q6: self.grid_angle(i0),
                        cabins,
                    };
                    let mut f = cap.encode();
                    if self
                        .rng
                        .random_bool(faults.bad_checksum_prob.clamp(0.0, 1.0))
                    {
                        f[10] ^= 0x04;
                    }
                    self.put_frame(&f, &faults);
                    self.sent += n;
                }
            }
            Streaming::Idle => {}
        }
    }

    fn put_frame(&mut self, f: &[u8], faults: &Faults) {
        self.frame.clear();
        if faults.noise_prob > 0.0 && self.rng.random_bool(faults.noise_prob.clamp(0.0, 1.0)) {
            for _ in 0..faults.noise_burst {
                let b = self.rng.random::<u8>();
                self.frame.push(b);
            }
        }
        let p = faults.drop_byte_prob.clamp(0.0, 1.0);
        for &b in f {
            if p > 0.0 && self.rng.random_bool(p) {
                continue;
            }
            self.frame.push(b);
        }
        self.out.extend_from_slice(&self.frame);
    }

    fn flush(&mut self) {
        if self.out.is_empty() {
            return;
        }
        let Some(pty) = self.pty.as_mut() else {
            self.out.clear();
            return;
        };
        match pty.port().write(&self.out) {
            Ok(n) => {
                self.control.lock().stats.bytes_sent += n as u64;
                self.out.drain(..n);
            }
            Err(e) if e.kind() == io::ErrorKind::TimedOut => {
                // Nobody reads: a real device's USB adapter drops what it cannot deliver.
                self.out.clear();
            }
            Err(_) => self.out.clear(),
        }
        // Bound the backlog: a client that stopped reading must not make the emulator grow.
        if self.out.len() > 64 * 1024 {
            self.out.clear();
        }
    }
}

fn nearest(pts: &[(u32, u16, u8)], a: u32) -> Option<&(u32, u16, u8)> {
    if pts.is_empty() {
        return None;
    }
    let i = pts.partition_point(|p| p.0 < a);
    let cand = [
        pts.get(i),
        pts.get(i.wrapping_sub(1)),
        pts.first(),
        pts.last(),
    ];
    let dist = |p: &(u32, u16, u8)| {
        let d = p.0.abs_diff(a);
        d.min(FULL_TURN_Q6 - d.min(FULL_TURN_Q6))
    };
    cand.into_iter().flatten().min_by_key(|p| dist(p))
}
