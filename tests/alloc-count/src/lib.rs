//! The counting global allocator of the no-allocation tests (a pipeline stage allocates nothing
//! after construction).
//!
//! A test binary installs [`CountingAlloc`] as its global allocator and wraps the code it checks
//! in [`allocations_during`] (or [`heap_use_during`] for bytes and frees too):
//!
//! ```
//! use sonic_alloc_count::{CountingAlloc, allocations_during};
//!
//! #[global_allocator]
//! static GLOBAL: CountingAlloc = CountingAlloc;
//!
//! fn main() {
//!     let mut buf = Vec::with_capacity(8);
//!     let ((), n) = allocations_during(|| buf.extend_from_slice(&[1, 2, 3]));
//!     assert_eq!(n, 0, "within its capacity a Vec does not allocate");
//! }
//! ```
//!
//! Only the calling thread's heap use is counted: the test harness runs tests on parallel threads
//! and tract has a thread pool, and their allocations must not land in another test's count.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The system allocator, counting the heap use of threads inside [`heap_use_during`].
pub struct CountingAlloc;

/// Heap use of one thread.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct HeapUse {
    /// Allocations: calls of `alloc`, `alloc_zeroed` and `realloc`.
    pub allocations: u64,
    /// Bytes those calls asked for (a reallocation counts its new size).
    pub bytes: u64,
    /// Frees: calls of `dealloc`.
    pub frees: u64,
}

impl HeapUse {
    const ZERO: HeapUse = HeapUse {
        allocations: 0,
        bytes: 0,
        frees: 0,
    };

    fn since(self, before: HeapUse) -> HeapUse {
        HeapUse {
            allocations: self.allocations - before.allocations,
            bytes: self.bytes - before.bytes,
            frees: self.frees - before.frees,
        }
    }
}

/// Set by the first call into [`CountingAlloc`]: without it nothing is counted and every check
/// would pass.
static INSTALLED: AtomicBool = AtomicBool::new(false);

thread_local! {
    /// How many [`heap_use_during`] calls this thread is inside.
    static DEPTH: Cell<u32> = const { Cell::new(0) };
    /// Heap use of this thread while inside one, since it started.
    static TOTAL: Cell<HeapUse> = const { Cell::new(HeapUse::ZERO) };
    /// Whether this thread is inside [`allocator_time_during`].
    static TIMING: Cell<bool> = const { Cell::new(false) };
    /// Nanoseconds this thread spent in the system allocator while timing.
    static NANOS: Cell<u64> = const { Cell::new(0) };
}

/// Runs one call into the system allocator, timed while the thread is inside
/// [`allocator_time_during`].
fn timed<T>(call: impl FnOnce() -> T) -> T {
    if !TIMING.try_with(Cell::get).unwrap_or(false) {
        return call();
    }
    let start = Instant::now();
    let r = call();
    let ns = start.elapsed().as_nanos() as u64;
    let _ = NANOS.try_with(|n| n.set(n.get() + ns));
    r
}

fn note(allocations: u64, bytes: usize, frees: u64) {
    // Loaded first so that threads allocating in parallel do not fight over the cache line.
    if !INSTALLED.load(Ordering::Relaxed) {
        INSTALLED.store(true, Ordering::Relaxed);
    }
    // `try_with`: the allocator is also called while the thread's locals are being destroyed.
    if DEPTH.try_with(Cell::get).unwrap_or(0) == 0 {
        return;
    }
    let _ = TOTAL.try_with(|t| {
        let u = t.get();
        t.set(HeapUse {
            allocations: u.allocations + allocations,
            bytes: u.bytes + bytes as u64,
            frees: u.frees + frees,
        });
    });
}

// SAFETY: every call is forwarded unchanged to `System`; the counting and the timing only touch an
// atomic flag, const-initialised thread-locals without destructors and the monotonic clock, none of
// which allocates.
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(1, layout.size(), 0);
        // SAFETY: same contract as the caller's.
        timed(|| unsafe { System.alloc(layout) })
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(1, layout.size(), 0);
        // SAFETY: same contract as the caller's.
        timed(|| unsafe { System.alloc_zeroed(layout) })
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(1, new_size, 0);
        // SAFETY: same contract as the caller's.
        timed(|| unsafe { System.realloc(ptr, layout, new_size) })
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        note(0, 0, 1);
        // SAFETY: same contract as the caller's.
        timed(|| unsafe { System.dealloc(ptr, layout) })
    }
}

/// Leaves the measured section on every exit, a panic included.
struct Armed;

impl Armed {
    fn enter() -> Armed {
        DEPTH.with(|d| d.set(d.get() + 1));
        Armed
    }
}

impl Drop for Armed {
    fn drop(&mut self) {
        DEPTH.with(|d| d.set(d.get() - 1));
    }
}

