//! A frame arena for inference: a global allocator that keeps tract's per-run tensors off
//! the system allocator in steady state.
//!
//! tract allocates every intermediate tensor on each run. A binary that installs
//! [`FrameArena`] as its `#[global_allocator]` and calls [`reserve`] at start-up gets those
//! allocations served from one region reserved once: while a thread is inside [`scope`]
//! (every [`crate::Model::run`] is), allocations bump a pointer in the region and frees are
//! bookkeeping. Everything else goes to the system allocator unchanged.
//!
//! The region is split into [`SLOTS`] slots used in turn, one per scope: tract keeps a few
//! objects of one run alive until the next run replaces them, so the slot of the run before
//! last is free again by the time it comes round. A slot is only rewound when its live-block
//! count is zero and no thread is inside a scope, so a block that outlives its frame longer
//! (a cache tract fills lazily) is never overwritten: it keeps its slot from rewinding, the
//! slots fill up, and the overflow goes to the system allocator where [`thread_stats`] counts
//! it. Run a warm-up frame before measuring so one-time caches are made then.
//!
//! Without [`reserve`] (or when `FrameArena` is not the global allocator) scopes cost two
//! atomic operations and change nothing.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::ptr;
use std::sync::atomic::{AtomicPtr, AtomicUsize, Ordering};

/// Slots the region is split into.
pub const SLOTS: usize = 3;

static BASE: AtomicPtr<u8> = AtomicPtr::new(ptr::null_mut());
/// Bytes per slot.
static SLOT_SIZE: AtomicUsize = AtomicUsize::new(0);
static CURRENT: AtomicUsize = AtomicUsize::new(0);
static OFFSET: [AtomicUsize; SLOTS] = [const { AtomicUsize::new(0) }; SLOTS];
static LIVE: [AtomicUsize; SLOTS] = [const { AtomicUsize::new(0) }; SLOTS];
static ACTIVE_SCOPES: AtomicUsize = AtomicUsize::new(0);
static HIGH_WATER: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    static SCOPE_DEPTH: Cell<u32> = const { Cell::new(0) };
    static STATS: Cell<ThreadStats> = const { Cell::new(ThreadStats::ZERO) };
}

/// Allocator calls made by the current thread since it started.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ThreadStats {
    /// Calls that reached the system allocator (alloc, realloc or free), anywhere.
    pub system_calls: u64,
    /// Of those, calls made inside a [`scope`].
    pub system_calls_in_scope: u64,
    /// Allocations served from the region.
    pub arena_allocations: u64,
    /// In-scope allocations that did not fit in the region.
    pub overflows: u64,
}

impl ThreadStats {
    const ZERO: Self = Self {
        system_calls: 0,
        system_calls_in_scope: 0,
        arena_allocations: 0,
        overflows: 0,
    };
}

fn bump_stats(f: impl FnOnce(&mut ThreadStats)) {
    let _ = STATS.try_with(|cell| {
        let mut s = cell.get();
        f(&mut s);
        cell.set(s);
    });
}

/// The current thread's allocator statistics.
pub fn thread_stats() -> ThreadStats {
    STATS.try_with(Cell::get).unwrap_or_default()
}

/// Bytes of one slot in use at its fullest so far (`reserve` wants `SLOTS` times this).
pub fn high_water_bytes() -> usize {
    HIGH_WATER.load(Ordering::Relaxed)
}

fn in_scope() -> bool {
    SCOPE_DEPTH.try_with(|d| d.get() > 0).unwrap_or(false)
}

/// Reserves the region (once; later calls keep the first region). Returns false when the
/// system allocator refused the reservation.
pub fn reserve(bytes: usize) -> bool {
    if !BASE.load(Ordering::Acquire).is_null() {
        return true;
    }
    let Ok(layout) = Layout::from_size_align(bytes.max(4096), 4096) else {
        return false;
    };
    // SAFETY: the layout has a non-zero size.
    let base = unsafe { System.alloc(layout) };
    if base.is_null() {
        return false;
    }
    SLOT_SIZE.store(layout.size() / SLOTS, Ordering::Release);
    if BASE
        .compare_exchange(ptr::null_mut(), base, Ordering::AcqRel, Ordering::Acquire)
        .is_err()
    {
        // SAFETY: `base` came from `System.alloc(layout)` just above and was never shared.
        unsafe { System.dealloc(base, layout) };
    }
    true
}

