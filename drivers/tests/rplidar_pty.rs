//! The RPLIDAR driver against the emulator over real ptys: standard and express scans, every fault
//! kind, unplug/replug, and the bounds on how long a caller can be blocked.
//!
//! Timing is never asserted tightly: waits are generous upper bounds, so a loaded CI machine only
//! makes the tests slower, not red.

use std::f32::consts::TAU;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use sonic_drivers::rplidar::protocol::{Health, ans, status};
use sonic_drivers::rplidar::{
    Emulator, EmulatorConfig, Faults, LidarConfig, LidarDriver, LidarError, LinkState,
    MotorControl, Rplidar, ScanMode,
};
use sonic_drivers::serial::SerialError;
use sonic_models::scan::{Scan, ScanPoint};

/// Range the test scene shows at a counter-clockwise bearing: a smooth, unambiguous profile.
fn range_at(angle_rad: f32) -> f32 {
    2.0 + 0.5 * angle_rad.sin() + 0.25 * (2.0 * angle_rad).cos()
}

/// A simple scan source: 720 beams over the profile above.
fn source(_stamp_s: f64, scan: &mut Scan) {
    scan.points.clear();
    for i in 0..720 {
        let a = i as f32 * TAU / 720.0;
        let _ = scan.points.push(ScanPoint {
            angle_rad: a,
            range_m: range_at(a),
            quality: 47,
        });
    }
}

fn emulator(cfg: EmulatorConfig) -> Emulator {
    Emulator::spawn(cfg, source).expect("emulator starts")
}

fn driver_config(path: PathBuf, mode: ScanMode) -> LidarConfig {
    LidarConfig {
        port: path,
        mode,
        motor: MotorControl::Dtr,
        reset_settle_s: 0.05,
        answer_timeout_s: 1.0,
        stall_timeout_s: 0.4,
        backoff_min_s: 0.05,
        backoff_max_s: 0.2,
        ..LidarConfig::default()
    }
}

fn temp_link(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sonic-drivers-{}-{name}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    dir.join("rplidar")
}

/// Takes `n` revolutions, each within a generous timeout.
fn take(driver: &mut LidarDriver, n: usize) -> Vec<Scan> {
    let mut out = Vec::new();
    let mut scan = Scan::default();
    for _ in 0..n {
        match driver.next_scan(&mut scan, Duration::from_secs(5)) {
            Ok(_) => out.push(scan.clone()),
            Err(e) => panic!("no revolution: {e}; status {:?}", driver.status()),
        }
    }
    out
}

fn check_revolution(scan: &Scan, expected_points: usize) {
    let n = scan.points.len();
    assert!(
        n.abs_diff(expected_points) <= expected_points / 10,
        "{n} points, expected about {expected_points}"
    );
    let mut bad = 0;
    for p in &scan.points {
        assert!((0.0..TAU).contains(&p.angle_rad), "angle {}", p.angle_rad);
        // Grid and source differ by at most half a source beam (0.25 degree): a few mm of range.
        if (p.range_m - range_at(p.angle_rad)).abs() > 0.02 {
            bad += 1;
        }
    }
    assert!(bad <= n / 50, "{bad} of {n} ranges off the scene");
    // Angles are counter-clockwise in the laser frame: the device turns clockwise, so they fall.
    let falling = scan
        .points
        .windows(2)
        .filter(|w| w[1].angle_rad < w[0].angle_rad)
        .count();
    assert!(falling >= n * 9 / 10, "angles are not counter-clockwise");
}

#[test]
fn standard_scan_over_pty() {
    let emu = emulator(EmulatorConfig::default());
    let mut d = LidarDriver::spawn(driver_config(emu.path(), ScanMode::Standard)).unwrap();
    let scans = take(&mut d, 4);
    // 500 us per sample at 10 Hz: 200 samples per revolution.
    for s in &scans[1..] {
        check_revolution(s, 200);
        assert!(s.points.iter().all(|p| p.quality == 47));
    }
    assert!(scans.windows(2).all(|w| w[1].stamp_s > w[0].stamp_s));
    let st = d.status();
    assert_eq!(st.state, LinkState::Streaming);
    assert_eq!(st.info.map(|i| i.model), Some(0x18));
    assert!(
        st.scan_rate_hz > 5.0 && st.scan_rate_hz < 20.0,
        "rate {}",
        st.scan_rate_hz
    );
}

