//! A pseudo-terminal that stands in for a USB serial adapter, with an optional stable symlink (what
//! a udev rule gives a real device) so that a client can reopen it after an emulated unplug/replug.

use std::io;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serialport::{SerialPort, TTYPort};

/// The device end of a pty and the path a client opens.
pub struct PtyDevice {
    master: TTYPort,
    client_path: PathBuf,
}

impl PtyDevice {
    /// Opens a new pty pair, keeps the device (master) end and releases the client end so that a
    /// client can open it by path. `link`, if given, is (re)pointed at the client path.
    pub fn open(link: Option<&Path>, timeout: Duration) -> io::Result<PtyDevice> {
        let (mut master, slave) = TTYPort::pair().map_err(io::Error::from)?;
        let client_path = slave
            .name()
            .map(PathBuf::from)
            .ok_or_else(|| io::Error::other("pty client end has no name"))?;
        // The client end must be closed here: serialport opens ports exclusively, and a client of
        // the emulator opens its own handle by path.
        drop(slave);
        master.set_timeout(timeout).map_err(io::Error::from)?;
        if let Some(link) = link {
            let _ = std::fs::remove_file(link);
            std::os::unix::fs::symlink(&client_path, link)?;
        }
        Ok(PtyDevice {
            master,
            client_path,
        })
    }

    /// The path a client opens (`/dev/pts/N`).
    pub fn client_path(&self) -> &Path {
        &self.client_path
    }

    /// The device end.
    pub fn port(&mut self) -> &mut TTYPort {
        &mut self.master
    }
}

/// The symlink an emulated device keeps to its pty (see [`PtyDevice::open`]); it goes with the
/// device's handle.
pub(crate) struct Link(Option<PathBuf>);

impl Link {
    /// Owns `path`, if any.
    pub(crate) fn new(path: Option<PathBuf>) -> Link {
        Link(path)
    }

    /// The path a client opens: the link, else the pty `current()` names.
    pub(crate) fn or_pty(&self, current: impl FnOnce() -> PathBuf) -> PathBuf {
        self.0.clone().unwrap_or_else(current)
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        if let Some(path) = &self.0 {
            let _ = std::fs::remove_file(path);
        }
    }
}

/// Whether an I/O error means that no client holds the pty open (the master reads a hang-up).
pub fn is_hangup(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::BrokenPipe | io::ErrorKind::UnexpectedEof
    ) || e.raw_os_error() == Some(libc::EIO)
}
