//! The motor driver against the simulated base over a real pty: wheel commands reach the base at the
//! control rate, the reports come back as odometry and health, and the command timeout stops the
//! wheels by itself.

use std::time::{Duration, Instant};

use sonic_drivers::rosmaster::{
    MecanumGeometry, MotorConfig, MotorDriver, SimBase, SimBaseConfig, WheelCommand,
};

fn wait_until(what: &str, limit: Duration, mut ok: impl FnMut() -> bool) {
    let deadline = Instant::now() + limit;
    while !ok() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn wheels_odometry_and_timeout_over_pty() {
    let base = SimBase::spawn(SimBaseConfig::default()).unwrap();
    let cfg = MotorConfig {
        port: base.path(),
        control_rate_hz: 50.0,
        command_timeout_s: 0.3,
        max_wheel_speed_radps: 20.0,
        geometry: MecanumGeometry::default(),
        ..MotorConfig::default()
    };
    let driver = MotorDriver::spawn(cfg).unwrap();
    wait_until("connect", Duration::from_secs(5), || {
        driver.state().connected
    });
    wait_until("the version answer", Duration::from_secs(5), || {
        driver.state().version == Some((3, 5))
    });

    // Strafe left: M1 and M4 backward, M2 and M3 forward, at half duty (10 rad/s).
    let strafe = WheelCommand {
        radps: [-10.0, 10.0, 10.0, -10.0],
    };
    let t0 = Instant::now();
    wait_until(
        "the strafe to show in the reports",
        Duration::from_secs(5),
        || {
            driver.set_wheels(strafe);
            let s = driver.state();
            s.vy_mps > 0.3 && s.vx_mps.abs() < 0.01
        },
    );
    assert_eq!(base.state().last_duty, [-50, 50, 50, -50]);
    // Keep commanding for a while; the base moves left.
    while t0.elapsed() < Duration::from_millis(600) {
        driver.set_wheels(strafe);
        std::thread::sleep(Duration::from_millis(20));
    }
    let truth = base.state();
    assert!(truth.y_m > 0.05 && truth.x_m.abs() < 0.01, "{truth:?}");
    let odo = driver.state();
    assert!(odo.y_m > 0.03, "odometry {odo:?}");
    assert!((odo.battery_v - 12.3).abs() < 0.05);
    assert!(
        odo.encoders[1] > 0 && odo.encoders[0] < 0,
        "{:?}",
        odo.encoders
    );
    assert_eq!(odo.frames.bad_checksums, 0);

    // Stop commanding: within the timeout plus a few control periods the driver sends zero.
    wait_until(
        "the timeout to zero the wheels",
        Duration::from_secs(5),
        || base.state().last_duty == [0; 4],
    );
    let s = driver.state();
    assert_eq!(s.timeouts, 1);
    assert_eq!(s.last_duty, [0; 4]);
    wait_until("the base to stop", Duration::from_secs(5), || {
        driver.state().vy_mps.abs() < 1e-3
    });
    assert!(base.state().motor_commands > 10);
}

#[test]
fn motor_driver_reconnects_when_the_board_appears() {
    let dir = std::env::temp_dir().join(format!("sonic-drivers-{}-board", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    let link = dir.join("rosmaster");
    let _ = std::fs::remove_file(&link);
    let driver = MotorDriver::spawn(MotorConfig {
        port: link.clone(),
        backoff_min_s: 0.02,
        backoff_max_s: 0.1,
        ..MotorConfig::default()
    })
    .unwrap();
    wait_until("an open error", Duration::from_secs(5), || {
        driver.state().last_error.is_some()
    });
    let base = SimBase::spawn(SimBaseConfig {
        link: Some(link.clone()),
        ..SimBaseConfig::default()
    })
    .unwrap();
    wait_until("reports", Duration::from_secs(5), || {
        driver.state().reports > 5
    });
    drop(driver);
    drop(base);
    let _ = std::fs::remove_dir_all(&dir);
}
