//! The thread behind every driver and emulator: a state shared with its handle under one mutex, a
//! stop flag, and a handle that stops and joins the thread when it is dropped.

use std::io;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Duration;

/// What a worker thread shares with its handle.
pub(crate) struct Shared<T> {
    state: Mutex<T>,
    changed: Condvar,
    stop: AtomicBool,
}

impl<T> Shared<T> {
    /// The state. A panic on the other side does not poison it for this one: a driver thread that
    /// died must not take its caller (or a test's handle) down with it.
    pub(crate) fn lock(&self) -> MutexGuard<'_, T> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Whether the handle asked the thread to stop.
    pub(crate) fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    /// Wakes every caller in [`Shared::wait`].
    pub(crate) fn notify(&self) {
        self.changed.notify_all();
    }

    /// Releases `guard` until [`Shared::notify`] or `timeout`, and takes it again.
    pub(crate) fn wait<'a>(
        &self,
        guard: MutexGuard<'a, T>,
        timeout: Duration,
    ) -> MutexGuard<'a, T> {
        match self.changed.wait_timeout(guard, timeout) {
            Ok((g, _)) => g,
            Err(p) => p.into_inner().0,
        }
    }
}

/// The handle of a worker thread; dropping it stops the thread and waits for it.
pub(crate) struct Worker<T> {
    shared: Arc<Shared<T>>,
    thread: Option<JoinHandle<()>>,
}

impl<T: Send + 'static> Worker<T> {
    /// Starts thread `name` running `body` on a new shared `state`.
    pub(crate) fn spawn(
        name: &str,
        state: T,
        body: impl FnOnce(Arc<Shared<T>>) + Send + 'static,
    ) -> io::Result<Worker<T>> {
        let shared = Arc::new(Shared {
            state: Mutex::new(state),
            changed: Condvar::new(),
            stop: AtomicBool::new(false),
        });
        let theirs = shared.clone();
        let thread = std::thread::Builder::new()
            .name(name.into())
            .spawn(move || body(theirs))?;
        Ok(Worker {
            shared,
            thread: Some(thread),
        })
    }
}

impl<T> Worker<T> {
    /// What the thread shares.
    pub(crate) fn shared(&self) -> &Shared<T> {
        &self.shared
    }
}

impl<T> Drop for Worker<T> {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
