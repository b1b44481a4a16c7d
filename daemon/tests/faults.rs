//! Fault injection on the hardware-mode daemon: `sonicd` (no `--sim`) as a process of its own, its
//! devices pointed at ptys served by the RPLIDAR emulator and the simulated ROSMASTER board. Each
//! line runs through a tap that forwards the real bytes both ways, can corrupt or silence what the
//! device sends, and decodes the wheel frames the board receives. Every fault must end with
//! all-zero duties reaching the board within 100 ms after the supervisor's threshold, a log line
//! naming the cause, and the fault in `sonicctl status`. (The NaN-policy stop is in
//! `daemon_e2e.rs`.)
//!
//! Garbage on the LiDAR line is judged by what it does to the scans: while the decoder
//! resynchronises and revolutions keep coming, the robot keeps driving; once nothing valid gets
//! through, the scans go stale and it stops.

mod common;

use std::fs::File;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use common::{Killed, SONICD, devices, private_ipc, realtime_section, sonicctl, temp_dir};
use iceoryx2::prelude::Node;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sonic_drivers::pty::{PtyDevice, is_hangup};
use sonic_drivers::rosmaster::protocol::ID_TO_BOARD;
use sonic_drivers::rosmaster::{Command as BoardCommand, FrameDecoder};
use sonic_drivers::rplidar::Emulator;
use sonic_ipc::services::{HEALTH, SCAN};
use sonic_ipc::{self as ipc, Fault, Inbox, NodeId, Svc};
use sonicd::config::Config;
use sonicd::runtime::monotonic_ns;

/// What the tap does to the bytes the device sends.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Line {
    /// They pass.
    Clean,
    /// None reach the host.
    Silent,
    /// `burst` random bytes are inserted after every `every` bytes.
    Noisy { every: usize, burst: usize },
    /// Every byte is replaced by a random one.
    Garbage,
}

struct TapState {
    line: Line,
    /// Random bytes sent to the host instead of, or besides, the device's.
    garbage_bytes: u64,
    /// When bytes from the device last reached the host (CLOCK_MONOTONIC ns).
    last_to_host_ns: u64,
    /// Wheel duties the device received (when decoding them), with their arrival time.
    wheels: Vec<(u64, [i8; 4])>,
}

/// A serial line between the daemon (which opens [`Tap::path`]) and a device's pty.
struct Tap {
    path: PathBuf,
    state: Arc<Mutex<TapState>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

fn lock(s: &Mutex<TapState>) -> MutexGuard<'_, TapState> {
    s.lock().unwrap_or_else(|p| p.into_inner())
}

