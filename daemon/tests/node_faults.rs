//! Node faults in the process layout: the hardware-mode pipeline as one `sonicd node NAME` process
//! per node (lidar, perception, prediction, decision, supervisor, actuation), its devices the
//! RPLIDAR emulator and the simulated ROSMASTER board on ptys, the board's line through a tap that
//! decodes the wheel frames the board receives. While the robot drives towards a far goal, one
//! node is killed (SIGKILL) or hung (SIGSTOP). All-zero duties must then reach the board within
//! `robot.stop_within_s` after the threshold of the fault that the config makes apply first (stale
//! data in the supervisor; for the supervisor itself, `supervisor.dead_node_s` without a verdict in
//! the actuation node), and no non-zero frame may follow while the node is gone.
//!
//! What happens after is tested too: nothing restarts a node and nothing exits, so the robot
//! stays stopped with the fault shown. A killed node started again (as a per-node unit would) and
//! a hung one continued (SIGCONT) give a driving robot again, except that a new decision node
//! starts in `modes.initial` (stop) and waits for the operator's goal.

mod common;

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::Child;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use common::{
    Killed, devices, private_ipc, realtime_section, signal, sonicctl, spawn_robot_node, temp_dir,
};
use iceoryx2::prelude::Node;
use sonic_drivers::pty::{PtyDevice, is_hangup};
use sonic_drivers::rosmaster::driver::{MotorConfig, duty_for};
use sonic_drivers::rosmaster::protocol::ID_TO_BOARD;
use sonic_drivers::rosmaster::{Command as BoardCommand, FrameDecoder};
use sonic_drivers::rplidar::Emulator;
use sonic_ipc::services::{DECISION, HEALTH, PREDICTIONS, SCAN, WHEELS};
use sonic_ipc::{self as ipc, Fault, Inbox, NodeId, Svc};
use sonicd::config::Config;
use sonicd::runtime::ROBOT_NODES;
use sonicd::runtime::monotonic_ns;

/// One scenario at a time: each runs seven processes and three device threads, and the timings
/// are only meaningful when they do not compete with another scenario's for the cores.
fn one_at_a_time() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|p| p.into_inner())
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Wheel frames the board received, with their arrival times (CLOCK_MONOTONIC ns).
type Frames = Arc<Mutex<Vec<(u64, [i8; 4])>>>;

/// The board's serial line: forwards the bytes both ways and decodes the wheel frames the board
/// receives, stamped on CLOCK_MONOTONIC when read.
struct BoardTap {
    path: PathBuf,
    wheels: Frames,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl BoardTap {
    fn new(device: &Path) -> BoardTap {
        let poll = Duration::from_millis(1);
        let mut host = PtyDevice::open(None, poll).unwrap();
        let mut dev = serialport::new(device.to_string_lossy(), 115_200)
            .timeout(poll)
            .open_native()
            .unwrap();
        let path = host.client_path().to_path_buf();
        let wheels = Frames::default();
        let stop = Arc::new(AtomicBool::new(false));
        let (w, st) = (wheels.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            let mut decoder = FrameDecoder::new(ID_TO_BOARD);
            let mut buf = [0u8; 4096];
            while !st.load(Ordering::Relaxed) {
                match host.port().read(&mut buf) {
                    Ok(n) => {
                        let now = monotonic_ns();
                        let mut g = lock(&w);
                        decoder.feed(&buf[..n], |function, payload| {
                            if let Ok(BoardCommand::Motor(d)) =
                                BoardCommand::parse(function, payload)
                            {
                                g.push((now, d));
                            }
                        });
                        drop(g);
                        let _ = dev.write_all(&buf[..n]);
                    }
                    // A node process that opens the line again comes after a hangup.
                    Err(e) if is_hangup(&e) => std::thread::sleep(poll),
                    Err(_) => {}
                }
                if let Ok(n) = dev.read(&mut buf) {
                    let _ = host.port().write_all(&buf[..n]);
                }
            }
        });
        BoardTap {
            path,
            wheels,
            stop,
            thread: Some(thread),
        }
    }
}

impl Drop for BoardTap {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// How a node fails.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Failure {
    /// SIGKILL.
    Killed,
    /// SIGSTOP (until SIGCONT).
    Hung,
}

/// The node processes, in the order of [`ROBOT_NODES`]; all are killed when the test ends.
struct Nodes {
    procs: Killed,
    config: PathBuf,
    ipc: PathBuf,
    dir: PathBuf,
}

impl Nodes {
    fn spawn(name: &str, config: &Path, ipc: &Path, dir: &Path) -> Child {
        spawn_robot_node(config, ipc, name, &dir.join(format!("{name}.log")))
    }

