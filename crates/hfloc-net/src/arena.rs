//! A frame arena for inference: a global allocator that keeps tract's per-run tensors off
//! the system allocator in steady state, in memory that stays bounded by what one frame
//! needs at once.
//!
//! tract allocates every intermediate tensor on each run. A binary that installs
//! [`FrameArena`] as its `#[global_allocator]` and calls [`reserve`] at start-up gets those
//! allocations served from one region reserved once: while a thread is inside [`scope`]
//! (every [`crate::Model::run`] is), allocations come from a TLSF pool over the region
//! (`rlsf`: constant-time allocate and free, blocks coalesced as they are freed, in any
//! order). Everything else goes to the system allocator unchanged.
//!
//! Why TLSF and not a bump pointer: tract frees tensors in whatever order the plan last uses
//! them, so a bump region only reclaims what dies last-in first-out and grows to the sum of
//! a frame's allocations (about 170 MiB at 640x480) instead of its peak of live bytes (about
//! 40 MiB). The region is reserved untouched; the pages the pool hands out become resident
//! once and stay, so after the first frames no run page-faults or calls the system.
//!
//! Blocks may be freed from any thread (tract's matmul workers with `threads > 1` allocate
//! from the system allocator but may free region blocks); the pool sits behind a mutex that
//! only the arena's own bookkeeping holds, never across a call out.
//!
//! Without [`reserve`] (or when `FrameArena` is not the global allocator) scopes change
//! nothing.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::ptr::{self, NonNull};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, MutexGuard, PoisonError};

use rlsf::Tlsf;

/// First-level classes: blocks up to `GRANULARITY << 30` bytes (32 GiB on 64-bit), so one
/// free block covers any region a board can reserve.
const FIRST_LEVELS: usize = 30;
/// Second-level classes per first level: 16 keeps the worst-case rounding waste near 6 %.
const SECOND_LEVELS: usize = 16;

type Pool = Tlsf<'static, u32, u16, FIRST_LEVELS, SECOND_LEVELS>;

/// The pool and its statistics, guarded together.
struct Region {
    pool: Pool,
    /// Bytes currently allocated from the pool (requested sizes).
    live: usize,
    /// Most bytes ever live at once.
    peak_live: usize,
    /// Highest end of a block ever handed out, from the region's start: the span of pages
    /// the pool has touched.
    touched: usize,
}

static REGION: Mutex<Region> = Mutex::new(Region {
    pool: Tlsf::new(),
    live: 0,
    peak_live: 0,
    touched: 0,
});
/// The region's address range, readable without the lock (a free asks "is this mine?").
static BASE: AtomicUsize = AtomicUsize::new(0);
static LEN: AtomicUsize = AtomicUsize::new(0);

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

/// What the region holds, process-wide.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RegionStats {
    /// Bytes reserved.
    pub reserved: usize,
    /// Bytes allocated from the region now.
    pub live: usize,
    /// Most bytes ever allocated from the region at once.
    pub peak_live: usize,
    /// Span of the region ever handed out: an upper bound on its resident pages.
    pub touched: usize,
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

/// The region's statistics.
pub fn region_stats() -> RegionStats {
    let region = lock();
    RegionStats {
        reserved: LEN.load(Ordering::Acquire),
        live: region.live,
        peak_live: region.peak_live,
        touched: region.touched,
    }
}

/// The pool; a panic cannot leave it half-updated (nothing in it panics), so a poisoned
/// lock is taken as is.
fn lock() -> MutexGuard<'static, Region> {
    REGION.lock().unwrap_or_else(PoisonError::into_inner)
}

fn in_scope() -> bool {
    SCOPE_DEPTH.try_with(|d| d.get() > 0).unwrap_or(false)
}

