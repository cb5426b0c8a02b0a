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
//! Any number of threads may be inside scopes at once; they share the current slot (the bump
//! pointer moves under compare-and-swap). Entering is one atomic step on a word holding the
//! number of threads in scope and a "rewinding" bit: the thread that finds it at zero sets the
//! bit, rewinds, and clears it, and a thread arriving meanwhile waits those few instructions
//! before it counts itself in, so no thread ever allocates in a slot being rewound. Only the
//! thread that called [`scope`] is in it: threads it hands work to (tract's matmul workers
//! with `threads > 1`) allocate from the system allocator, and may free region blocks, which
//! is bookkeeping from any thread.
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
/// Threads inside a scope, plus [`REWINDING`] while the first of them moves to a free slot.
static ACTIVE_SCOPES: AtomicUsize = AtomicUsize::new(0);
/// Set in [`ACTIVE_SCOPES`] while a slot is being rewound; nobody else enters meanwhile.
const REWINDING: usize = 1 << (usize::BITS - 1);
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
        enter();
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

/// Counts this thread into the scopes in one atomic step; the first one in (count zero)
/// rewinds a free slot first, and whoever arrives during the rewind waits for it.
fn enter() {
    let mut state = ACTIVE_SCOPES.load(Ordering::Acquire);
    let mut waited = 0u32;
    loop {
        if state & REWINDING != 0 {
            // A rewind is a handful of atomic operations; yield only if its thread was
            // preempted in the middle.
            waited += 1;
            if waited.is_multiple_of(64) {
                std::thread::yield_now();
            } else {
                std::hint::spin_loop();
            }
            state = ACTIVE_SCOPES.load(Ordering::Acquire);
            continue;
        }
        let next = if state == 0 { REWINDING | 1 } else { state + 1 };
        match ACTIVE_SCOPES.compare_exchange_weak(state, next, Ordering::AcqRel, Ordering::Acquire)
        {
            Ok(_) => break,
            Err(actual) => state = actual,
        }
    }
    if state == 0 {
        rewind();
        ACTIVE_SCOPES.fetch_and(!REWINDING, Ordering::AcqRel);
    }
}

/// Moves to the next slot with no live block and rewinds it; if none is free, keeps filling
/// the current one. Only called with [`REWINDING`] set and no other thread in a scope.
fn rewind() {
    let current = CURRENT.load(Ordering::Acquire);
    if let Some(next) = (1..=SLOTS)
        .map(|k| (current + k) % SLOTS)
        .find(|&k| LIVE[k].load(Ordering::Acquire) == 0)
    {
        OFFSET[next].store(0, Ordering::Release);
        CURRENT.store(next, Ordering::Release);
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    const BLOCK: usize = 64;

    /// One region block, from inside a scope.
    fn block() -> Option<(*mut u8, usize)> {
        // SAFETY: non-zero size, power-of-two alignment.
        let layout = unsafe { Layout::from_size_align_unchecked(BLOCK, 8) };
        let p = bump(layout);
        slot_of(p).map(|slot| (p, slot))
    }

    /// Fills a block with `tag`, gives the other threads a moment, and reports whether the
    /// block still holds only `tag` (it would not if another thread had the same bytes).
    fn still_mine(p: *mut u8, tag: u8) -> bool {
        // SAFETY: `p` is a live region block of BLOCK bytes owned by this thread.
        let bytes = unsafe { std::slice::from_raw_parts_mut(p, BLOCK) };
        bytes.fill(tag);
        for _ in 0..16 {
            std::hint::spin_loop();
        }
        bytes.iter().all(|&b| b == tag)
    }

    /// Threads enter and leave scopes as fast as they can while the two other slots are held,
    /// so every entry that finds no thread in a scope rewinds the very slot the others
    /// allocate in. Before entering was one atomic step, a thread arriving during that rewind
    /// counted itself in and allocated at once, and the rewinder then reset the bump pointer
    /// under its block and handed the same bytes out again.
    #[test]
    fn threads_allocating_while_one_rewinds_never_share_a_block() {
        assert!(reserve(3 * 64 * BLOCK));
        // Hold a block in two slots: each scope moves to a free slot, so the third slot is the
        // only one left to rewind.
        let held: Vec<(*mut u8, usize)> = (0..2).filter_map(|_| scope(block)).collect();
        assert_eq!(held.len(), 2, "the region did not serve the held blocks");
        assert_ne!(held[0].1, held[1].1);

        let shared = std::sync::atomic::AtomicU64::new(0);
        let served = std::sync::atomic::AtomicU64::new(0);
        std::thread::scope(|threads| {
            for tag in [0x11_u8, 0x22, 0x33, 0x44] {
                let (shared, served) = (&shared, &served);
                threads.spawn(move || {
                    for _ in 0..2_000_000 {
                        scope(|| {
                            if let Some((p, slot)) = block() {
                                served.fetch_add(1, Ordering::Relaxed);
                                if !still_mine(p, tag) {
                                    shared.fetch_add(1, Ordering::Relaxed);
                                }
                                release(p, slot, BLOCK);
                            }
                        });
                    }
                });
            }
        });
        for (p, slot) in held {
            release(p, slot, BLOCK);
        }
        assert!(
            served.load(Ordering::Relaxed) > 0,
            "the region served nothing"
        );
        assert_eq!(
            shared.load(Ordering::Relaxed),
            0,
            "blocks handed to two threads at once"
        );
    }
}