#[test]
fn express_scan_over_pty() {
    let emu = emulator(EmulatorConfig::default());
    let mut d = LidarDriver::spawn(driver_config(emu.path(), ScanMode::Express)).unwrap();
    let scans = take(&mut d, 4);
    // 250 us per sample at 10 Hz: 400 samples per revolution.
    for s in &scans[1..] {
        check_revolution(s, 400);
    }
    assert!(d.status().decoder.capsules > 0);
}

#[test]
fn probes_like_the_sdk() {
    let emu = emulator(EmulatorConfig::default());
    let mut dev = Rplidar::open(&emu.path(), 115_200, Duration::from_secs(1)).unwrap();
    dev.stop().unwrap();
    let info = dev.info().unwrap();
    assert_eq!((info.model, info.firmware), (0x18, 0x011D));
    assert!(info.supports_lidar_conf());
    assert_eq!(dev.health().unwrap().status, status::OK);
    let rate = dev.sample_rate().unwrap();
    assert_eq!((rate.std_us, rate.express_us), (500, 250));
    assert_eq!(dev.typical_mode().unwrap(), 1);
    let modes = dev.scan_modes().unwrap();
    assert_eq!(modes.len(), 2);
    assert_eq!(modes[0].name.as_str(), "Standard");
    assert_eq!(modes[0].answer_type, ans::MEASUREMENT);
    assert_eq!(modes[1].name.as_str(), "Express");
    assert_eq!(modes[1].answer_type, ans::MEASUREMENT_CAPSULED);
    assert_eq!(modes[1].us_per_sample, 250.0);
    assert_eq!(modes[1].max_distance_m, 12.0);
    // The A1 has no PWM motor control; the command is accepted and recorded.
    dev.set_motor(MotorControl::Pwm(600), true).unwrap();
    dev.reset(Duration::from_millis(60)).unwrap();
    assert_eq!(
        dev.info().unwrap().hardware,
        7,
        "talks again after the reset banner"
    );
    drop(dev);
    // A second client after the first closed the port (the emulator stays up).
    let mut again = Rplidar::open(&emu.path(), 115_200, Duration::from_secs(1)).unwrap();
    assert_eq!(again.info().unwrap().model, 0x18);
    let st = emu.stats();
    assert_eq!(st.motor_pwm, 600);
    assert_eq!(st.bad_requests, 0);
}

#[test]
fn clears_a_protection_stop_with_a_reset() {
    let emu = emulator(EmulatorConfig {
        health: Health {
            status: status::ERROR,
            error_code: 0x1234,
        },
        ..EmulatorConfig::default()
    });
    let mut cfg = driver_config(emu.path(), ScanMode::Standard);
    // Without the reset on connect the driver must find the error itself and reset.
    cfg.reset_on_connect = false;
    let mut d = LidarDriver::spawn(cfg).unwrap();
    take(&mut d, 2);
}

#[test]
fn refuses_to_scan_on_a_persistent_error() {
    let emu = emulator(EmulatorConfig {
        health: Health {
            status: status::ERROR,
            error_code: 0x0042,
        },
        error_survives_reset: true,
        ..EmulatorConfig::default()
    });
    let mut d = LidarDriver::spawn(driver_config(emu.path(), ScanMode::Express)).unwrap();
    let mut scan = Scan::default();
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        assert!(
            d.next_scan(&mut scan, Duration::from_millis(100)).is_err(),
            "scanned in an error state"
        );
        if let Some(LidarError::DeviceFault { status, error_code }) = d.status().last_error {
            assert_eq!((status, error_code), (2, 0x0042));
            break;
        }
        assert!(
            Instant::now() < deadline,
            "no DeviceFault: {:?}",
            d.status()
        );
    }
    assert_eq!(emu.stats().scans, 0);
}

