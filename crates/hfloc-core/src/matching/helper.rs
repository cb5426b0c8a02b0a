//! A second thread for the landmark search: the frame's queries split in two at a query-group
//! boundary, the caller's thread searching the first part with its engine while this thread
//! searches the second with its own, over the same rows.
//!
//! Inference runs before matching and PnP after it, so with one inference thread the second
//! core is idle while a frame matches. The thread starts with the matcher and sleeps on a
//! condition variable between frames, so a frame hands it work without allocating (the
//! localizer's zero-allocation test holds with it). Each query's two best rows do not depend
//! on the other queries, so the split gives the serial search's result exactly.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;

use super::MatchError;
use super::search::{NearestTwo, Segment};

/// One search handed to the thread: the engine and the inputs, by address, valid until the
/// caller has seen the job done ([`SearchHelper::search`] waits for that, unwinding included).
struct Job {
    engine: *mut NearestTwo,
    query: *const f32,
    query_len: usize,
    queries: usize,
    segments: *const Segment<'static>,
    segment_count: usize,
}

// SAFETY: the thread dereferences the pointers only between the hand-over and the caller's
// wait for `Done`, while the caller leaves the engine alone and keeps the inputs borrowed.
// `NearestTwo` and `Segment` hold plain data (vectors, slices, function pointers).
unsafe impl Send for Job {}

enum State {
    Idle,
    Work(Job),
    Done { panicked: bool },
    Quit,
}

struct Shared {
    state: Mutex<State>,
    changed: Condvar,
    /// The helper thread's allocations while handling jobs, for the zero-allocation test.
    #[cfg(test)]
    allocations: std::sync::atomic::AtomicU64,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        // Every critical section only moves a `State`: a poisoned lock still holds a valid one.
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn wait<'a>(&self, guard: MutexGuard<'a, State>) -> MutexGuard<'a, State> {
        self.changed
            .wait(guard)
            .unwrap_or_else(PoisonError::into_inner)
    }

    /// Blocks until the job handed over is done, leaves the state idle and says whether the
    /// search panicked.
    fn wait_done(&self) -> bool {
        let mut state = self.lock();
        loop {
            match *state {
                State::Done { panicked } => {
                    *state = State::Idle;
                    return panicked;
                }
                // The thread is gone: nothing holds the job's pointers any more.
                State::Quit => return true,
                _ => state = self.wait(state),
            }
        }
    }
}

/// Waits for the handed-over job when dropped, so the caller's borrows outlive the thread's
/// use of them even if the caller's own part panics.
struct WaitOnDrop<'a> {
    shared: &'a Shared,
    waited: Option<bool>,
}

impl WaitOnDrop<'_> {
    fn finish(mut self) -> bool {
        let panicked = self.shared.wait_done();
        self.waited = Some(panicked);
        panicked
    }
}

impl Drop for WaitOnDrop<'_> {
    fn drop(&mut self) {
        if self.waited.is_none() {
            self.shared.wait_done();
        }
    }
}

/// The second engine and the thread that runs it.
pub(super) struct SearchHelper {
    engine: NearestTwo,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for SearchHelper {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SearchHelper")
            .field("max_queries", &self.engine.max_queries())
            .finish_non_exhaustive()
    }
}

impl SearchHelper {
    /// Starts the thread, with an engine for the second part of the queries.
    pub(super) fn start(engine: NearestTwo) -> Result<Self, MatchError> {
        let shared = Arc::new(Shared {
            state: Mutex::new(State::Idle),
            changed: Condvar::new(),
            #[cfg(test)]
            allocations: std::sync::atomic::AtomicU64::new(0),
        });
        let theirs = Arc::clone(&shared);
        let thread = std::thread::Builder::new()
            .name("hfloc-match".into())
            .spawn(move || run(&theirs))
            .map_err(|e| MatchError::HelperThread(e.to_string()))?;
        Ok(Self {
            engine,
            shared,
            thread: Some(thread),
        })
    }

