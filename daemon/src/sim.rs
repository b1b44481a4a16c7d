//! `sonicd --sim`: the whole stack against the simulator. The simulator stands in for the LiDAR and
//! the base and is the clock: for each world step it publishes the robot's odometry and a simulated
//! scan, waits for the decision made from that scan, then runs the control periods of the step one
//! by one (a clock tick, the supervisor's verdict, the actuation node's wheel command, which it
//! integrates with Mecanum forward kinematics), and finally steps the humans with the motion the
//! base really made. Each wait is on the node's own output, so the run is deterministic and as
//! fast as the nodes are. When recording, it also waits each control period for the recorder to
//! have written the period (`sonic/recorded`), so the log misses nothing. The world, its scans
//! and its motion are [`crate::stack::SimWorld`]'s, which [`crate::stack::step`] also steps with
//! the node cores in one thread: this module adds only the topics and the waits.
//!
//! The devices can be put back on the byte path ([`Devices`]):
//! - `--lidar emulated`: each step's scan is streamed by the RPLIDAR emulator over a real pty as
//!   one standard-scan revolution, and the lidar node reads it with the real driver and decoder.
//!   The world waits meanwhile, the device does not: revolutions it makes while no step is due
//!   carry no returns and the lidar node drops them (it learns from the emulator which revolution
//!   shows which step). Still lockstep and deterministic; the scans differ from the direct path
//!   by what the wire does to them (quarter-millimetre ranges, 1/64 degree angles, quality at most
//!   63, the clockwise sweep), which the detector reads as it reads the direct ones (every scan at
//!   that resolution, in bearing order): the metrics are those of the direct path. The device
//!   turns at about 50 revolutions per second, so a step takes one to two revolutions of wall
//!   time.
//! - `--base pty`: the actuation node drives the real motor driver over a pty to the simulated
//!   ROSMASTER board, and the world's robot moves as that board's wheels did. The driver sends at
//!   its own control rate and the board integrates in wall time, so this path runs at wall-clock
//!   rate (`--realtime` implied) and is not deterministic: when within a period a command reaches
//!   the board depends on thread timing, and with it the motion by a few millimetres per step.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use anyhow::Context;
use nalgebra::Vector2;
use sonic_drivers::rosmaster::{MecanumGeometry, SimBase, SimBaseConfig};
use sonic_drivers::rplidar::driver::{LidarConfig as DriverConfig, ScanMeta, ScanMode};
use sonic_drivers::rplidar::{Emulator, EmulatorConfig};
use sonic_ipc::services::*;
use sonic_ipc::{self as ipc, Inbox, NodeId, Svc};
use sonic_sim::lidar::LidarConfig;
use sonic_sim::metrics::EpisodeMetrics;
use sonic_sim::world::WorldConfig;

use crate::config::Config;
use crate::runtime::{Ctx, LidarFeed};
use crate::stack::SimWorld;

/// How long the simulator waits for a node before it gives up.
const NODE_TIMEOUT: Duration = Duration::from_secs(10);

/// What to simulate.
#[derive(Clone, Debug)]
pub struct SimOptions {
    /// The world.
    pub world: WorldConfig,
    /// The simulated laser.
    pub lidar: LidarConfig,
    /// Episodes to run back to back.
    pub episodes: u32,
    /// Test seed (episodes are drawn as `sonic-eval` draws them).
    pub seed: u32,
    /// Pace the simulation at wall-clock rate.
    pub realtime: bool,
    /// Where the scans go.
    pub lidar_device: LidarDevice,
    /// What moves the robot.
    pub base_device: BaseDevice,
}

impl SimOptions {
    /// The metrics table's name for this stack.
    pub fn stack_name(&self) -> String {
        let mut name = String::from("sonicd (perception in the loop");
        if self.lidar_device == LidarDevice::Emulated {
            name += ", RPLIDAR emulator";
        }
        if self.base_device == BaseDevice::Pty {
            name += ", ROSMASTER board on a pty";
        }
        name + ")"
    }
}

/// How the world's scans reach the pipeline.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum LidarDevice {
    /// The simulator publishes them on `sonic/scan`.
    #[default]
    Simulated,
    /// Through the RPLIDAR emulator over a pty, read by the lidar node's driver.
    Emulated,
}

/// What the wheel commands drive.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum BaseDevice {
    /// The simulator integrates `sonic/wheels` with Mecanum forward kinematics.
    #[default]
    Kinematic,
    /// The motor driver over a pty to the simulated ROSMASTER board.
    Pty,
}

