//! The termination signals, owned by sonicd. iceoryx2's own handler keeps only the last signal
//! caught, so the SIGCONT that `timeout` and `systemctl stop` send right after SIGTERM could erase
//! the stop. Instead SIGINT and SIGTERM are blocked in every thread and taken by one thread of
//! ours with sigwait(2): the first sets the stop flag every node watches, and nothing can take it
//! back. Later ones change nothing: `timeout` sends its SIGTERM twice (to the daemon and to its
//! process group), and the clean finish must not be cut short by the second.

use std::io;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};

/// The signal that stopped the run (0: none yet).
static CAUGHT: AtomicI32 = AtomicI32::new(0);

/// Blocks SIGINT and SIGTERM and starts the thread that waits for them; a caught one sets `stop`.
/// Must run before any other thread starts, since threads inherit the mask of their creator.
pub fn take_termination_signals(stop: Arc<AtomicBool>) -> io::Result<()> {
    // SAFETY: sigemptyset/sigaddset write only the local set.
    let set = unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        libc::sigaddset(&mut set, libc::SIGINT);
        libc::sigaddset(&mut set, libc::SIGTERM);
        set
    };
    // SAFETY: `set` is a valid signal set; the old mask is not asked for.
    let rc = unsafe { libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) };
    if rc != 0 {
        return Err(io::Error::from_raw_os_error(rc));
    }
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            loop {
                let mut sig = 0;
                // SAFETY: `set` and `sig` are valid for the call.
                if unsafe { libc::sigwait(&set, &mut sig) } != 0 {
                    continue;
                }
                if CAUGHT
                    .compare_exchange(0, sig, Ordering::SeqCst, Ordering::SeqCst)
                    .is_ok()
                {
                    tracing::info!(signal = name(sig), "stopping");
                    stop.store(true, Ordering::SeqCst);
                }
            }
        })?;
    Ok(())
}

/// The signal that stopped the run, if one did.
pub fn caught() -> Option<i32> {
    Some(CAUGHT.load(Ordering::SeqCst)).filter(|&s| s != 0)
}

/// `SIGINT`, `SIGTERM`.
pub fn name(sig: i32) -> &'static str {
    match sig {
        libc::SIGINT => "SIGINT",
        libc::SIGTERM => "SIGTERM",
        _ => "signal",
    }
}