impl Tap {
    /// Connects to the device at `device`; `board` decodes the wheel frames sent to it.
    fn new(device: &Path, board: bool, seed: u64) -> Tap {
        let poll = Duration::from_millis(1);
        let mut host = PtyDevice::open(None, poll).unwrap();
        let mut dev = serialport::new(device.to_string_lossy(), 115_200)
            .timeout(poll)
            .open_native()
            .unwrap();
        let path = host.client_path().to_path_buf();
        let state = Arc::new(Mutex::new(TapState {
            line: Line::Clean,
            garbage_bytes: 0,
            last_to_host_ns: 0,
            wheels: Vec::new(),
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let (s, st) = (state.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut decoder = FrameDecoder::new(ID_TO_BOARD);
            let (mut buf, mut out) = ([0u8; 4096], Vec::with_capacity(8192));
            let mut since_burst = 0usize;
            while !st.load(Ordering::Relaxed) {
                match host.port().read(&mut buf) {
                    Ok(n) => {
                        let now = monotonic_ns();
                        if board {
                            let mut g = lock(&s);
                            decoder.feed(&buf[..n], |function, payload| {
                                if let Ok(BoardCommand::Motor(d)) =
                                    BoardCommand::parse(function, payload)
                                {
                                    g.wheels.push((now, d));
                                }
                            });
                        }
                        let _ = dev.write_all(&buf[..n]);
                    }
                    Err(e) if is_hangup(&e) => std::thread::sleep(poll),
                    Err(_) => {}
                }
                let Ok(n) = dev.read(&mut buf) else {
                    continue;
                };
                out.clear();
                let mut g = lock(&s);
                match g.line {
                    Line::Clean => out.extend_from_slice(&buf[..n]),
                    Line::Silent => {}
                    Line::Noisy { every, burst } => {
                        for &b in &buf[..n] {
                            out.push(b);
                            since_burst += 1;
                            if since_burst == every {
                                since_burst = 0;
                                out.extend((0..burst).map(|_| rng.random::<u8>()));
                                g.garbage_bytes += burst as u64;
                            }
                        }
                    }
                    Line::Garbage => {
                        out.extend((0..n).map(|_| rng.random::<u8>()));
                        g.garbage_bytes += n as u64;
                    }
                }
                if !out.is_empty() {
                    g.last_to_host_ns = monotonic_ns();
                }
                drop(g);
                let _ = host.port().write_all(&out);
            }
        });
        Tap {
            path,
            state,
            stop,
            thread: Some(thread),
        }
    }

    fn set(&self, line: Line) {
        lock(&self.state).line = line;
    }

    fn state(&self) -> MutexGuard<'_, TapState> {
        lock(&self.state)
    }
}

impl Drop for Tap {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The daemon on its two devices, driving towards a far goal.
struct Rig {
    // Dropped first: the daemon goes before its devices.
    _daemon: Killed,
    cfg: Config,
    ipc: PathBuf,
    log: PathBuf,
    emulator: Emulator,
    lidar_line: Tap,
    board_line: Tap,
    scans: Inbox<ipc::Scan>,
    newest_scan_ns: u64,
    health: Inbox<ipc::Health>,
    /// The supervisor's verdicts: when, and the faults.
    verdicts: Vec<(u64, u32)>,
    _node: Node<Svc>,
}

impl Rig {
    /// The rig once the robot drives steadily.
    fn driving(tag: &str) -> Rig {
        let mut rig = Rig::start(tag);
        rig.drive();
        rig
    }

    fn start(tag: &str) -> Rig {
        let cfg = Config::embedded().unwrap();
        let (base, emulator) = devices(&cfg);
        let lidar_line = Tap::new(&emulator.path(), false, 11);
        let board_line = Tap::new(&base.path(), true, 12);
        let dir = temp_dir(tag);
        let config = dir.join("sonicd.toml");
        std::fs::write(
            &config,
            format!(
                "[devices]\nlidar = \"{}\"\nmotor = \"{}\"\n[recorder]\nenabled = false\n{}",
                lidar_line.path.display(),
                board_line.path.display(),
                realtime_section()
            ),
        )
        .unwrap();
        let ipc = private_ipc(tag);
        let log = dir.join("sonicd.log");
        let daemon = Command::new(SONICD)
            .args(["--config", config.to_str().unwrap()])
            .args(["--ipc-config", ipc.to_str().unwrap()])
            .env("NO_COLOR", "1")
            .stdout(Stdio::null())
            .stderr(File::create(&log).unwrap())
            .spawn()
            .unwrap();
        let daemon = Killed(vec![daemon]);
        let node = ipc::node("faults-test", Some(&ipc)).unwrap();
        let (scans, health) = (SCAN.inbox(&node).unwrap(), HEALTH.inbox(&node).unwrap());
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            let (ok, out) = sonicctl(&ipc, &["--timeout-s", "2", "goal", "100", "0"]);
            if ok {
                break;
            }
            assert!(
                Instant::now() < deadline,
                "sonicd never took the goal: {out}"
            );
        }
        Rig {
            cfg,
            ipc,
            log,
            emulator,
            lidar_line,
            board_line,
            scans,
            newest_scan_ns: 0,
            health,
            verdicts: Vec::new(),
            _node: node,
            _daemon: daemon,
        }
    }

