//! The actuation node's comfort limits (`[robot] max_accel_mps2`, `max_decel_mps2`), through
//! `ActuationCore`, the core the actuation node, the simulator's stack and the training
//! environment all run.

use sonic_ipc as ipc;
use sonicd::config::Config;
use sonicd::nodes::{ActuationCore, comfort_step};

/// The velocity along x the core sends after each control period while the decision asks
/// for `first` for `ticks` periods and then for `then` (the base at yaw 0, no fault).
fn ramp(config: &str, first: [f32; 2], then: [f32; 2], ticks: usize) -> Vec<f64> {
    let cfg = Config::from_overrides("test", config).unwrap();
    let mut core = ActuationCore::new(&cfg).unwrap();
    let period_ns = (cfg.actuation_period_s() * 1e9) as u64;
    (0..2 * ticks)
        .map(|i| {
            let decision = ipc::Decision {
                vel_mps: if i < ticks { first } else { then },
                ..Default::default()
            };
            let cmd = core.tick(
                i as u64 * period_ns,
                &decision,
                0,
                &ipc::Odometry::default(),
            );
            f64::from(cmd.base_vel[0])
        })
        .collect()
}

/// Periods from the first entry after `from` until `v` first reaches `target` (within 1 mm/s).
fn periods_to(v: &[f64], from: usize, target: f64) -> usize {
    v[from..]
        .iter()
        .position(|x| (x - target).abs() < 1e-3)
        .unwrap()
        + 1
}

#[test]
fn slowing_uses_the_deceleration_limit_and_speeding_up_the_acceleration_limit() {
    // 0.7 m/s in 0.28 s at 2.5 m/s2 (14 periods of 20 ms), back to rest at 5 m/s2 in 7.
    let v = ramp("", [0.7, 0.0], [0.0, 0.0], 40);
    assert_eq!(periods_to(&v, 0, 0.7), 14, "{v:?}");
    assert_eq!(periods_to(&v, 40, 0.0), 7, "{v:?}");
    // A reversal brakes to rest at 5 m/s2, then speeds up at 2.5: 7 + 14 periods, not 28.
    let v = ramp("", [0.7, 0.0], [-0.7, 0.0], 40);
    assert_eq!(periods_to(&v, 40, -0.7), 21, "{v:?}");
    // Set equal to max_accel_mps2 (what a config without the field gets), slowing is limited
    // as speeding up.
    let v = ramp(
        "[robot]\nmax_decel_mps2 = 2.5\n",
        [0.7, 0.0],
        [0.0, 0.0],
        40,
    );
    assert_eq!(periods_to(&v, 40, 0.0), 14, "{v:?}");
}

#[test]
fn equal_limits_clamp_the_change_bit_for_bit() {
    let mut x = 0.1f64;
    for i in 0..10_000 {
        // A deterministic spread of velocities and targets, both signs, near and far.
        x = (x * 3.7 + 0.123).fract();
        let cur = (x - 0.5) * 1.6;
        let target = ((x * 7.3).fract() - 0.5) * 1.6;
        let step = 0.01 + 0.1 * (x * 11.1).fract();
        let clamped = cur + (target - cur).clamp(-step, step);
        assert_eq!(
            comfort_step(cur, target, step, step).to_bits(),
            clamped.to_bits(),
            "#{i}"
        );
        // With a larger deceleration step the move is never shorter, nor past the target.
        let faster = comfort_step(cur, target, step, 2.0 * step);
        assert!(
            (target - faster).abs() <= (target - clamped).abs() + 1e-12,
            "#{i}"
        );
        assert!((faster - cur) * (target - cur) >= 0.0, "#{i}");
    }
}
