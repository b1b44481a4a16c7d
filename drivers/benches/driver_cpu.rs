//! CPU share of the RPLIDAR driver thread while scanning at 10 Hz from the emulator over a pty.
//!
//! Not a criterion benchmark: what matters is CPU seconds per wall second over a long window, read
//! from the driver thread's own CLOCK_THREAD_CPUTIME_ID. Set `SONIC_BENCH_SECS` to change the
//! window (default 10 s per mode).

use std::f32::consts::TAU;
use std::time::{Duration, Instant};

use sonic_drivers::rplidar::{Emulator, EmulatorConfig, LidarConfig, LidarDriver, ScanMode};
use sonic_models::scan::{Scan, ScanPoint};

fn source(_t: f64, scan: &mut Scan) {
    scan.points.clear();
    for i in 0..720 {
        let a = i as f32 * TAU / 720.0;
        let _ = scan.points.push(ScanPoint {
            angle_rad: a,
            range_m: 3.0 + a.sin(),
            quality: 47,
        });
    }
}

fn measure(mode: ScanMode, secs: f64) -> Result<(), Box<dyn std::error::Error>> {
    let emu = Emulator::spawn(
        EmulatorConfig {
            scan_rate_hz: 10.0,
            ..EmulatorConfig::default()
        },
        source,
    )?;
    let mut d = LidarDriver::spawn(LidarConfig {
        port: emu.path(),
        mode,
        reset_settle_s: 0.05,
        ..LidarConfig::default()
    })?;
    let mut scan = Scan::default();
    // Warm up: connect and take a few revolutions.
    for _ in 0..3 {
        d.next_scan(&mut scan, Duration::from_secs(5))?;
    }
    let cpu0 = d.status().thread_cpu_s;
    let t0 = Instant::now();
    let mut revs = 0u64;
    let mut points = 0u64;
    while t0.elapsed().as_secs_f64() < secs {
        let m = d.next_scan(&mut scan, Duration::from_secs(2))?;
        revs += 1 + m.skipped;
        points += scan.points.len() as u64;
    }
    let wall = t0.elapsed().as_secs_f64();
    let st = d.status();
    let cpu = st.thread_cpu_s - cpu0;
    println!(
        "{mode:?}: {revs} revolutions in {wall:.1} s ({:.2} Hz est. {:.2} Hz), {:.0} points/rev, \
         driver thread CPU {cpu:.3} s = {:.2}% of one core",
        revs as f64 / wall,
        st.scan_rate_hz,
        points as f64 / revs.max(1) as f64,
        100.0 * cpu / wall
    );
    Ok(())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let secs = std::env::var("SONIC_BENCH_SECS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10.0);
    measure(ScanMode::Standard, secs)?;
    measure(ScanMode::Express, secs)?;
    Ok(())
}