    /// Follows the scans and the supervisor's verdicts while waiting `d`.
    fn watch(&mut self, d: Duration) {
        let until = Instant::now() + d;
        loop {
            self.scans
                .drain(|s| self.newest_scan_ns = self.newest_scan_ns.max(s.header.stamp_ns))
                .unwrap();
            self.health
                .drain(|h| {
                    if h.node == NodeId::Supervisor as u32 && h.header.seq > 0 {
                        self.verdicts.push((h.header.stamp_ns, h.faults));
                    }
                })
                .unwrap();
            if Instant::now() >= until {
                return;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// Wheel frames received since `from_ns`.
    fn wheels_since(&self, from_ns: u64) -> Vec<(u64, [i8; 4])> {
        let s = self.board_line.state();
        s.wheels
            .iter()
            .filter(|w| w.0 >= from_ns)
            .copied()
            .collect()
    }

    /// The faults the supervisor reported since `from_ns`, named.
    fn faults_since(&self, from_ns: u64) -> Vec<&'static str> {
        let bits = self
            .verdicts
            .iter()
            .filter(|v| v.0 >= from_ns)
            .fold(0, |bits, v| bits | v.1);
        Fault::in_bits(bits).map(Fault::name).collect()
    }

    /// Waits until the board has been driven (no zero frame) with no fault for a whole second.
    fn drive(&mut self) {
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            self.watch(Duration::from_millis(100));
            let second_ago = monotonic_ns() - 1_000_000_000;
            let recent = self.wheels_since(second_ago);
            let verdicts = self.verdicts.iter().filter(|v| v.0 >= second_ago).count();
            if recent.len() >= 40
                && recent.iter().all(|w| w.1 != [0; 4])
                && verdicts >= 40
                && self.faults_since(second_ago).is_empty()
            {
                return;
            }
            assert!(
                Instant::now() < deadline,
                "the robot never drove steadily; log:\n{}",
                self.log_text()
            );
        }
    }

    /// When the first all-zero frame after `from_ns` reached the board; the wheels then stay
    /// stopped for half a second.
    fn stopped_at(&mut self, from_ns: u64) -> u64 {
        let deadline = Instant::now() + Duration::from_secs(5);
        let zero = loop {
            self.watch(Duration::from_millis(10));
            if let Some(w) = self.wheels_since(from_ns).iter().find(|w| w.1 == [0; 4]) {
                break w.0;
            }
            assert!(
                Instant::now() < deadline,
                "the wheels never stopped; log:\n{}",
                self.log_text()
            );
        };
        self.watch(Duration::from_millis(500));
        // The frames from the first zero one on, in arrival order: frames read in one batch share
        // a stamp, so the ramp's last non-zero frames may carry the zero frame's.
        let since = self.wheels_since(from_ns);
        let first = since.iter().position(|w| w.1 == [0; 4]).unwrap_or(0);
        let after = &since[first..];
        assert!(after.len() >= 20, "{} frames after the stop", after.len());
        assert!(
            after.iter().all(|w| w.1 == [0; 4]),
            "moved again: {after:?}, verdicts {:?}",
            self.verdicts
                .iter()
                .filter(|v| v.0 >= zero)
                .collect::<Vec<_>>()
        );
        zero
    }

    /// The scans stopped at `fault_ns` (`what`): the stop is in time after the last one went
    /// stale, and reported.
    fn assert_stale_scan_stop(&mut self, what: &str, fault_ns: u64) {
        let zero_ns = self.stopped_at(fault_ns);
        let threshold_ns = self.newest_scan_ns + (self.cfg.stale_scan_s() * 1e9) as u64;
        assert_in_time(what, &self.cfg, fault_ns, threshold_ns, zero_ns);
        self.assert_reported("stale-scan");
    }

    fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap()
    }