/// Fastest revolution rate the emulator takes.
const EMULATOR_MAX_RATE_HZ: f64 = 50.0;

/// Revolutions the emulator has made, each with the world step it shows, oldest first.
struct Feed {
    /// The step whose scan (`next`) every revolution shows until the lidar node has read it: a
    /// node that misses a revolution (the driver keeps only the latest) gets the next one.
    pending: Option<ipc::Header>,
    /// The step the lidar node read last; revolutions that show it again are empty to the node.
    delivered: Option<ipc::Header>,
    /// That scan.
    next: Box<sonic_models::Scan>,
    /// The step each revolution shows (None: made while no step was due), from `first_seq` on.
    shown: VecDeque<Option<ipc::Header>>,
    /// Revolution number (the driver's, from 1) of `shown[0]`.
    first_seq: u64,
}

/// Revolutions remembered for a lidar node that has not read them yet (10 s at 50 Hz).
const MAX_SHOWN: usize = 500;

fn lock(feed: &Mutex<Feed>) -> MutexGuard<'_, Feed> {
    feed.lock().unwrap_or_else(|p| p.into_inner())
}

/// The RPLIDAR emulator on a pty, streaming the scans the simulator hands it (`--lidar emulated`).
#[derive(Clone)]
pub struct EmulatedLidar {
    emulator: Arc<Emulator>,
    feed: Arc<Mutex<Feed>>,
}

impl EmulatedLidar {
    /// An emulated A1 whose standard-scan revolution has one sample per beam of `laser`, on the
    /// same bearings, so that every simulated beam crosses the wire once.
    pub fn spawn(laser: &LidarConfig) -> anyhow::Result<Self> {
        let beams = laser.beams;
        anyhow::ensure!(
            (32..=2048).contains(&beams),
            "--lidar emulated streams one sample per beam: beams = {beams}, expected 32..2048"
        );
        let us_per_sample = (1e6 / (beams as f64 * EMULATOR_MAX_RATE_HZ)).ceil() as u16;
        let feed = Arc::new(Mutex::new(Feed {
            pending: None,
            delivered: None,
            next: Box::default(),
            shown: VecDeque::new(),
            first_seq: 1,
        }));
        let source = {
            let feed = feed.clone();
            move |_: f64, scan: &mut sonic_models::Scan| {
                let mut f = lock(&feed);
                let step = f.pending;
                if step.is_some() {
                    scan.clone_from(&f.next);
                }
                if f.shown.len() == MAX_SHOWN {
                    f.shown.pop_front();
                    f.first_seq += 1;
                }
                f.shown.push_back(step);
            }
        };
        let emulator = Emulator::spawn(
            EmulatorConfig {
                scan_rate_hz: 1e6 / (f64::from(us_per_sample) * beams as f64),
                standard_us_per_sample: us_per_sample,
                ..EmulatorConfig::default()
            },
            source,
        )?;
        Ok(Self {
            emulator: Arc::new(emulator),
            feed,
        })
    }

    /// Hands the device `scan` (the world at `header`) for its next revolution.
    fn post(&self, header: ipc::Header, scan: &sonic_models::Scan) {
        let mut f = lock(&self.feed);
        f.next.as_mut().clone_from(scan);
        f.pending = Some(header);
    }
}

impl LidarFeed for EmulatedLidar {
    fn driver_config(&self) -> DriverConfig {
        DriverConfig {
            port: self.emulator.pty_path(),
            mode: ScanMode::Standard,
            ..DriverConfig::default()
        }
    }

