//! `rosmaster-sim --pty`: a simulated ROSMASTER X3 base on a pseudo-terminal. Prints the pty path
//! and stays up until interrupted, logging the ground-truth pose.

mod common;

use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use common::PtyArgs;
use sonic_drivers::rosmaster::{SimBase, SimBaseConfig};

/// How often the pose is logged.
const REPORT_PERIOD: Duration = Duration::from_secs(2);

#[derive(Parser, Debug)]
#[command(about = "Simulated ROSMASTER X3 Mecanum base on a pty")]
struct Args {
    #[command(flatten)]
    pty: PtyArgs,
}

fn main() -> anyhow::Result<()> {
    common::init_logging();
    let args = Args::parse();
    args.pty.require("the simulated base")?;
    let base = SimBase::spawn(SimBaseConfig {
        link: args.pty.link.clone(),
        ..SimBaseConfig::default()
    })
    .context("starting the simulated base")?;
    println!("{}", base.path().display());
    common::report_every(REPORT_PERIOD, || {
        let s = base.state();
        tracing::info!(
            x_m = s.x_m,
            y_m = s.y_m,
            yaw_rad = s.yaw_rad,
            commands = s.motor_commands,
            "rosmaster-sim"
        );
    })
}
