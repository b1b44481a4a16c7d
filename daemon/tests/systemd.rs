//! The systemd unit `config/sonicd.service`: `systemd-analyze verify` finds nothing wrong with it
//! (where the tool is installed; its required settings are checked in any case), its settings
//! agree with what sonicd needs (the configured devices, realtime limits), and the daemon pings
//! the watchdog well within `WatchdogSec`.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{Killed, SONICD, notify_socket, private_ipc, robot_config, temp_dir};
use sonicd::config::Config;

const UNIT: &str = include_str!("../../config/sonicd.service");
/// Where the unit expects the binary (the README's install step).
const INSTALLED: &str = "/usr/local/bin/sonicd";

/// `key=value` settings of `section`, in order (repeated keys repeat).
fn settings<'a>(unit: &'a str, section: &str) -> Vec<(&'a str, &'a str)> {
    let mut current = "";
    unit.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#') && !l.starts_with(';'))
        .filter_map(|l| {
            if let Some(name) = l.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
                current = name;
                return None;
            }
            let (k, v) = l.split_once('=')?;
            (current == section).then(|| (k.trim(), v.trim()))
        })
        .collect()
}

fn values<'a>(unit: &'a str, key: &str) -> Vec<&'a str> {
    settings(unit, "Service")
        .into_iter()
        .filter(|(k, _)| *k == key)
        .map(|(_, v)| v)
        .collect()
}

fn value<'a>(unit: &'a str, key: &str) -> Option<&'a str> {
    values(unit, key).last().copied()
}

/// A systemd time span (`2`, `2s`, `500ms`, `1min`).
fn time_span(v: &str) -> Duration {
    let split = v
        .find(|c: char| !c.is_ascii_digit() && c != '.')
        .unwrap_or(v.len());
    let (n, unit) = v.split_at(split);
    let n: f64 = n.parse().unwrap_or_else(|_| panic!("time span {v:?}"));
    let scale = match unit.trim() {
        "" | "s" | "sec" => 1.0,
        "ms" | "msec" => 1e-3,
        "min" | "m" => 60.0,
        other => panic!("time unit {other:?} in {v:?}"),
    };
    Duration::from_secs_f64(n * scale)
}

/// Everything sonicd needs from its unit that `systemd-analyze verify` does not check; returns
/// the problems found.
fn requirement_problems(unit: &str) -> Vec<String> {
    let cfg = Config::embedded().unwrap();
    let mut problems = Vec::new();
    let mut want = |ok: bool, what: &str| {
        if !ok {
            problems.push(what.to_owned());
        }
    };
    want(value(unit, "Type") == Some("notify"), "Type=notify");
    want(
        value(unit, "WatchdogSec").is_some_and(|v| time_span(v) > Duration::ZERO),
        "a positive WatchdogSec",
    );
    want(
        value(unit, "Restart") == Some("on-failure"),
        "Restart=on-failure",
    );
    want(
        value(unit, "User").is_some_and(|u| !u.is_empty() && u != "root"),
        "User= a dedicated user",
    );
    want(
        value(unit, "NoNewPrivileges") == Some("yes"),
        "NoNewPrivileges=yes",
    );
    want(
        value(unit, "ProtectSystem") == Some("strict"),
        "ProtectSystem=strict",
    );
    want(
        value(unit, "DevicePolicy") == Some("closed"),
        "DevicePolicy=closed",
    );
    let allowed = values(unit, "DeviceAllow");
    for device in [&cfg.devices.lidar, &cfg.devices.motor] {
        want(
            allowed.iter().any(|a| *a == format!("{device} rw")),
            &format!("DeviceAllow={device} rw (the configured device)"),
        );
    }
    want(
        values(unit, "ExecStart")
            .iter()
            .any(|e| e.starts_with(INSTALLED) && !e.contains("--sim")),
        "ExecStart running the installed sonicd on the robot",
    );
    // The realtime settings of config/sonicd.toml must be permitted by the unit.
    let caps = values(unit, "AmbientCapabilities").join(" ");
    let rt = &cfg.realtime;
    let rtprio = value(unit, "LimitRTPRIO").and_then(|v| v.parse::<u8>().ok());
    want(
        rt.fifo_priority == 0
            || caps.contains("CAP_SYS_NICE")
            || rtprio.is_some_and(|p| p >= rt.fifo_priority),
        "CAP_SYS_NICE or LimitRTPRIO >= realtime.fifo_priority",
    );
    want(
        rtprio.is_none_or(|p| p >= rt.fifo_priority),
        "LimitRTPRIO >= realtime.fifo_priority",
    );
    want(
        !rt.lock_memory || value(unit, "LimitMEMLOCK") == Some("infinity"),
        "LimitMEMLOCK=infinity for realtime.lock_memory",
    );
    want(
        value(unit, "RestrictRealtime") != Some("yes"),
        "no RestrictRealtime=yes (it forbids SCHED_FIFO)",
    );
    problems
}