    /// `sonicctl status` shows `fault`, and the log has the supervisor's line naming it.
    fn assert_reported(&self, fault: &str) {
        let (ok, status) = sonicctl(&self.ipc, &["status"]);
        let faults = status.lines().find(|l| l.starts_with("faults:"));
        assert!(
            ok && faults.is_some_and(|l| l.contains(fault)),
            "status: {status}"
        );
        let log = self.log_text();
        assert!(
            log.lines()
                .any(|l| l.contains("supervisor faults changed") && l.contains(fault)),
            "no log line naming {fault}:\n{log}"
        );
    }
}

/// Zero must reach the board within the stop time (`robot.stop_within_s`, 100 ms) after the
/// supervisor's threshold, and not before it (or something else stopped the robot).
fn assert_in_time(what: &str, cfg: &Config, fault_ns: u64, threshold_ns: u64, zero_ns: u64) {
    let ms = |ns: u64, from: u64| (ns as f64 - from as f64) / 1e6;
    eprintln!(
        "{what}: zero wheels at the board {:.1} ms after the fault, {:.1} ms after the supervisor's \
         threshold ({:.1} ms after the fault)",
        ms(zero_ns, fault_ns),
        ms(zero_ns, threshold_ns),
        ms(threshold_ns, fault_ns)
    );
    assert!(
        zero_ns > threshold_ns,
        "{what}: stopped before the threshold"
    );
    let limit = cfg.robot.stop_within_s * 1e3;
    assert!(
        ms(zero_ns, threshold_ns) <= limit,
        "{what}: {:.1} ms after the threshold, limit {limit} ms",
        ms(zero_ns, threshold_ns)
    );
}

#[test]
fn a_silent_lidar_stops_the_wheels() {
    let mut rig = Rig::driving("lidar-silent");
    let fault_ns = monotonic_ns();
    rig.emulator.stall(Duration::from_secs(600));
    rig.assert_stale_scan_stop("silent LiDAR", fault_ns);
}

#[test]
fn garbage_on_the_lidar_line_is_ridden_out_until_no_scan_gets_through() {
    let mut rig = Rig::driving("lidar-garbage");
    // Bursts of noise in the stream: the decoder resynchronises, revolutions keep coming, the
    // robot keeps driving.
    let noisy_ns = monotonic_ns();
    let scans_before = rig.newest_scan_ns;
    rig.lidar_line.set(Line::Noisy {
        every: 1500,
        burst: 16,
    });
    rig.watch(Duration::from_secs(3));
    let garbage = rig.lidar_line.state().garbage_bytes;
    assert!(garbage >= 200, "only {garbage} garbage bytes injected");
    let driven = rig.wheels_since(noisy_ns);
    assert!(
        driven.len() >= 120 && driven.iter().all(|w| w.1 != [0; 4]),
        "the robot stopped in the noise; log:\n{}",
        rig.log_text()
    );
    assert!(rig.newest_scan_ns > scans_before + 2_500_000_000);
    assert_eq!(rig.faults_since(noisy_ns), Vec::<&str>::new());
    // Nothing but garbage: no revolution gets through, the scans go stale.
    let fault_ns = monotonic_ns();
    rig.lidar_line.set(Line::Garbage);
    rig.assert_stale_scan_stop("garbage-only LiDAR", fault_ns);
}

#[test]
fn a_motor_board_that_stops_answering_stops_the_wheels() {
    let mut rig = Rig::driving("board-silent");
    let fault_ns = monotonic_ns();
    rig.board_line.set(Line::Silent);
    let zero_ns = rig.stopped_at(fault_ns);
    // The driver stamps a report when it reads it: the last one reached it when the tap last
    // forwarded board bytes.
    let last_report_ns = rig.board_line.state().last_to_host_ns;
    let threshold_ns = last_report_ns + (rig.cfg.supervisor.motor_timeout_s * 1e9) as u64;
    assert_in_time("silent board", &rig.cfg, fault_ns, threshold_ns, zero_ns);
    rig.assert_reported("motor-timeout");
}