/// Reserves the region (once; later calls keep the first region). Returns false when the
/// system allocator refused the reservation.
///
/// Its pages stay untouched until the pool hands them out, so a generous reservation costs
/// address space, not memory. Reserving also turns off tract's kept packs
/// (`TRACT_KEPT_PACK_BYTES`, 64 MiB by default), which hold each matrix product's packed
/// input between runs to spare the next run an allocation: the pool makes that allocation
/// cheap and already resident, so they would only hold memory. An explicit
/// `TRACT_KEPT_PACK_BYTES` in the environment still wins. And it keeps large system blocks in
/// mappings of their own ([`keep_large_blocks_mapped`]).
pub fn reserve(bytes: usize) -> bool {
    let mut region = lock();
    if BASE.load(Ordering::Acquire) != 0 {
        return true;
    }
    let Ok(layout) = Layout::from_size_align(bytes.max(4096), 4096) else {
        return false;
    };
    // SAFETY: the layout has a non-zero size.
    let Some(base) = NonNull::new(unsafe { System.alloc(layout) }) else {
        return false;
    };
    // SAFETY: the block was just allocated for the process's lifetime (never freed) and is
    // owned by the pool from here on.
    unsafe {
        region
            .pool
            .insert_free_block_ptr(NonNull::slice_from_raw_parts(base, layout.size()));
    }
    LEN.store(layout.size(), Ordering::Release);
    BASE.store(base.as_ptr() as usize, Ordering::Release);
    drop(region);
    let _ = tract_onnx::tract_core::knobs::set_config_global("TRACT_KEPT_PACK_BYTES", "0");
    keep_large_blocks_mapped();
    true
}

/// glibc serves a block of 128 KiB or more from a mapping of its own, which goes back to the
/// kernel when freed, but the first such free raises that threshold to the block's size (up
/// to 32 MiB): from then on blocks of that size come from the heap, which keeps them resident
/// once freed, below whatever is still live above them. Model loading and image decoding free
/// such blocks (2.5 MiB of the heap at 640x480, BENCHMARKS.md "Memory"). Fixing the threshold
/// at glibc's default keeps every large block mapped; the frame itself allocates in the region.
fn keep_large_blocks_mapped() {
    #[cfg(target_env = "gnu")]
    // SAFETY: `mallopt` only sets glibc's tunable; 128 KiB is its documented default.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 128 << 10);
    }
}