#[test]
fn the_unit_has_what_sonicd_needs() {
    assert_eq!(requirement_problems(UNIT), Vec::<String>::new());
    // The check itself catches a unit that lacks them.
    let broken = UNIT
        .replace("Type=notify", "Type=simple")
        .replace("DeviceAllow=/dev/rosmaster rw", "");
    assert_eq!(
        requirement_problems(&broken),
        [
            "Type=notify",
            "DeviceAllow=/dev/rosmaster rw (the configured device)"
        ]
    );
}

fn systemd_analyze() -> Option<PathBuf> {
    ["/usr/bin/systemd-analyze", "/bin/systemd-analyze"]
        .into_iter()
        .map(PathBuf::from)
        .find(|p| p.exists())
}

/// What `systemd-analyze verify` says about the unit `text` (written as `sonicd.service` in
/// `dir`), as the lines that concern it; a failing exit status is a problem too.
fn verify(tool: &Path, dir: &Path, text: &str) -> Vec<String> {
    let path = dir.join("sonicd.service");
    std::fs::write(&path, text).unwrap();
    let out = Command::new(tool)
        .arg("verify")
        .arg(&path)
        .env("SYSTEMD_LOG_COLOR", "0")
        .output()
        .unwrap();
    let mut problems: Vec<String> = String::from_utf8_lossy(&out.stderr)
        .lines()
        .chain(String::from_utf8_lossy(&out.stdout).lines())
        .filter(|l| l.contains("sonicd.service"))
        .map(str::to_owned)
        .collect();
    if !out.status.success() {
        problems.push(format!("systemd-analyze verify exited with {}", out.status));
    }
    problems
}

#[test]
fn systemd_analyze_verify_finds_nothing_wrong() {
    let Some(tool) = systemd_analyze() else {
        eprintln!("systemd-analyze is not installed: checking the unit's required settings only");
        assert_eq!(requirement_problems(UNIT), Vec::<String>::new());
        return;
    };
    // verify wants every command's binary to exist: point them at the one just built.
    assert!(UNIT.contains(INSTALLED));
    let built = UNIT.replace(INSTALLED, SONICD);
    let dir = temp_dir("systemd-verify");
    assert_eq!(verify(&tool, &dir, &built), Vec::<String>::new());
    // A real error in the unit does not pass: systemd ignores bad lines with a warning and exits
    // 0, so each of those lines counts.
    let typo = built.replace("ProtectSystem=strict", "ProtectSystem=strct");
    let found = verify(&tool, &dir, &typo);
    assert!(
        found.iter().any(|l| l.contains("strct")),
        "a typo went unnoticed: {found:?}"
    );
    let missing = UNIT.replace(INSTALLED, "/nonexistent/sonicd");
    assert!(!verify(&tool, &dir, &missing).is_empty());
}

#[test]
fn sonicd_pings_the_watchdog_well_within_watchdog_sec() {
    let watchdog = time_span(value(UNIT, "WatchdogSec").unwrap());
    let dir = temp_dir("watchdog");
    let (socket_path, socket) = notify_socket(&dir, Duration::from_millis(100));
    // The devices are absent: the drivers keep trying in the background, the supervisor holds the
    // robot, and the daemon must stay up and keep pinging.
    let config = robot_config(&dir);
    let ipc = private_ipc("watchdog");
    let _daemon = Killed(vec![
        Command::new(SONICD)
            .args(["--config", config.to_str().unwrap()])
            .args(["--ipc-config", ipc.to_str().unwrap()])
            .env("NOTIFY_SOCKET", &socket_path)
            .env("WATCHDOG_USEC", watchdog.as_micros().to_string())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    ]);
    let mut buf = [0u8; 512];
    let mut ready = false;
    let mut pings = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(15);
    // Ready, then three watchdog periods of pings.
    while Instant::now() < deadline
        && pings
            .first()
            .is_none_or(|t: &Instant| t.elapsed() <= 3 * watchdog)
    {
        let Ok(n) = socket.recv(&mut buf) else {
            continue;
        };
        let msg = String::from_utf8_lossy(&buf[..n]);
        ready |= msg.lines().any(|l| l == "READY=1");
        if msg.lines().any(|l| l == "WATCHDOG=1") {
            assert!(ready, "a watchdog ping before READY=1");
            pings.push(Instant::now());
        }
    }
    assert!(ready, "no READY=1");
    assert!(pings.len() >= 3, "{} watchdog pings", pings.len());
    let longest = pings.windows(2).map(|w| w[1] - w[0]).max().unwrap();
    eprintln!(
        "{} watchdog pings, longest gap {longest:?}, WatchdogSec {watchdog:?}",
        pings.len()
    );
    // systemd's advice: ping at half the interval or more often.
    assert!(
        longest <= watchdog / 2,
        "longest gap between pings {longest:?}, WatchdogSec {watchdog:?}"
    );
}
