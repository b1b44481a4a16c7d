//! `rosmaster-sim --pty`: a simulated ROSMASTER X3 base on a pseudo-terminal. Prints the pty path
//! and stays up until interrupted, logging the ground-truth pose.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, bail};
use clap::Parser;
use sonic_drivers::rosmaster::{SimBase, SimBaseConfig};

/// How often the pose is logged.
const REPORT_PERIOD: Duration = Duration::from_secs(2);

#[derive(Parser, Debug)]
#[command(about = "Simulated ROSMASTER X3 Mecanum base on a pty")]
struct Args {
    /// Serve on a new pseudo-terminal (the only transport).
    #[arg(long)]
    pty: bool,
    /// Also keep a symlink to the pty here.
    #[arg(long)]
    link: Option<PathBuf>,
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    if !args.pty {
        bail!("pass --pty: the simulated base serves on a pseudo-terminal");
    }
    let base = SimBase::spawn(SimBaseConfig {
        link: args.link.clone(),
        ..SimBaseConfig::default()
    })
    .context("starting the simulated base")?;
    println!("{}", base.path().display());
    loop {
        std::thread::sleep(REPORT_PERIOD);
        let s = base.state();
        tracing::info!(
            x_m = s.x_m,
            y_m = s.y_m,
            yaw_rad = s.yaw_rad,
            commands = s.motor_commands,
            "rosmaster-sim"
        );
    }
}
