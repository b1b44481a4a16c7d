//! What the two pty device binaries share: the `--pty` and `--link` flags, logging to stderr
//! (stdout carries the pty path), and the loop that keeps the process up, reporting.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::bail;

/// Where the device serves.
#[derive(clap::Args, Debug)]
pub struct PtyArgs {
    /// Serve on a new pseudo-terminal (the only transport).
    #[arg(long)]
    pub pty: bool,
    /// Also keep a symlink to the pty here (as a udev rule would for the real device).
    #[arg(long)]
    pub link: Option<PathBuf>,
}

impl PtyArgs {
    /// Fails unless `--pty` was given; `device` names what would serve.
    pub fn require(&self, device: &str) -> anyhow::Result<()> {
        if !self.pty {
            bail!("pass --pty: {device} serves on a pseudo-terminal");
        }
        Ok(())
    }
}

/// Logs to stderr.
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .init();
}

/// Calls `report` every `period` until the process is interrupted (the device runs on its own
/// thread).
pub fn report_every(period: Duration, mut report: impl FnMut()) -> ! {
    loop {
        std::thread::sleep(period);
        report();
    }
}
