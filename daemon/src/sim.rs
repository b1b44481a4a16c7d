//! `sonicd --sim`: the whole stack against the simulator. The simulator stands in for the LiDAR and
//! the base and is the clock: for each world step it publishes the robot's odometry and a simulated
//! scan, waits for the decision made from that scan, then runs the control periods of the step one
//! by one (a clock tick, the supervisor's verdict, the actuation node's wheel command, which it
//! integrates with Mecanum forward kinematics), and finally steps the humans with the motion the
//! base really made. Each wait is on the node's own output, so the run is deterministic and as
//! fast as the nodes are.

use std::time::{Duration, Instant};

use nalgebra::Vector2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sonic_ipc::services::*;
use sonic_ipc::{self as ipc, Inbox, NodeId, Svc};
use sonic_models::actuation::forward_kinematics;
use sonic_sim::eval::episode_seed;
use sonic_sim::lidar::{LaserPose, Lidar, LidarConfig};
use sonic_sim::metrics::{EpisodeMetrics, EpisodeRecorder};
use sonic_sim::world::{MAX_HUMANS, World, WorldConfig};

use crate::nodes::secs;
use crate::runtime::Ctx;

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

/// Waits until every pipeline node has announced itself on `sonic/health`.
pub fn wait_for_nodes(health: &Inbox<ipc::Health>) -> anyhow::Result<()> {
    let needed = [
        NodeId::Perception,
        NodeId::Prediction,
        NodeId::Decision,
        NodeId::Supervisor,
        NodeId::Actuation,
    ];
    let mut seen = [false; 5];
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

/// Runs the episodes and returns their metrics.
pub fn run(
    ctx: &Ctx,
    opts: &SimOptions,
    mut on_episode: impl FnMut(&EpisodeMetrics),
) -> anyhow::Result<Vec<EpisodeMetrics>> {
    let node: iceoryx2::prelude::Node<Svc> = ipc::node("sonicd-sim", ctx.ipc_config.as_deref())?;
    let (odom_out, scan_out, clock_out, cmd_out) = (
        ODOM.outbox(&node)?,
        SCAN.outbox(&node)?,
        CLOCK.outbox(&node)?,
        COMMAND.outbox(&node)?,
    );
    let (decisions, wheels, health) = (
        DECISION.inbox(&node)?,
        WHEELS.inbox(&node)?,
        HEALTH.inbox(&node)?,
    );
    wait_for_nodes(&health)?;

    let mut world = World::new(&opts.world)?;
    let lidar = Lidar::new(&opts.lidar)?;
    let actuator = ctx.cfg.actuator();
    let dt = opts.world.dt_s;
    let ticks_per_step = (dt * ctx.cfg.rates.actuation_hz).round().max(1.0) as u32;
    let tick_ns = (dt * 1e9) as u64 / u64::from(ticks_per_step);
    let mut now_ns = 0u64;
    let mut seq = 0u64;
    let mut scan = Box::<ipc::Scan>::default();
    let mut sim_scan = sonic_models::Scan::default();
    let mut shapes = heapless::Vec::<_, MAX_HUMANS>::new();
    let mut results = Vec::with_capacity(opts.episodes as usize);
    let wall_start = Instant::now();

    for k in 0..opts.episodes {
        let seed = episode_seed(opts.seed, k);
        world.reset(seed);
        let mut noise = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_1da5);
        let epoch = k + 1;
        let header = |seq: u64, stamp_ns: u64| ipc::Header {
            seq,
            stamp_ns,
            source_stamp_ns: stamp_ns,
            epoch,
            reserved: 0,
        };
        let goal = world.robot().goal;
        seq += 1;
        cmd_out.publish(&ipc::Command {
            header: header(seq, now_ns),
            kind: ipc::CommandKind::Goal as u32,
            xy: [goal.x as f32, goal.y as f32],
        })?;
        let mut recorder = EpisodeRecorder::default();
        let mut vel = Vector2::zeros();
        loop {
            let start = world.robot().pos;
            let mut pos = start;
            let odom = |seq, stamp_ns, pos: Vector2<f64>, vel: Vector2<f64>| ipc::Odometry {
                header: header(seq, stamp_ns),
                pos_m: [pos.x as f32, pos.y as f32],
                vel_mps: [vel.x as f32, vel.y as f32],
                ..Default::default()
            };
            seq += 1;
            odom_out.publish(&odom(seq, now_ns, pos, vel))?;
            world.person_shapes(&mut shapes);
            lidar.scan(
                &LaserPose { pos, yaw_rad: 0.0 },
                &shapes,
                &mut noise,
                secs(now_ns),
                &mut sim_scan,
            );
            scan.header = header(seq, now_ns);
            scan.count = sim_scan.points.len() as u32;
            for (d, p) in scan.points.iter_mut().zip(&sim_scan.points) {
                *d = ipc::ScanPoint {
                    angle_rad: p.angle_rad,
                    range_m: p.range_m,
                    quality: u32::from(p.quality),
                };
            }
            scan_out.publish(&scan)?;
            let scan_ns = now_ns;
            wait_for(ctx, &decisions, "decision", |d| {
                d.header.source_stamp_ns == scan_ns && d.header.epoch == epoch
            })?;
            for j in 0..ticks_per_step {
                if j > 0 {
                    seq += 1;
                    odom_out.publish(&odom(seq, now_ns, pos, vel))?;
                }
                seq += 1;
                clock_out.publish(&header(seq, now_ns))?;
                let tick = now_ns;
                let cmd = wait_for(ctx, &wheels, "wheel command", |w| w.header.stamp_ns == tick)?;
                let twist = forward_kinematics(&actuator, &cmd.wheels_rad_s.map(f64::from));
                // The base's yaw stays 0 (no rotation is ever commanded): base frame = world frame.
                vel = Vector2::new(twist.vx_mps, twist.vy_mps);
                pos += vel * (tick_ns as f64 * 1e-9);
                now_ns += tick_ns;
                if opts.realtime {
                    let due = Duration::from_nanos(now_ns);
                    if let Some(wait) = due.checked_sub(wall_start.elapsed()) {
                        std::thread::sleep(wait);
                    }
                }
            }
            let out = world.step((pos - start) / dt);
            let moved = (world.robot().pos - start).norm();
            if let Some(done) = recorder.record(seed, out.event, out.event_time_s, moved) {
                on_episode(&done);
                results.push(done);
                break;
            }
        }
    }
    Ok(results)
}
