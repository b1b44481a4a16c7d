//! Helpers shared by the end-to-end tests (each test binary uses a subset of them).
#![allow(dead_code)]

use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

/// The binaries under test.
pub const SONICD: &str = env!("CARGO_BIN_EXE_sonicd");
/// See [`SONICD`].
pub const SONICCTL: &str = env!("CARGO_BIN_EXE_sonicctl");

/// A temporary folder of this test process, `tag` telling the tests apart.
pub fn temp_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sonicd-e2e-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// An iceoryx2 config of our own, with a private root path, so that tests running in parallel
/// never see each other's services.
pub fn private_ipc(tag: &str) -> PathBuf {
    let dir = temp_dir(tag);
    let shipped = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/iceoryx2.toml"
    ))
    .unwrap();
    let text = shipped.replace(
        "root-path = \"/tmp/iceoryx2/\"",
        &format!("root-path = \"{}/iox/\"", dir.display()),
    );
    assert_ne!(text, shipped, "the shipped config's root-path line changed");
    let path = dir.join("iceoryx2.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// The metrics row `sonicd --sim` prints.
pub fn metrics_line(stdout: &str) -> String {
    stdout
        .lines()
        .find(|l| l.starts_with("| sonicd"))
        .unwrap_or_else(|| panic!("no metrics row in {stdout}"))
        .to_owned()
}

/// The numbers of a metrics row (its stack and scenario cells left out).
pub fn numbers(row: &str) -> Vec<String> {
    row.split('|')
        .skip(3)
        .map(|c| c.trim().to_owned())
        .collect()
}

/// Runs `sonicd --sim ARGS` to the end on the private iceoryx2 of `ipc` and returns its metrics
/// row and its log; a failed run fails the test with the log.
pub fn run_sim(ipc: &Path, args: &[&str]) -> (String, String) {
    let out = Command::new(SONICD)
        .args(["--sim", "--ipc-config", ipc.to_str().unwrap()])
        .args(args)
        .env("NO_COLOR", "1")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{stderr}");
    (metrics_line(&String::from_utf8_lossy(&out.stdout)), stderr)
}

/// Child processes killed when the test ends, passed or not.
pub struct Killed(pub Vec<Child>);

impl Drop for Killed {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// `sonicd --sim ARGS` on the private iceoryx2 of `ipc`, in the background, its output discarded.
pub fn spawn_sim(ipc: &Path, args: &[&str]) -> Child {
    Command::new(SONICD)
        .args(["--ipc-config", ipc.to_str().unwrap(), "--sim"])
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

/// The pipeline's nodes as `sonicd node NAME --sim` processes, for `sonicd --sim --external-nodes`.
pub fn pipeline_processes(ipc: &Path) -> Killed {
    Killed(
        [
            "perception",
            "prediction",
            "decision",
            "supervisor",
            "actuation",
        ]
        .iter()
        .map(|n| spawn_sim(ipc, &["node", n]))
        .collect(),
    )
}

/// Runs `sonicctl` against the daemon on `ipc`: whether it succeeded, and what it printed.
pub fn sonicctl(ipc: &Path, args: &[&str]) -> (bool, String) {
    let ipc = ["--ipc-config", ipc.to_str().unwrap()];
    let (code, out) = sonicctl_env(&[&ipc[..], args].concat(), &[]);
    (code == Some(0), out)
}

/// Runs `sonicctl ARGS` with the environment variables `env`: its exit status, and what it
/// printed.
pub fn sonicctl_env(args: &[&str], env: &[(&str, &Path)]) -> (Option<i32>, String) {
    let out = Command::new(SONICCTL)
        .args(args)
        .envs(env.iter().copied())
        .output()
        .unwrap();
    (
        out.status.code(),
        format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ),
    )
}

/// The `[realtime]` section of a fault test's daemon config: the settings off, unless the
/// environment sets `SONICD_TEST_REALTIME=1`, which keeps the embedded ones (SCHED_FIFO 40 and
/// mlockall, as on the robot). `tests/fault-matrix.sh` runs the fault tests both ways.
pub fn realtime_section() -> &'static str {
    if std::env::var("SONICD_TEST_REALTIME").as_deref() == Ok("1") {
        ""
    } else {
        "[realtime]\nfifo_priority = 0\nlock_memory = false\n"
    }
}

/// A hardware-mode config in `dir` for a daemon with absent devices (the drivers keep trying in
/// the background and the supervisor holds the robot), no realtime settings and no recording
/// unless asked.
pub fn robot_config(dir: &Path) -> PathBuf {
    let path = dir.join("sonicd.toml");
    std::fs::write(
        &path,
        format!(
            "[devices]\nlidar = \"{0}/no-lidar\"\nmotor = \"{0}/no-board\"\n\
             [recorder]\nenabled = false\n[realtime]\nfifo_priority = 0\nlock_memory = false\n",
            dir.display()
        ),
    )
    .unwrap();
    path
}

/// A socket in `dir` to give a daemon as `NOTIFY_SOCKET`, as systemd does, and its path; reads
/// time out after `timeout`.
pub fn notify_socket(dir: &Path, timeout: Duration) -> (PathBuf, UnixDatagram) {
    let path = dir.join("notify.sock");
    let _ = std::fs::remove_file(&path);
    let socket = UnixDatagram::bind(&path).unwrap();
    socket.set_read_timeout(Some(timeout)).unwrap();
    (path, socket)
}

/// One node of the hardware-mode pipeline as a process of its own: `sonicd node NAME` with the
/// config file `config` on the private iceoryx2 of `ipc`, its log appended to `log`.
pub fn spawn_robot_node(config: &Path, ipc: &Path, name: &str, log: &Path) -> Child {
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .unwrap();
    Command::new(SONICD)
        .args(["--config", config.to_str().unwrap()])
        .args(["--ipc-config", ipc.to_str().unwrap()])
        .args(["node", name])
        .env("NO_COLOR", "1")
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap()
}

/// Sends `signal` (SIGKILL, SIGSTOP, SIGCONT, ...) to `child`.
pub fn signal(child: &Child, signal: i32) {
    // SAFETY: kill(2) on the pid of a child not yet waited for (so not reused) touches nothing
    // in this process.
    let r = unsafe { libc::kill(child.id() as libc::pid_t, signal) };
    assert_eq!(r, 0, "kill({}, {signal})", child.id());
}

/// What the emulated LiDAR sees from where the simulated base is: two people standing 2.5 m to
/// the sides of the robot's way along the x axis.
pub fn scene(
    base: std::sync::Arc<sonic_drivers::rosmaster::SimBase>,
) -> impl FnMut(f64, &mut sonic_models::Scan) + Send + 'static {
    let lidar = sonic_sim::lidar::Lidar::new(&sonic_sim::lidar::LidarConfig::default()).unwrap();
    let people = [(3.0, 2.5), (6.0, -2.5)].map(|(x, y)| sonic_sim::lidar::PersonShape {
        pos: nalgebra::Vector2::new(x, y),
        vel: nalgebra::Vector2::zeros(),
        radius_m: 0.3,
        walked_m: 0.0,
    });
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(3);
    move |t, scan| {
        let s = base.state();
        let pose = sonic_sim::lidar::LaserPose {
            pos: nalgebra::Vector2::new(s.x_m, s.y_m),
            yaw_rad: s.yaw_rad,
        };
        lidar.scan(&pose, &people, &mut rng, t, scan);
    }
}

/// The simulated ROSMASTER board and the RPLIDAR emulator, each on a pty, the emulator scanning
/// [`scene`] from where the board's base is, at the config's scan rate.
pub fn devices(
    cfg: &sonicd::config::Config,
) -> (
    std::sync::Arc<sonic_drivers::rosmaster::SimBase>,
    sonic_drivers::rplidar::Emulator,
) {
    let base = std::sync::Arc::new(
        sonic_drivers::rosmaster::SimBase::spawn(sonicd::sim::board_config(cfg)).unwrap(),
    );
    let emulator = sonic_drivers::rplidar::Emulator::spawn(
        sonic_drivers::rplidar::EmulatorConfig {
            scan_rate_hz: cfg.rates.scan_hz,
            ..sonic_drivers::rplidar::EmulatorConfig::default()
        },
        scene(base.clone()),
    )
    .unwrap();
    (base, emulator)
}
