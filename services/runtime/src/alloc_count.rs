//! A global allocator that counts allocations, so that a test can check the claim "no heap
//! allocation per sample": every process reports how many allocations its event loop made
//! (`ALTHOLD_ALLOC_REPORT=<dir>`), and a longer run must not make more than a shorter one.
//! Counting is one relaxed atomic add per allocation; the `althold` binary always installs it.
//!
//! Allocations made inside calls into dependencies are counted apart ([`outside`]): iceoryx2 0.10
//! itself allocates on its data path (an `Arc` per loaned sample, a `Vec` per WaitSet wait), and
//! the `mcap` writer regrows its chunk buffer and indexes for every chunk; this project cannot
//! change either. The test holds althold's own code to zero and reports the dependencies'.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static IN_DEPENDENCY: AtomicU64 = AtomicU64::new(0);

thread_local! {
    // Const-initialised, no destructor: reading it never allocates.
    static PAUSED: Cell<bool> = const { Cell::new(false) };
}

fn count() {
    let paused = PAUSED.try_with(Cell::get).unwrap_or(false);
    if paused {
        IN_DEPENDENCY.fetch_add(1, Ordering::Relaxed);
    } else {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    }
}

/// Runs `f` (a call into iceoryx2 or the MCAP writer) with its allocations counted apart.
pub fn outside<R>(f: impl FnOnce() -> R) -> R {
    let was = PAUSED.try_with(|p| p.replace(true)).unwrap_or(false);
    let r = f();
    let _ = PAUSED.try_with(|p| p.set(was));
    r
}

/// Runs `f` (althold code called back from inside a dependency) with its allocations counted.
pub fn inside<R>(f: impl FnOnce() -> R) -> R {
    let was = PAUSED.try_with(|p| p.replace(false)).unwrap_or(false);
    let r = f();
    let _ = PAUSED.try_with(|p| p.set(was));
    r
}

/// The system allocator, counting allocations and reallocations.
pub struct Counting;

// SAFETY: every call is forwarded unchanged to the system allocator; the counter has no effect on
// the memory handed out.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: same contract as ours.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: same contract as ours.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        // SAFETY: same contract as ours.
        unsafe { System.realloc(ptr, layout, new_size) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as ours.
        unsafe { System.dealloc(ptr, layout) }
    }
}

/// Allocations (and reallocations) so far in this process by althold's own code, and inside
/// dependencies' calls; 0 if [`Counting`] is not installed.
pub fn allocations() -> (u64, u64) {
    (
        ALLOCATIONS.load(Ordering::Relaxed),
        IN_DEPENDENCY.load(Ordering::Relaxed),
    )
}

/// The environment variable naming the directory where processes report their counts.
pub const REPORT_ENV: &str = "ALTHOLD_ALLOC_REPORT";

/// Writes `<dir>/<what>-<pid>.alloc` holding `"<ours> <dependencies'>"` allocations since `since`, if
/// [`REPORT_ENV`] is set.
pub fn report(what: &str, since: (u64, u64)) {
    if let Some(dir) = std::env::var_os(REPORT_ENV) {
        let now = allocations();
        let path = std::path::Path::new(&dir).join(format!("{what}-{}.alloc", std::process::id()));
        let text = format!("{} {}\n", now.0 - since.0, now.1 - since.1);
        if let Err(e) = std::fs::write(&path, text) {
            tracing::warn!("cannot write {}: {e}", path.display());
        }
    }
}