    fn header(&mut self, meta: &ScanMeta) -> anyhow::Result<Option<ipc::Header>> {
        // Revolution n of the driver is the emulator's n-th of its only scan: a second scan start
        // (the driver reconnected) would lose that correspondence.
        let starts = self.emulator.stats().scans;
        anyhow::ensure!(
            starts == 1,
            "the emulated LiDAR's scan was started {starts} times: which revolution shows which \
             world step is lost"
        );
        let mut f = lock(&self.feed);
        // The step this revolution shows; revolutions the node missed may only have shown it,
        // the step read before, or the one still shown (every revolution shows a step until
        // the node has read it, so none is lost).
        let Some(at) = meta.seq.checked_sub(f.first_seq) else {
            // Forgotten (MAX_SHOWN revolutions behind): it showed nothing the node still needs.
            return Ok(None);
        };
        let current = f.shown.get(at as usize).copied().flatten();
        let before = f.delivered;
        while f.first_seq < meta.seq {
            let seq = f.first_seq;
            let step = f
                .shown
                .pop_front()
                .ok_or_else(|| anyhow::anyhow!("revolution {seq} was never filled"))?;
            f.first_seq += 1;
            if let Some(h) = step {
                anyhow::ensure!(
                    [current, before, f.pending].contains(&Some(h)),
                    "the lidar node missed revolution {seq}, the world at {} ns",
                    h.stamp_ns
                );
            }
        }
        let seq = meta.seq;
        let mut shown = f
            .shown
            .pop_front()
            .ok_or_else(|| anyhow::anyhow!("revolution {seq} was never filled"))?;
        f.first_seq += 1;
        if shown == before {
            shown = None;
        } else if shown.is_some() {
            f.delivered = shown;
            if f.pending == shown {
                f.pending = None;
            }
        }
        Ok(shown)
    }
}

/// A simulated ROSMASTER board built as `cfg` describes the base (geometry, wheel speed at full
/// duty), so that the motor driver's duties move it as the actuation node meant.
pub fn board_config(cfg: &Config) -> SimBaseConfig {
    SimBaseConfig {
        geometry: MecanumGeometry {
            wheel_radius_m: cfg.base.wheel_radius_m,
            half_wheelbase_m: cfg.base.half_wheelbase_m,
            half_track_m: cfg.base.half_track_m,
        },
        max_wheel_speed_radps: cfg.base.max_wheel_radps,
        ..SimBaseConfig::default()
    }
}

/// The simulated devices on real ptys (`--lidar emulated`, `--base pty`).
#[derive(Default)]
pub struct Devices {
    /// The RPLIDAR emulator; the simulator's lidar node reads it.
    pub lidar: Option<EmulatedLidar>,
    /// The simulated ROSMASTER board; the simulator's actuation node drives it.
    pub base: Option<SimBase>,
}

impl Devices {
    /// Starts the devices `opts` asks for, the board with the geometry and wheel scale of `cfg`.
    pub fn open(opts: &SimOptions, cfg: &Config) -> anyhow::Result<Self> {
        let lidar = match opts.lidar_device {
            LidarDevice::Simulated => None,
            LidarDevice::Emulated => {
                Some(EmulatedLidar::spawn(&opts.lidar).context("starting the RPLIDAR emulator")?)
            }
        };
        let base = match opts.base_device {
            BaseDevice::Kinematic => None,
            BaseDevice::Pty => Some(
                SimBase::spawn(board_config(cfg))
                    .context("starting the simulated ROSMASTER board")?,
            ),
        };
        Ok(Self { lidar, base })
    }
}

/// Where the simulator's scans go.
enum ScanOut<'a> {
    /// Straight onto `sonic/scan`.
    Topic(Box<ipc::Outbox<ipc::Scan>>),
    /// To the emulated device, whose revolutions the lidar node publishes.
    Emulator(&'a EmulatedLidar),
}

/// Where the board has got to: its motion since the last look.
struct BaseWatch<'a> {
    base: &'a SimBase,
    last: Vector2<f64>,
}

impl<'a> BaseWatch<'a> {
    fn new(base: &'a SimBase) -> Self {
        let mut w = Self {
            base,
            last: Vector2::zeros(),
        };
        w.moved();
        w
    }

    /// The board's displacement (world frame: its yaw stays 0) since the last call.
    fn moved(&mut self) -> Vector2<f64> {
        let s = self.base.state();
        let now = Vector2::new(s.x_m, s.y_m);
        let d = now - self.last;
        self.last = now;
        d
    }
}

/// Waits until `inbox` yields a message accepted by `want`, returning it.
fn wait_for<T: iceoryx2::prelude::ZeroCopySend + std::fmt::Debug + Copy + 'static>(
    ctx: &Ctx,
    inbox: &Inbox<T>,
    what: &str,
    mut want: impl FnMut(&T) -> bool,
) -> anyhow::Result<T> {
    let deadline = Instant::now() + NODE_TIMEOUT;
    loop {
        let mut found = None;
        inbox.drain(|m| {
            if found.is_none() && want(m) {
                found = Some(*m);
            }
        })?;
        if let Some(m) = found {
            return Ok(m);
        }
        if ctx.stop.load(std::sync::atomic::Ordering::Relaxed) {
            anyhow::bail!("stopped while waiting for {what}");
        }
        if Instant::now() > deadline {
            anyhow::bail!("no {what} within {NODE_TIMEOUT:?}: is that node running?");
        }
        inbox.wait(Duration::from_millis(50))?;
    }
}

