//! `rplidar-emu --pty`: an emulated RPLIDAR A1 on a pseudo-terminal, scanning a fixed scene of a
//! few walking people in a room with the simulated LiDAR. Prints the pty path and stays up for
//! successive clients until interrupted.

mod common;

use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use common::PtyArgs;
use nalgebra::Vector2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sonic_drivers::rplidar::{Emulator, EmulatorConfig, Faults};
use sonic_models::scan::Scan;
use sonic_sim::lidar::{LaserPose, Lidar, LidarConfig, PersonShape, Wall};

/// How often the emulator logs its counters.
const REPORT_PERIOD: Duration = Duration::from_secs(10);

#[derive(Parser, Debug)]
#[command(about = "Emulated RPLIDAR A1 on a pty, scanning a simulated scene")]
struct Args {
    #[command(flatten)]
    pty: PtyArgs,
    /// Revolutions per second.
    #[arg(long, default_value_t = 10.0)]
    rate_hz: f64,
    /// Seed of the LiDAR noise and the fault injector.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Probability of a noise burst before a frame.
    #[arg(long, default_value_t = 0.0)]
    noise_prob: f64,
    /// Probability that a byte is dropped.
    #[arg(long, default_value_t = 0.0)]
    drop_byte_prob: f64,
    /// Probability that a frame's checksum (check bit) is broken.
    #[arg(long, default_value_t = 0.0)]
    bad_checksum_prob: f64,
}

/// Three people walking on circles around the laser in a 10 m x 8 m room.
fn scene(rate_hz: f64, seed: u64) -> anyhow::Result<impl FnMut(f64, &mut Scan) + Send + 'static> {
    let config = LidarConfig {
        beams: 720,
        scan_rate_hz: rate_hz,
        legs: true,
        walls: vec![
            Wall {
                a: [-5.0, -4.0],
                b: [5.0, -4.0],
            },
            Wall {
                a: [5.0, -4.0],
                b: [5.0, 4.0],
            },
            Wall {
                a: [5.0, 4.0],
                b: [-5.0, 4.0],
            },
            Wall {
                a: [-5.0, 4.0],
                b: [-5.0, -4.0],
            },
        ],
        ..LidarConfig::default()
    };
    let lidar = Lidar::new(&config).context("simulated LiDAR config")?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // (orbit radius m, angular speed rad/s, phase rad)
    let walkers = [(1.5, 0.6, 0.0), (2.5, -0.4, 2.0), (3.5, 0.3, 4.0)];
    Ok(move |t: f64, scan: &mut Scan| {
        let people = walkers.map(|(r, w, phase)| {
            let a = phase + w * t;
            let pos = Vector2::new(r * a.cos(), r * a.sin());
            let vel = Vector2::new(-r * w * a.sin(), r * w * a.cos());
            PersonShape {
                pos,
                vel,
                radius_m: 0.3,
                walked_m: (r * w * t).abs(),
            }
        });
        lidar.scan(&LaserPose::default(), &people, &mut rng, t, scan);
    })
}

fn main() -> anyhow::Result<()> {
    common::init_logging();
    let args = Args::parse();
    args.pty.require("the emulator")?;
    let source = scene(args.rate_hz, args.seed)?;
    let emu = Emulator::spawn(
        EmulatorConfig {
            scan_rate_hz: args.rate_hz,
            seed: args.seed,
            link: args.pty.link.clone(),
            ..EmulatorConfig::default()
        },
        source,
    )
    .context("starting the emulator")?;
    emu.set_faults(Faults {
        noise_prob: args.noise_prob,
        noise_burst: 8,
        drop_byte_prob: args.drop_byte_prob,
        bad_checksum_prob: args.bad_checksum_prob,
    });
    println!("{}", emu.pty_path().display());
    if let Some(link) = &args.pty.link {
        println!("{}", link.display());
    }
    common::report_every(REPORT_PERIOD, || {
        let s = emu.stats();
        tracing::info!(
            requests = s.requests,
            scans = s.scans,
            revolutions = s.revolutions,
            bytes_sent = s.bytes_sent,
            hangups = s.hangups,
            "rplidar-emu"
        );
    })
}
