//! Test support shared by the workspace's zero-allocation tests: one counting global
//! allocator instead of a copy per test file. A dev-dependency only, never linked into a
//! device binary.
//!
//! A test binary installs it once:
//!
//! ```ignore
//! #[global_allocator]
//! static GLOBAL: hfloc_testkit::CountingAllocator = hfloc_testkit::CountingAllocator;
//! ```
//!
//! then measures the calling thread with [`allocations_during`], or every thread of the
//! process (a camera loop's capture and sink threads) with [`process_allocations`].
//!
//! [`manifest_dir!`] is where a test finds the repository's files.

use std::alloc::{GlobalAlloc, Layout, System};

/// The calling package's folder, as a `PathBuf`: the value cargo sets when it runs the test, so
/// a binary built in another checkout (a target folder shared between clones, as CI's build
/// cache is) reads the files of the checkout under test; the build's own value where the
/// binary runs without cargo.
#[macro_export]
macro_rules! manifest_dir {
    () => {
        ::std::env::var_os("CARGO_MANIFEST_DIR").map_or_else(
            || ::std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")),
            ::std::path::PathBuf::from,
        )
    };
}
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

/// Forwards every call unchanged to the system allocator and counts allocations, zeroed
/// allocations and reallocations (frees are not counted): per thread and for the process.
#[derive(Debug, Clone, Copy, Default)]
pub struct CountingAllocator;

static PROCESS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    static THREAD: Cell<u64> = const { Cell::new(0) };
}

fn count_one() {
    PROCESS.fetch_add(1, Ordering::Relaxed);
    // `try_with` fails only during thread teardown, when nothing is being measured; the
    // const-initialised `Cell` itself never allocates.
    let _ = THREAD.try_with(|c| c.set(c.get() + 1));
}

// SAFETY: forwards every call unchanged to the system allocator; the counters are an atomic
// and a const-initialised thread-local `Cell`, neither of which allocates.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count_one();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count_one();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count_one();
        // SAFETY: same contract as the caller's; `ptr` came from `System` through this type.
        unsafe { System.realloc(ptr, layout, new_size) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's; `ptr` came from `System` through this type.
        unsafe { System.dealloc(ptr, layout) }
    }
}

/// Allocations the calling thread made while `f` ran, and `f`'s result. Zero unless the
/// binary installed [`CountingAllocator`] as its global allocator.
pub fn allocations_during<R>(f: impl FnOnce() -> R) -> (u64, R) {
    let before = THREAD.with(Cell::get);
    let result = f();
    (THREAD.with(Cell::get) - before, result)
}

/// Allocations by every thread of the process so far.
pub fn process_allocations() -> u64 {
    PROCESS.load(Ordering::SeqCst)
}