    /// The engine that searched the second part.
    pub(super) fn engine(&self) -> &NearestTwo {
        &self.engine
    }

    pub(super) fn max_queries(&self) -> usize {
        self.engine.max_queries()
    }

    /// Allocations the helper thread made while waiting for, running and reporting jobs.
    #[cfg(test)]
    pub(super) fn allocations(&self) -> u64 {
        self.shared
            .allocations
            .load(std::sync::atomic::Ordering::SeqCst)
    }

    /// Searches `first.search(query, split, segments)` on this thread and the queries from
    /// `split` on (`queries - split` of them, at most [`Self::max_queries`]) on the helper's,
    /// side by side. If the helper's search panicked, its part is searched again here.
    pub(super) fn search(
        &mut self,
        first: &mut NearestTwo,
        query: &[f32],
        queries: usize,
        split: usize,
        segments: &[Segment<'_>],
    ) {
        let dim = first.dim();
        let rest = &query[split * dim..queries * dim];
        let job = Job {
            engine: &raw mut self.engine,
            query: rest.as_ptr(),
            query_len: rest.len(),
            queries: queries - split,
            segments: segments.as_ptr().cast::<Segment<'static>>(),
            segment_count: segments.len(),
        };
        let handed = {
            let mut state = self.shared.lock();
            if matches!(*state, State::Idle) {
                *state = State::Work(job);
                true
            } else {
                false
            }
        };
        if !handed {
            // The thread has quit (it never does while the matcher lives): search serially.
            first.search(query, split, segments);
            self.engine.search(rest, queries - split, segments);
            return;
        }
        self.shared.changed.notify_all();
        let wait = WaitOnDrop {
            shared: &self.shared,
            waited: None,
        };
        first.search(query, split, segments);
        if wait.finish() {
            log::warn!("matching helper thread panicked; its queries were searched again");
            self.engine.search(rest, queries - split, segments);
        }
    }
}

impl Drop for SearchHelper {
    fn drop(&mut self) {
        *self.shared.lock() = State::Quit;
        self.shared.changed.notify_all();
        if let Some(thread) = self.thread.take() {
            // A panic inside a search was caught there; nothing else in the loop panics.
            let _ = thread.join();
        }
    }
}

/// The helper thread: waits for a job, runs it, reports it done, until told to quit.
fn run(shared: &Shared) {
    loop {
        #[cfg(test)]
        let outcome = {
            let (count, outcome) = super::test_support::allocations_during(|| next_job(shared));
            // Counted before `Done` is published, so a caller that has seen it sees the count.
            shared
                .allocations
                .fetch_add(count, std::sync::atomic::Ordering::SeqCst);
            outcome
        };
        #[cfg(not(test))]
        let outcome = next_job(shared);
        let Some(panicked) = outcome else {
            return;
        };
        *shared.lock() = State::Done { panicked };
        shared.changed.notify_all();
    }
}

/// Waits for a job and runs it: whether the search panicked, or `None` once told to quit.
fn next_job(shared: &Shared) -> Option<bool> {
    let job = {
        let mut state = shared.lock();
        loop {
            match std::mem::replace(&mut *state, State::Idle) {
                State::Work(job) => break job,
                State::Quit => {
                    *state = State::Quit;
                    return None;
                }
                other => {
                    *state = other;
                    state = shared.wait(state);
                }
            }
        }
    };
    let outcome = catch_unwind(AssertUnwindSafe(|| {
        // SAFETY: the caller keeps the engine and the inputs untouched and borrowed until it
        // has seen `Done` (the job's contract, above).
        let (engine, query, segments) = unsafe {
            (
                &mut *job.engine,
                std::slice::from_raw_parts(job.query, job.query_len),
                std::slice::from_raw_parts(job.segments, job.segment_count),
            )
        };
        engine.search(query, job.queries, segments);
    }));
    Some(outcome.is_err())
}