/// Hands the system allocator's free memory back to the kernel: model loading and tract's
/// graph optimisation free far more than they keep (about 15 MiB at 640x480), and glibc
/// keeps what it freed resident. Call once after start-up; a no-op off glibc.
pub fn trim_system_heap() {
    #[cfg(target_env = "gnu")]
    // SAFETY: `malloc_trim` only walks glibc's own free lists.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Runs `f` with this thread's allocations served from the region.
pub fn scope<R>(f: impl FnOnce() -> R) -> R {
    let _ = SCOPE_DEPTH.try_with(|d| d.set(d.get() + 1));
    struct Exit;
    impl Drop for Exit {
        fn drop(&mut self) {
            let _ = SCOPE_DEPTH.try_with(|d| d.set(d.get().saturating_sub(1)));
        }
    }
    let _exit = Exit;
    f()
}

/// Whether `p` lies in the region.
fn in_region(p: *mut u8) -> bool {
    let base = BASE.load(Ordering::Acquire);
    base != 0 && (p as usize).wrapping_sub(base) < LEN.load(Ordering::Acquire)
}

/// A block of `layout` from the pool, or null when it does not fit.
fn pool_alloc(layout: Layout) -> *mut u8 {
    if BASE.load(Ordering::Acquire) == 0 {
        return ptr::null_mut();
    }
    let mut region = lock();
    let Some(p) = region.pool.allocate(layout) else {
        return ptr::null_mut();
    };
    region.live += layout.size();
    region.peak_live = region.peak_live.max(region.live);
    let end = p.as_ptr() as usize + layout.size() - BASE.load(Ordering::Acquire);
    region.touched = region.touched.max(end);
    p.as_ptr()
}

/// Returns a region block to the pool.
///
/// # Safety
/// `p` came from [`pool_alloc`] with `layout` and is not used afterwards.
unsafe fn pool_free(p: *mut u8, layout: Layout) {
    let mut region = lock();
    region.live -= layout.size();
    // SAFETY: per this function's contract, `p` is a live pool block of this alignment.
    unsafe {
        region
            .pool
            .deallocate(NonNull::new_unchecked(p), layout.align())
    };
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

// SAFETY: blocks come either from `System` (and go back to it) or from the region's pool
// (and go back to it: `in_region` tells them apart by address); the pool hands out
// non-overlapping blocks of the requested alignment and is only touched under its lock.
unsafe impl GlobalAlloc for FrameArena {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if in_scope() {
            let p = pool_alloc(layout);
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

    /// Outside a frame, the system's zeroed allocation: a large block then comes as fresh
    /// pages that become resident only when written, where the default (`alloc`, then zero
    /// every byte) made resident at once the whole of each workspace sized for the largest
    /// frame (the matchers' i8 buffers, which an f16 map never touches, among them).
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if in_scope() {
            // SAFETY: forwarded contract of `GlobalAlloc::alloc_zeroed`.
            let p = unsafe { self.alloc(layout) };
            if !p.is_null() {
                // SAFETY: `p` is valid for `layout.size()` bytes.
                unsafe { ptr::write_bytes(p, 0, layout.size()) };
            }
            return p;
        }
        count_system();
        // SAFETY: forwarded contract of `GlobalAlloc::alloc_zeroed`.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, p: *mut u8, layout: Layout) {
        if in_region(p) {
            // SAFETY: a region block is a pool block allocated with `layout`.
            unsafe { pool_free(p, layout) };
            return;
        }
        count_system();
        // SAFETY: `p` is not in the region, so `System` allocated it with `layout`.
        unsafe { System.dealloc(p, layout) }
    }

    unsafe fn realloc(&self, p: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if in_region(p) {
            // SAFETY: `new_size` with the old alignment is a valid layout per the contract.
            let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
            // SAFETY: forwarded contract; the old block stays valid until freed below.
            let q = unsafe { self.alloc(new_layout) };
            if !q.is_null() {
                // SAFETY: both blocks are valid for the copied length and do not overlap.
                unsafe { ptr::copy_nonoverlapping(p, q, layout.size().min(new_size)) };
                // SAFETY: `p` is a pool block of `layout`, no longer used.
                unsafe { pool_free(p, layout) };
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

    /// The region every test shares (it is reserved once per process).
    const REGION_BYTES: usize = 64 << 20;

    fn layout(size: usize) -> Layout {
        Layout::from_size_align(size, 64).unwrap()
    }

    /// A frame's worth of blocks freed in an order that is neither the allocation order nor
    /// its reverse, as tract's plan frees tensors. A bump region reclaims none of them until
    /// the last goes and spans the sum of the frame; the pool reuses them frame after frame,
    /// so what it has touched stays near one frame's peak of live bytes.
    #[test]
    fn frames_freed_out_of_order_reuse_the_same_memory() {
        assert!(reserve(REGION_BYTES));
        let sizes: Vec<usize> = (0..40).map(|i| (1 + (i * 7) % 13) << 14).collect();
        let frame_total: usize = sizes.iter().sum();
        let before = region_stats();
        let mut peak_in_frame = 0;
        for _ in 0..50 {
            let mut live: Vec<Option<(*mut u8, Layout)>> = Vec::new();
            let mut live_bytes = 0;
            for (i, &size) in sizes.iter().enumerate() {
                let p = pool_alloc(layout(size));
                assert!(!p.is_null(), "the region ran out");
                live.push(Some((p, layout(size))));
                live_bytes += size;
                peak_in_frame = peak_in_frame.max(live_bytes);
                // Each tensor dies two allocations after its birth, the odd ones later.
                if i >= 2
                    && i % 2 == 0
                    && let Some((q, l)) = live[i - 2].take()
                {
                    // SAFETY: a live pool block of layout `l`.
                    unsafe { pool_free(q, l) };
                    live_bytes -= l.size();
                }
            }
            for (q, l) in live.into_iter().flatten() {
                // SAFETY: a live pool block of layout `l`.
                unsafe { pool_free(q, l) };
            }
        }
        // The first frame may touch fresh memory; the other 49 replay it in place. (Other
        // tests share the region, holding at most a few MiB meanwhile.)
        let grown = region_stats().touched.saturating_sub(before.touched);
        assert!(
            grown <= frame_total + (4 << 20),
            "50 frames of {frame_total} bytes (peak {peak_in_frame} live) touched {grown} more bytes"
        );
    }

    /// Threads allocate, fill, check and free blocks as fast as they can: no block is ever
    /// handed to two of them at once, and every byte goes back to the pool.
    #[test]
    fn threads_allocating_at_once_never_share_a_block() {
        assert!(reserve(REGION_BYTES));
        const BLOCK: usize = 256;
        let shared = std::sync::atomic::AtomicU64::new(0);
        let served = std::sync::atomic::AtomicU64::new(0);
        std::thread::scope(|threads| {
            for tag in [0x11_u8, 0x22, 0x33, 0x44] {
                let (shared, served) = (&shared, &served);
                threads.spawn(move || {
                    for _ in 0..200_000 {
                        let p = pool_alloc(layout(BLOCK));
                        if p.is_null() {
                            continue;
                        }
                        served.fetch_add(1, Ordering::Relaxed);
                        // SAFETY: a live pool block of BLOCK bytes owned by this thread.
                        let bytes = unsafe { std::slice::from_raw_parts_mut(p, BLOCK) };
                        bytes.fill(tag);
                        std::hint::spin_loop();
                        if bytes.iter().any(|&b| b != tag) {
                            shared.fetch_add(1, Ordering::Relaxed);
                        }
                        // SAFETY: the block is live and of this layout.
                        unsafe { pool_free(p, layout(BLOCK)) };
                    }
                });
            }
        });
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

    /// A zeroed block is zero in a frame, where the pool hands back a block just written
    /// and freed, and outside one, where it comes from the system's zeroed allocation.
    #[test]
    fn zeroed_blocks_are_zero_in_and_out_of_a_frame() {
        assert!(reserve(REGION_BYTES));
        let arena = FrameArena::new();
        let size = 256 << 10;
        let zeroed = |p: *mut u8| {
            assert!(!p.is_null());
            // SAFETY: `p` is a live block of `size` bytes.
            unsafe { std::slice::from_raw_parts(p, size) }
                .iter()
                .all(|&b| b == 0)
        };
        scope(|| {
            for _ in 0..3 {
                // SAFETY: a valid non-zero layout; each block is freed with it.
                unsafe {
                    let dirty = arena.alloc(layout(size));
                    ptr::write_bytes(dirty, 0xAB, size);
                    arena.dealloc(dirty, layout(size));
                    let p = arena.alloc_zeroed(layout(size));
                    assert!(in_region(p) && zeroed(p));
                    arena.dealloc(p, layout(size));
                }
            }
        });
        // SAFETY: as above.
        unsafe {
            let p = arena.alloc_zeroed(layout(size));
            assert!(!in_region(p) && zeroed(p));
            arena.dealloc(p, layout(size));
        }
    }

    /// A block the pool cannot fit is refused (the allocator then falls back to the system),
    /// and the pool is whole again once everything is freed.
    #[test]
    fn a_block_larger_than_the_region_is_refused() {
        assert!(reserve(REGION_BYTES));
        assert!(pool_alloc(layout(REGION_BYTES + 1)).is_null());
        let p = pool_alloc(layout(1 << 20));
        assert!(!p.is_null() && in_region(p));
        // SAFETY: a live pool block of this layout.
        unsafe { pool_free(p, layout(1 << 20)) };
        assert!(!in_region(ptr::null_mut()));
    }
}