/// Runs `f` with this thread's allocations served from the region.
pub fn scope<R>(f: impl FnOnce() -> R) -> R {
    let outermost = SCOPE_DEPTH.try_with(|d| d.get() == 0).unwrap_or(false);
    if outermost {
        if ACTIVE_SCOPES
            .compare_exchange(0, 1, Ordering::AcqRel, Ordering::Acquire)
            .is_ok()
        {
            // Nobody else can allocate in the region now: move to the next slot with no live
            // block and rewind it; if none is free, keep filling the current one.
            let current = CURRENT.load(Ordering::Acquire);
            if let Some(next) = (1..=SLOTS)
                .map(|k| (current + k) % SLOTS)
                .find(|&k| LIVE[k].load(Ordering::Acquire) == 0)
            {
                OFFSET[next].store(0, Ordering::Release);
                CURRENT.store(next, Ordering::Release);
            }
        } else {
            ACTIVE_SCOPES.fetch_add(1, Ordering::AcqRel);
        }
    }
    let _ = SCOPE_DEPTH.try_with(|d| d.set(d.get() + 1));
    struct Exit(bool);
    impl Drop for Exit {
        fn drop(&mut self) {
            let _ = SCOPE_DEPTH.try_with(|d| d.set(d.get().saturating_sub(1)));
            if self.0 {
                ACTIVE_SCOPES.fetch_sub(1, Ordering::AcqRel);
            }
        }
    }
    let _exit = Exit(outermost);
    f()
}

/// The slot holding `p`, if `p` is in the region.
fn slot_of(p: *mut u8) -> Option<usize> {
    let base = BASE.load(Ordering::Acquire) as usize;
    let size = SLOT_SIZE.load(Ordering::Acquire);
    let offset = (p as usize).checked_sub(base)?;
    (base != 0 && size != 0 && offset < size * SLOTS).then(|| offset / size)
}

/// Bump-allocates `layout` in the current slot, or returns null when it does not fit.
fn bump(layout: Layout) -> *mut u8 {
    let base = BASE.load(Ordering::Acquire) as usize;
    let size = SLOT_SIZE.load(Ordering::Acquire);
    if base == 0 {
        return ptr::null_mut();
    }
    let slot = CURRENT.load(Ordering::Acquire);
    let slot_base = base + slot * size;
    let mut current = OFFSET[slot].load(Ordering::Acquire);
    loop {
        let start = (slot_base + current).next_multiple_of(layout.align()) - slot_base;
        let Some(end) = start.checked_add(layout.size()).filter(|e| *e <= size) else {
            return ptr::null_mut();
        };
        match OFFSET[slot].compare_exchange_weak(current, end, Ordering::AcqRel, Ordering::Acquire)
        {
            Ok(_) => {
                LIVE[slot].fetch_add(1, Ordering::AcqRel);
                HIGH_WATER.fetch_max(end, Ordering::Relaxed);
                return (slot_base + start) as *mut u8;
            }
            Err(actual) => current = actual,
        }
    }
}

/// Frees a region block: bookkeeping, plus rewinding the bump pointer when it was the last
/// block of its slot (tensors often die in the reverse order of their birth).
fn release(p: *mut u8, slot: usize, size: usize) {
    let slot_base =
        BASE.load(Ordering::Acquire) as usize + slot * SLOT_SIZE.load(Ordering::Acquire);
    let start = p as usize - slot_base;
    let _ = OFFSET[slot].compare_exchange(start + size, start, Ordering::AcqRel, Ordering::Acquire);
    LIVE[slot].fetch_sub(1, Ordering::AcqRel);
}

/// The global allocator handle; all its state is in this module's statics.
#[derive(Debug, Default, Clone, Copy)]
pub struct FrameArena;

impl FrameArena {
    pub const fn new() -> Self {
        Self
    }
}

fn count_system() {
    let scoped = in_scope();
    bump_stats(|s| {
        s.system_calls += 1;
        s.system_calls_in_scope += u64::from(scoped);
    });
}

// SAFETY: blocks come either from `System` (and go back to it) or from the reserved region,
// whose slots are only rewound when no block in them is live; region blocks are aligned as requested
// and never overlap because the bump pointer only moves forward under CAS while blocks live.
unsafe impl GlobalAlloc for FrameArena {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if in_scope() {
            let p = bump(layout);
            if !p.is_null() {
                bump_stats(|s| s.arena_allocations += 1);
                return p;
            }
            bump_stats(|s| s.overflows += 1);
        }
        count_system();
        // SAFETY: forwarded contract of `GlobalAlloc::alloc`.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, p: *mut u8, layout: Layout) {
        if let Some(slot) = slot_of(p) {
            release(p, slot, layout.size());
            return;
        }
        count_system();
        // SAFETY: `p` is not in the region, so `System` allocated it with `layout`.
        unsafe { System.dealloc(p, layout) }
    }

    unsafe fn realloc(&self, p: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if let Some(slot) = slot_of(p) {
            // SAFETY: `new_size` with the old alignment is a valid layout per the contract.
            let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
            // SAFETY: forwarded contract; the old block stays valid until released below.
            let q = unsafe { self.alloc(new_layout) };
            if !q.is_null() {
                // SAFETY: both blocks are valid for the copied length and do not overlap.
                unsafe { ptr::copy_nonoverlapping(p, q, layout.size().min(new_size)) };
                release(p, slot, layout.size());
            }
            return q;
        }
        count_system();
        // SAFETY: `p` is not in the region, so `System` allocated it with `layout`.
        unsafe { System.realloc(p, layout, new_size) }
    }
}