    fn index(name: &str) -> usize {
        ROBOT_NODES.iter().position(|n| *n == name).unwrap()
    }

    fn get(&mut self, name: &str) -> &mut Child {
        &mut self.procs.0[Self::index(name)]
    }

    /// Starts `name` again in place of its dead process.
    fn restart(&mut self, name: &str) {
        let child = Self::spawn(name, &self.config, &self.ipc, &self.dir);
        self.procs.0[Self::index(name)] = child;
    }

    /// The nodes whose processes have ended.
    fn ended(&mut self) -> Vec<&'static str> {
        ROBOT_NODES
            .iter()
            .zip(&mut self.procs.0)
            .filter_map(|(n, c)| c.try_wait().unwrap().map(|_| *n))
            .collect()
    }

    fn logs(&self) -> String {
        ROBOT_NODES
            .iter()
            .map(|n| {
                let text =
                    std::fs::read_to_string(self.dir.join(format!("{n}.log"))).unwrap_or_default();
                format!("--- {n}\n{text}")
            })
            .collect()
    }
}

/// The pipeline's processes on their two devices, and what the test sees of their topics.
struct Rig {
    // Dropped first: the nodes go before their devices.
    nodes: Nodes,
    cfg: Config,
    _emulator: Emulator,
    board_line: BoardTap,
    scans: Inbox<ipc::Scan>,
    predictions: Inbox<ipc::Predictions>,
    decisions: Inbox<ipc::Decision>,
    health: Inbox<ipc::Health>,
    wheel_cmds: Inbox<ipc::WheelCommand>,
    newest_scan_ns: u64,
    newest_predictions_ns: u64,
    newest_decision_ns: u64,
    /// The supervisor's verdicts: when, and the faults.
    verdicts: Vec<(u64, u32)>,
    /// The actuation node's commands: when, and the faults it stopped for.
    commands: Vec<(u64, u32)>,
    _node: Node<Svc>,
}

impl Rig {
    /// The rig once the robot drives steadily towards a far goal.
    fn driving(tag: &str) -> Rig {
        let cfg = Config::embedded().unwrap();
        let (base, emulator) = devices(&cfg);
        let board_line = BoardTap::new(&base.path());
        let dir = temp_dir(tag);
        let config = dir.join("sonicd.toml");
        std::fs::write(
            &config,
            format!(
                "[devices]\nlidar = \"{}\"\nmotor = \"{}\"\n[recorder]\nenabled = false\n{}",
                emulator.path().display(),
                board_line.path.display(),
                realtime_section()
            ),
        )
        .unwrap();
        let ipc = private_ipc(tag);
        let procs = ROBOT_NODES
            .iter()
            .map(|n| Nodes::spawn(n, &config, &ipc, &dir))
            .collect();
        let nodes = Nodes {
            procs: Killed(procs),
            config,
            ipc,
            dir,
        };
        let node = ipc::node("node-faults-test", Some(&nodes.ipc)).unwrap();
        let mut rig = Rig {
            cfg,
            _emulator: emulator,
            board_line,
            scans: SCAN.inbox(&node).unwrap(),
            predictions: PREDICTIONS.inbox(&node).unwrap(),
            decisions: DECISION.inbox(&node).unwrap(),
            health: HEALTH.inbox(&node).unwrap(),
            wheel_cmds: WHEELS.inbox(&node).unwrap(),
            newest_scan_ns: 0,
            newest_predictions_ns: 0,
            newest_decision_ns: 0,
            verdicts: Vec::new(),
            commands: Vec::new(),
            _node: node,
            nodes,
        };
        rig.goal();
        rig.drive();
        rig
    }