/// Runs `f` and returns its result with the heap use it made on the calling thread (other threads
/// are not counted). Calls may nest; the outer one counts the inner one's heap use too.
///
/// # Panics
///
/// When [`CountingAlloc`] is not this binary's `#[global_allocator]`.
pub fn heap_use_during<R>(f: impl FnOnce() -> R) -> (R, HeapUse) {
    if !INSTALLED.load(Ordering::Relaxed) {
        // Nothing may have allocated yet: allocate once so that an installed counter says so.
        drop(std::hint::black_box(Box::new(0u8)));
    }
    assert!(
        INSTALLED.load(Ordering::Relaxed),
        "sonic_alloc_count::CountingAlloc is not the #[global_allocator] of this binary: \
         nothing would be counted"
    );
    let before = TOTAL.with(Cell::get);
    let armed = Armed::enter();
    let r = f();
    drop(armed);
    (r, TOTAL.with(Cell::get).since(before))
}

/// Runs `f` and returns its result with the time the calling thread spent inside the system
/// allocator meanwhile (`alloc`, `alloc_zeroed`, `realloc` and `dealloc`, each call timed with
/// [`Instant`], whose own cost of some tens of nanoseconds per call is included).
///
/// # Panics
///
/// When [`CountingAlloc`] is not this binary's `#[global_allocator]`, or when nested.
pub fn allocator_time_during<R>(f: impl FnOnce() -> R) -> (R, Duration) {
    let ((), _) = heap_use_during(|| ());
    assert!(!TIMING.get(), "allocator_time_during does not nest");
    let before = NANOS.get();
    let timing = Timing::enter();
    let r = f();
    drop(timing);
    (r, Duration::from_nanos(NANOS.get() - before))
}

/// Stops the timing on every exit, a panic included.
struct Timing;

impl Timing {
    fn enter() -> Timing {
        TIMING.set(true);
        Timing
    }
}

impl Drop for Timing {
    fn drop(&mut self) {
        TIMING.set(false);
    }
}

/// Runs `f` and returns its result with the allocations (`alloc`, `alloc_zeroed` and `realloc`
/// calls) it made on the calling thread; see [`heap_use_during`].
pub fn allocations_during<R>(f: impl FnOnce() -> R) -> (R, u64) {
    let (r, used) = heap_use_during(f);
    (r, used.allocations)
}

#[cfg(test)]
mod tests {
    use std::hint::black_box;
    use std::sync::{Arc, Barrier};

    use super::*;

    #[global_allocator]
    static GLOBAL: CountingAlloc = CountingAlloc;

    #[test]
    fn counts_an_allocation_its_bytes_and_its_free() {
        let ((), used) = heap_use_during(|| drop(black_box(Vec::<u64>::with_capacity(16))));
        assert_eq!(
            used,
            HeapUse {
                allocations: 1,
                bytes: 128,
                frees: 1
            }
        );
    }

    #[test]
    fn times_the_allocator_only_where_it_is_called() {
        let ((), none) = allocator_time_during(|| {
            black_box(1 + 1);
        });
        assert_eq!(none, Duration::ZERO);
        let ((), some) = allocator_time_during(|| {
            for n in 1..100 {
                drop(black_box(Vec::<u8>::with_capacity(n * 1000)));
            }
        });
        assert!(some > Duration::ZERO);
    }

    #[test]
    fn counts_zeroed_allocations_and_reallocations() {
        let (v, n) = allocations_during(|| {
            let mut v = black_box(vec![0u8; 64]);
            v.reserve_exact(1000);
            v
        });
        assert_eq!(n, 2, "alloc_zeroed, then realloc");
        let ((), n) = allocations_during(|| drop(v));
        assert_eq!(n, 0, "a free is not an allocation");
    }

    #[test]
    fn counts_only_the_calling_thread() {
        let barrier = Arc::new(Barrier::new(2));
        let worker = {
            let barrier = Arc::clone(&barrier);
            std::thread::spawn(move || {
                barrier.wait();
                let ((), own) = allocations_during(|| drop(black_box(vec![1u8; 1000])));
                barrier.wait();
                own
            })
        };
        // The worker allocates between the two waits, while this thread is being measured.
        let ((), n) = allocations_during(|| {
            barrier.wait();
            barrier.wait();
        });
        assert_eq!(n, 0, "the worker's allocation is not this thread's");
        assert_eq!(worker.join().unwrap(), 1, "the worker counts its own");
    }

    #[test]
    fn nested_calls_count_into_the_outer_one() {
        let (inner, outer) = allocations_during(|| {
            drop(black_box(Box::new(1u32)));
            allocations_during(|| drop(black_box(Box::new(2u32)))).1
        });
        assert_eq!((inner, outer), (1, 2));
    }
}