/// Streams with `faults` and checks that revolutions keep coming and the decoder counted errors.
fn survives(
    faults: Faults,
    mode: ScanMode,
    counted: impl Fn(&sonic_drivers::rplidar::LidarStatus) -> u64,
) {
    let emu = emulator(EmulatorConfig::default());
    emu.set_faults(faults);
    let mut cfg = driver_config(emu.path(), mode);
    cfg.max_errors_per_s = 100_000;
    let mut d = LidarDriver::spawn(cfg).unwrap();
    let scans = take(&mut d, 8);
    let expected = if mode == ScanMode::Standard { 200 } else { 400 };
    let good = scans[1..]
        .iter()
        .filter(|s| s.points.len() >= expected / 2)
        .count();
    assert!(good >= 5, "only {good} usable revolutions");
    // The status's decoder counters are refreshed once a second.
    let deadline = Instant::now() + Duration::from_secs(5);
    while counted(&d.status()) == 0 {
        assert!(
            Instant::now() < deadline,
            "errors not counted: {:?}",
            d.status().decoder
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn survives_noise_bytes() {
    let f = Faults {
        noise_prob: 0.05,
        noise_burst: 7,
        ..Faults::default()
    };
    survives(f, ScanMode::Standard, |s| s.decoder.garbage_bytes);
    survives(f, ScanMode::Express, |s| s.decoder.garbage_bytes);
}

#[test]
fn survives_dropped_bytes() {
    let f = Faults {
        drop_byte_prob: 0.001,
        ..Faults::default()
    };
    survives(f, ScanMode::Standard, |s| {
        s.decoder.errors() + s.decoder.garbage_bytes
    });
    survives(f, ScanMode::Express, |s| s.decoder.bad_checksums);
}

#[test]
fn survives_bad_checksums() {
    let f = Faults {
        bad_checksum_prob: 0.02,
        ..Faults::default()
    };
    survives(f, ScanMode::Standard, |s| s.decoder.bad_check_bits);
    survives(f, ScanMode::Express, |s| s.decoder.bad_checksums);
}

#[test]
fn reconnects_after_a_stall() {
    let emu = emulator(EmulatorConfig::default());
    let mut d = LidarDriver::spawn(driver_config(emu.path(), ScanMode::Express)).unwrap();
    take(&mut d, 2);
    emu.stall(Duration::from_millis(1200));
    let deadline = Instant::now() + Duration::from_secs(10);
    while !matches!(d.status().last_error, Some(LidarError::Stalled { .. })) {
        assert!(
            Instant::now() < deadline,
            "stall not reported: {:?}",
            d.status()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    take(&mut d, 3);
    assert!(d.status().connects >= 2);
}

#[test]
fn reconnects_after_unplug_and_replug() {
    let link = temp_link("replug");
    let emu = emulator(EmulatorConfig {
        link: Some(link.clone()),
        ..EmulatorConfig::default()
    });
    let first_pty = emu.pty_path();
    let mut d = LidarDriver::spawn(driver_config(link.clone(), ScanMode::Standard)).unwrap();
    take(&mut d, 2);
    emu.unplug();
    let deadline = Instant::now() + Duration::from_secs(10);
    while d.status().failures == 0 {
        assert!(
            Instant::now() < deadline,
            "unplug not noticed: {:?}",
            d.status()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // While unplugged the caller is never blocked beyond its timeout.
    let mut scan = Scan::default();
    let t = Instant::now();
    assert!(d.next_scan(&mut scan, Duration::from_millis(200)).is_err());
    assert!(t.elapsed() < Duration::from_secs(2));
    emu.replug();
    take(&mut d, 3);
    let st = d.status();
    assert!(st.connects >= 2, "{st:?}");
    assert_eq!(emu.stats().unplugs, 1);
    drop(d);
    let _ = first_pty;
    drop(emu);
    let _ = std::fs::remove_dir_all(link.parent().unwrap_or(&link));
}

#[test]
fn never_blocks_beyond_the_timeout_without_a_device() {
    let mut d = LidarDriver::spawn(driver_config(
        PathBuf::from("/nonexistent/rplidar"),
        ScanMode::Express,
    ))
    .unwrap();
    let mut scan = Scan::default();
    let t = Instant::now();
    let r = d.next_scan(&mut scan, Duration::from_millis(150));
    assert!(matches!(r, Err(LidarError::Timeout { .. })), "{r:?}");
    assert!(t.elapsed() < Duration::from_secs(2));
    std::thread::sleep(Duration::from_millis(100));
    assert!(matches!(
        d.status().last_error,
        Some(LidarError::Serial(SerialError::Open { .. }))
    ));
}