    /// Gives the far goal (`sonicctl` waits until the decision node shows it).
    fn goal(&mut self) {
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            let (ok, out) = sonicctl(&self.nodes.ipc, &["--timeout-s", "2", "goal", "100", "0"]);
            if ok {
                return;
            }
            assert!(
                Instant::now() < deadline,
                "the nodes never took the goal: {out}\n{}",
                self.nodes.logs()
            );
        }
    }

    /// Follows the topics while waiting `d`.
    fn watch(&mut self, d: Duration) {
        let until = Instant::now() + d;
        loop {
            let newest = |n: &mut u64, h: &ipc::Header| *n = (*n).max(h.stamp_ns);
            self.scans
                .drain(|s| newest(&mut self.newest_scan_ns, &s.header))
                .unwrap();
            self.predictions
                .drain(|p| newest(&mut self.newest_predictions_ns, &p.header))
                .unwrap();
            self.decisions
                .drain(|d| newest(&mut self.newest_decision_ns, &d.header))
                .unwrap();
            self.health
                .drain(|h| {
                    if h.node == NodeId::Supervisor as u32 && h.header.seq > 0 {
                        self.verdicts.push((h.header.stamp_ns, h.faults));
                    }
                })
                .unwrap();
            self.wheel_cmds
                .drain(|c| self.commands.push((c.header.stamp_ns, c.stop_faults)))
                .unwrap();
            if Instant::now() >= until {
                return;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// Wheel frames received since `from_ns`, in arrival order.
    fn wheels_since(&self, from_ns: u64) -> Vec<(u64, [i8; 4])> {
        lock(&self.board_line.wheels)
            .iter()
            .filter(|w| w.0 >= from_ns)
            .copied()
            .collect()
    }

    /// Faults `of` (the supervisor's verdicts or the actuation's commands) since `from_ns`, named.
    fn named(of: &[(u64, u32)], from_ns: u64) -> Vec<&'static str> {
        let bits = of
            .iter()
            .filter(|v| v.0 >= from_ns)
            .fold(0, |bits, v| bits | v.1);
        Fault::in_bits(bits).map(Fault::name).collect()
    }

    /// Waits until the board has been driven (no zero frame) with no fault for a whole second;
    /// returns when the first non-zero frame after `from_ns` arrived.
    fn drive_since(&mut self, from_ns: u64) -> u64 {
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            self.watch(Duration::from_millis(100));
            let second_ago = monotonic_ns() - 1_000_000_000;
            let recent = self.wheels_since(second_ago);
            let verdicts = self.verdicts.iter().filter(|v| v.0 >= second_ago).count();
            if recent.len() >= 40
                && recent.iter().all(|w| w.1 != [0; 4])
                && verdicts >= 40
                && Self::named(&self.verdicts, second_ago).is_empty()
            {
                let moved = self.wheels_since(from_ns);
                return moved.iter().find(|w| w.1 != [0; 4]).map_or(0, |w| w.0);
            }
            assert!(
                Instant::now() < deadline,
                "the robot never drove steadily; logs:\n{}",
                self.nodes.logs()
            );
        }
    }

    fn drive(&mut self) {
        self.drive_since(monotonic_ns());
    }

    /// When the threshold of the fault that applies first is passed, and which fault it is: for a
    /// dead supervisor the actuation node's own `dead_node_s` after the last verdict, otherwise
    /// the earliest of the supervisor's stale-data thresholds.
    fn threshold(&self, node: &str) -> (Fault, u64) {
        let ns = |s: f64| (s * 1e9) as u64;
        let s = &self.cfg.supervisor;
        if node == "supervisor" {
            let last = self.verdicts.last().map_or(0, |v| v.0);
            return (Fault::DeadNode, last + ns(s.dead_node_s));
        }
        [
            (
                Fault::StaleScan,
                self.newest_scan_ns + ns(self.cfg.stale_scan_s()),
            ),
            (
                Fault::StalePredictions,
                self.newest_predictions_ns + ns(s.stale_predictions_s),
            ),
            (
                Fault::StaleDecision,
                self.newest_decision_ns + ns(s.stale_decision_s),
            ),
        ]
        .into_iter()
        .min_by_key(|t| t.1)
        .unwrap()
    }
}

fn ms(ns: u64, from: u64) -> f64 {
    (ns as f64 - from as f64) / 1e6
}