/// The nodes the simulator drives.
pub const PIPELINE: [NodeId; 5] = [
    NodeId::Perception,
    NodeId::Prediction,
    NodeId::Decision,
    NodeId::Supervisor,
    NodeId::Actuation,
];

/// Waits until every node of `needed` has announced itself on `sonic/health`.
pub fn wait_for_nodes(health: &Inbox<ipc::Health>, needed: &[NodeId]) -> anyhow::Result<()> {
    let mut seen = vec![false; needed.len()];
    let deadline = Instant::now() + NODE_TIMEOUT;
    while !seen.iter().all(|s| *s) {
        health.drain(|h| {
            if let Some(i) = needed.iter().position(|n| *n as u32 == h.node) {
                seen[i] = true;
            }
        })?;
        if Instant::now() > deadline {
            let missing: Vec<&str> = needed
                .iter()
                .zip(seen)
                .filter(|(_, s)| !s)
                .map(|(n, _)| n.name())
                .collect();
            anyhow::bail!(
                "nodes not running after {NODE_TIMEOUT:?}: {}",
                missing.join(", ")
            );
        }
        health.wait(Duration::from_millis(50))?;
    }
    Ok(())
}

/// Runs the episodes on `devices` (started by [`Devices::open`] with the same `opts`, their nodes
/// running) and returns their metrics.
pub fn run(
    ctx: &Ctx,
    opts: &SimOptions,
    devices: &Devices,
    mut on_episode: impl FnMut(&EpisodeMetrics),
) -> anyhow::Result<Vec<EpisodeMetrics>> {
    let node: iceoryx2::prelude::Node<Svc> = ipc::node("sonicd-sim", ctx.ipc_config.as_deref())?;
    let (odom_out, clock_out, cmd_out) = (
        ODOM.outbox(&node)?,
        CLOCK.outbox(&node)?,
        COMMAND.outbox(&node)?,
    );
    let scan_out = match &devices.lidar {
        None => ScanOut::Topic(Box::new(SCAN.outbox(&node)?)),
        Some(emulated) => ScanOut::Emulator(emulated),
    };
    let (decisions, wheels, health) = (
        DECISION.inbox(&node)?,
        WHEELS.inbox(&node)?,
        HEALTH.inbox(&node)?,
    );
    let recorded = if ctx.cfg.recorder.enabled {
        Some(RECORDED.inbox(&node)?)
    } else {
        None
    };
    let recorder = recorded.as_ref().map(|_| NodeId::Recorder);
    wait_for_nodes(&health, &[&PIPELINE[..], recorder.as_slice()].concat())?;

    let mut sim = SimWorld::new(&opts.world, &opts.lidar, &ctx.cfg, opts.seed)?;
    let mut results = Vec::with_capacity(opts.episodes as usize);
    let wall_start = Instant::now();
    // The board moves in wall time: its runs keep the wall-clock rate.
    let realtime = opts.realtime || devices.base.is_some();

    for _ in 0..opts.episodes {
        cmd_out.publish(&sim.start_episode())?;
        // What the board did between episodes is not the new episode's motion.
        let mut board = devices.base.as_ref().map(BaseWatch::new);
        loop {
            odom_out.publish(&sim.odom())?;
            let scan_header = match &scan_out {
                ScanOut::Topic(out) => {
                    let scan = sim.scan();
                    out.publish(scan)?;
                    scan.header
                }
                ScanOut::Emulator(emulated) => {
                    let (header, scan) = sim.laser_scan();
                    emulated.post(header, scan);
                    header
                }
            };
            wait_for(ctx, &decisions, "decision", |d| {
                d.header.source_stamp_ns == scan_header.stamp_ns
                    && d.header.epoch == scan_header.epoch
            })?;
            for j in 0..sim.ticks_per_step() {
                if j > 0 {
                    odom_out.publish(&sim.odom())?;
                }
                clock_out.publish(&sim.clock())?;
                let tick = sim.now_ns();
                let cmd = wait_for(ctx, &wheels, "wheel command", |w| w.header.stamp_ns == tick)?;
                if let Some(r) = &recorded {
                    wait_for(ctx, r, "the recorder", |h| h.stamp_ns >= tick)?;
                }
                match &mut board {
                    Some(b) => sim.advance(b.moved() / sim.tick_s()),
                    None => sim.drive(&cmd),
                }
                if realtime {
                    let due = Duration::from_nanos(sim.now_ns());
                    if let Some(wait) = due.checked_sub(wall_start.elapsed()) {
                        std::thread::sleep(wait);
                    }
                }
            }
            if let Some(done) = sim.finish_step() {
                on_episode(&done);
                results.push(done);
                break;
            }
        }
    }
    Ok(results)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use sonic_drivers::rplidar::LidarDriver;
    use sonic_sim::lidar::{LaserPose, Lidar, PersonShape};

    fn person(x: f64, y: f64) -> PersonShape {
        PersonShape {
            pos: Vector2::new(x, y),
            vel: Vector2::zeros(),
            radius_m: 0.3,
            walked_m: 0.0,
        }
    }

    /// The next revolution the lidar node would publish, with its header; `previous` is the
    /// step's scan it published before.
    fn next_step(
        driver: &mut LidarDriver,
        feed: &mut EmulatedLidar,
        previous: &sonic_models::Scan,
    ) -> (ipc::Header, sonic_models::Scan) {
        let mut scan = sonic_models::Scan::default();
        let deadline = Instant::now() + Duration::from_secs(10);
        while Instant::now() < deadline {
            if let Ok(meta) = driver.next_scan(&mut scan, Duration::from_millis(100)) {
                if let Some(h) = feed.header(&meta).unwrap() {
                    return (h, scan);
                }
                // A revolution the node does not publish is empty or repeats the step it read.
                let ranges =
                    |s: &sonic_models::Scan| s.points.iter().map(|p| p.range_m).collect::<Vec<_>>();
                assert!(
                    scan.points.iter().all(|p| p.range_m == 0.0)
                        || ranges(&scan) == ranges(previous),
                    "a dropped revolution had returns of another step"
                );
            }
        }
        panic!("no step's revolution within 10 s");
    }

    #[test]
    fn each_step_crosses_the_wire_once_as_one_revolution() {
        let laser = LidarConfig::default();
        let sim = Lidar::new(&laser).unwrap();
        let mut emulated = EmulatedLidar::spawn(&laser).unwrap();
        let mut driver = LidarDriver::spawn(emulated.driver_config()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut previous = sonic_models::Scan::default();
        for (k, people) in [
            [person(2.0, 0.5), person(-1.0, 3.0)],
            [person(0.5, -2.0), person(4.0, 4.0)],
        ]
        .iter()
        .enumerate()
        {
            let mut sent = sonic_models::Scan::default();
            sim.scan(&LaserPose::default(), people, &mut rng, k as f64, &mut sent);
            let header = ipc::Header {
                seq: k as u64 + 7,
                stamp_ns: k as u64 * 250_000_000,
                source_stamp_ns: k as u64 * 250_000_000,
                epoch: 1,
                reserved: 0,
            };
            emulated.post(header, &sent);
            let (got_header, got) = next_step(&mut driver, &mut emulated, &previous);
            assert_eq!(got_header, header);
            // One sample per beam, on the beam's bearing, the range to the quarter millimetre.
            assert_eq!(got.points.len(), sent.points.len());
            let returns = sent
                .points
                .iter()
                .filter(|p| p.range_m.is_finite() && p.range_m > 0.0);
            assert!(returns.count() > 10);
            for p in &got.points {
                let beam = (f64::from(p.angle_rad) / (std::f64::consts::TAU / laser.beams as f64))
                    .round() as usize
                    % sent.points.len();
                let s = sent.points[beam];
                let d = f64::from(p.angle_rad) - s.angle_rad as f64;
                assert!(
                    d.rem_euclid(std::f64::consts::TAU)
                        .min((-d).rem_euclid(std::f64::consts::TAU))
                        < 1e-3
                );
                if s.range_m.is_finite() && s.range_m > 0.0 {
                    assert!((p.range_m - s.range_m).abs() <= 0.00013, "{p:?} vs {s:?}");
                    assert_eq!(p.quality, s.quality);
                } else {
                    assert_eq!((p.range_m, p.quality), (0.0, 0));
                }
            }
            previous = got;
        }
    }
}