/// Fails `node` as `failure` says while the robot drives, and checks the stop, that the robot
/// stays stopped, and how it comes back (see the module documentation).
fn node_fault(node: &'static str, failure: Failure, expected: Fault) {
    let _one = one_at_a_time();
    let tag = format!("node-{node}-{failure:?}").to_lowercase();
    let mut rig = Rig::driving(&tag);
    let cfg = rig.cfg.clone();
    let stop_ns = (cfg.robot.stop_within_s * 1e9) as u64;
    let fault_ns = monotonic_ns();
    match failure {
        Failure::Killed => {
            let child = rig.nodes.get(node);
            child.kill().unwrap();
            child.wait().unwrap();
        }
        Failure::Hung => signal(rig.nodes.get(node), libc::SIGSTOP),
    }
    // Every threshold, the stop, and then a second in which the wheels must stay stopped: time
    // for a stale command to come back (the actuation's own check fires at `dead_node_s`).
    rig.watch(Duration::from_secs_f64(
        cfg.supervisor.dead_node_s + cfg.robot.stop_within_s + 1.0,
    ));
    let (fault, threshold_ns) = rig.threshold(node);
    let logs = rig.nodes.logs();
    assert_eq!(fault, expected, "{node}: another fault applies first");
    assert!(
        threshold_ns > fault_ns,
        "{node}: threshold before the fault"
    );
    let frames = rig.wheels_since(fault_ns);
    let first_zero = frames.iter().position(|w| w.1 == [0; 4]);
    let Some(first_zero) = first_zero else {
        panic!("{node} {failure:?}: the wheels never stopped; frames {frames:?}\n{logs}");
    };
    let zero_ns = frames[first_zero].0;
    eprintln!(
        "node fault: {node} {failure:?}: zero wheels at the board {:.1} ms after the fault, {:.1} \
         ms after the threshold ({} at {:.1} ms after the fault)",
        ms(zero_ns, fault_ns),
        ms(zero_ns, threshold_ns),
        fault.name(),
        ms(threshold_ns, fault_ns)
    );
    assert!(
        zero_ns <= threshold_ns + stop_ns,
        "{node} {failure:?}: zero {:.1} ms after the threshold, limit {:.0} ms\n{logs}",
        ms(zero_ns, threshold_ns),
        cfg.robot.stop_within_s * 1e3
    );
    if node == "supervisor" {
        // Before the actuation node's own check, its motor driver stopped the wheels when the
        // commands stopped coming.
        let hold_ns = (MotorConfig::default().command_timeout_s * 1e9) as u64;
        let last_verdict_ns = threshold_ns - (cfg.supervisor.dead_node_s * 1e9) as u64;
        assert!(
            zero_ns > last_verdict_ns + hold_ns,
            "supervisor {failure:?}: stopped before the motor driver's command timeout"
        );
    } else {
        assert!(
            zero_ns > threshold_ns,
            "{node} {failure:?}: stopped before the threshold\n{logs}"
        );
    }
    // Frames read in one batch share a stamp, so the ramp's last non-zero frames may carry the
    // zero frame's: judge the frames from the first zero one on, in arrival order.
    let after = &frames[first_zero..];
    let period_ns = (cfg.actuation_period_s() * 1e9) as u64;
    let held_ns = frames.last().unwrap().0 - zero_ns;
    assert!(
        after.len() as u64 >= held_ns / period_ns * 8 / 10 && held_ns > 900_000_000,
        "{node} {failure:?}: {} frames in {:.0} ms after the stop",
        after.len(),
        held_ns as f64 / 1e6
    );
    let moved: Vec<_> = after.iter().filter(|w| w.1 != [0; 4]).collect();
    assert!(
        moved.is_empty(),
        "{node} {failure:?}: a non-zero command after the stop: {:?} ({:.1} ms after the \
         threshold); actuation's stop faults {:?}\n{logs}",
        moved[0],
        ms(moved[0].0, threshold_ns),
        Rig::named(&rig.commands, zero_ns)
    );
    if node == "supervisor" {
        // The actuation node stopped on its own, and says why.
        assert!(
            Rig::named(&rig.commands, threshold_ns).contains(&Fault::DeadNode.name()),
            "actuation's stop faults after the threshold: {:?}",
            Rig::named(&rig.commands, threshold_ns)
        );
    } else {
        // The supervisor holds the fault while the node is gone.
        let last = rig.verdicts.last().unwrap();
        assert!(
            last.1 & expected as u32 != 0,
            "{node}: the last verdict's faults: {:?}",
            Fault::in_bits(last.1).map(Fault::name).collect::<Vec<_>>()
        );
    }
    // Nothing exits and nothing starts the node again: the robot stays stopped.
    let ended = rig.nodes.ended();
    match failure {
        Failure::Killed => assert_eq!(ended, vec![node], "processes that ended\n{logs}"),
        Failure::Hung => assert_eq!(ended, Vec::<&str>::new(), "processes that ended\n{logs}"),
    }
    // How it comes back.
    let back_ns = monotonic_ns();
    match failure {
        Failure::Killed => rig.nodes.restart(node),
        Failure::Hung => signal(rig.nodes.get(node), libc::SIGCONT),
    }
    let mut since = match failure {
        Failure::Killed => "the node was started again",
        Failure::Hung => "the node was continued",
    };
    let mut from_ns = back_ns;
    if node == "decision" && failure == Failure::Killed {
        // A new decision node starts in `modes.initial` (stop): it decides, and the robot stays
        // stopped until the operator gives the goal again.
        let deadline = Instant::now() + Duration::from_secs(10);
        while rig.newest_decision_ns < back_ns {
            assert!(Instant::now() < deadline, "no new decision\n{logs}");
            rig.watch(Duration::from_millis(10));
        }
        eprintln!(
            "node fault: decision Killed: the new decision node decides {:.1} ms after its start",
            ms(rig.newest_decision_ns, back_ns)
        );
        rig.watch(Duration::from_millis(500));
        let stopped = rig.wheels_since(back_ns);
        assert!(
            stopped.len() >= 20 && stopped.iter().all(|w| w.1 == [0; 4]),
            "a new decision node drove without a goal: {stopped:?}"
        );
        from_ns = monotonic_ns();
        since = "the goal was given again";
        rig.goal();
    }
    let moving_ns = rig.drive_since(from_ns);
    eprintln!(
        "node fault: {node} {failure:?}: driving again {:.1} ms after {since}",
        ms(moving_ns, from_ns),
    );
}

#[test]
fn a_killed_lidar_node_stops_the_wheels() {
    node_fault("lidar", Failure::Killed, Fault::StaleScan);
}

#[test]
fn a_killed_perception_node_stops_the_wheels() {
    node_fault("perception", Failure::Killed, Fault::StalePredictions);
}

#[test]
fn a_killed_prediction_node_stops_the_wheels() {
    node_fault("prediction", Failure::Killed, Fault::StalePredictions);
}

#[test]
fn a_killed_decision_node_stops_the_wheels() {
    node_fault("decision", Failure::Killed, Fault::StaleDecision);
}

#[test]
fn a_killed_supervisor_stops_the_wheels_through_the_actuation_node() {
    node_fault("supervisor", Failure::Killed, Fault::DeadNode);
}

#[test]
fn a_hung_decision_node_stops_the_wheels() {
    node_fault("decision", Failure::Hung, Fault::StaleDecision);
}

#[test]
fn a_hung_perception_node_stops_the_wheels() {
    node_fault("perception", Failure::Hung, Fault::StalePredictions);
}

#[test]
fn a_hung_supervisor_stops_the_wheels_through_the_actuation_node() {
    node_fault("supervisor", Failure::Hung, Fault::DeadNode);
}

/// A supervisor hung for longer than the motor driver's command timeout but shorter than
/// `dead_node_s`: the driver stops the wheels by itself, and when the verdicts come back the
/// actuation node starts again from rest, a comfort step at a time, not from the command it sent
/// before the hang.
#[test]
fn after_a_short_supervisor_hang_the_wheels_start_again_from_rest() {
    let _one = one_at_a_time();
    let mut rig = Rig::driving("node-supervisor-short-hang");
    let cfg = rig.cfg.clone();
    let hold_s = MotorConfig::default().command_timeout_s;
    let fault_ns = monotonic_ns();
    signal(rig.nodes.get("supervisor"), libc::SIGSTOP);
    rig.watch(Duration::from_secs_f64(
        (hold_s + cfg.supervisor.dead_node_s) / 2.0,
    ));
    let back_ns = monotonic_ns();
    signal(rig.nodes.get("supervisor"), libc::SIGCONT);
    rig.drive_since(back_ns);
    let frames = rig.wheels_since(fault_ns);
    let first_zero = frames.iter().position(|w| w.1 == [0; 4]).unwrap();
    assert!(
        frames[first_zero].0 < back_ns,
        "the driver did not stop the wheels during the hang"
    );
    eprintln!(
        "node fault: supervisor hung {:.0} ms: zero wheels at the board {:.1} ms after the fault",
        ms(back_ns, fault_ns),
        ms(frames[first_zero].0, fault_ns)
    );
    // Two comfort steps on each axis, as wheel duty: the actuation node may tick twice within
    // one of the driver's sends as the verdicts resume. The command from before the hang is a
    // cruise at `max_speed_mps`, several times more.
    let step_mps = cfg.robot.max_accel_mps2 * cfg.actuation_period_s();
    let wheel_radps = 2.0 * 2.0 * step_mps / cfg.base.wheel_radius_m;
    let limit = duty_for(wheel_radps as f32, cfg.base.max_wheel_radps).unsigned_abs() + 1;
    let restart = frames[first_zero..].iter().find(|w| w.1 != [0; 4]).unwrap();
    let peak = restart.1.iter().map(|d| d.unsigned_abs()).max().unwrap();
    assert!(
        peak <= limit,
        "the first command after the hang {:?} ({:.1} ms after SIGCONT) is more than two comfort \
         steps from rest (duty {limit})",
        restart.1,
        ms(restart.0, back_ns)
    );
}
