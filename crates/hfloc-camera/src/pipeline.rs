//! The camera loop: capture on its own thread, localize on the caller's, stream every pose.
//!
//! Frames travel in a pool of [`POOL_FRAMES`] buffers allocated at start. Full frames go to
//! the processing thread through a channel of capacity 1 with latest-frame semantics: when
//! the processor is slower than the camera, the capture thread takes the waiting (stale)
//! frame back and puts the new one in its place, counting a drop; frames never queue up.
//! Processed buffers return through a second channel. Nothing allocates in steady state
//! (proved by `tests/zero_alloc_loop.rs`).
//!
//! Every frame has a deadline, its capture time plus the frame budget. A frame that reaches
//! the processor after its deadline is skipped (reported with status `skipped`), so a stall
//! never turns into a backlog of late poses.

use std::any::Any;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender, TryRecvError, TrySendError};

use crate::frame::GrayFrame;
use crate::processor::{
    FrameContext, FrameOutcome, FrameProcessor, PoseRecord, PoseStatus, TemporalPrior,
};
use crate::sink::{PoseSink, SinkStats};
use crate::source::{FrameSource, SourceError};
use crate::stats::LatencyHistogram;

/// Frame buffers in flight: one being filled, one waiting, one being processed.
pub const POOL_FRAMES: usize = 3;

/// How often a waiting thread looks at the stop flag.
const STOP_POLL: Duration = Duration::from_millis(20);

/// Exponential backoff between attempts to reopen a failed source.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Backoff {
    pub initial: Duration,
    pub max: Duration,
}

impl Default for Backoff {
    fn default() -> Self {
        Self {
            initial: Duration::from_millis(100),
            max: Duration::from_secs(5),
        }
    }
}

/// Loop settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoopConfig {
    pub frame_budget: Duration,
    /// Statistics are logged (`log::info!`) once per this many frames; 0 never.
    pub log_every_frames: u64,
    pub backoff: Backoff,
}

impl Default for LoopConfig {
    fn default() -> Self {
        Self {
            frame_budget: Duration::from_millis(50),
            log_every_frames: 100,
            backoff: Backoff::default(),
        }
    }
}

/// Why the loop could not run at all. Once running, it never fails: source errors are
/// retried and sink errors counted.
#[derive(Debug, thiserror::Error)]
pub enum LoopError {
    #[error("frame source reports an empty frame size {width}x{height}")]
    EmptyFormat { width: u32, height: u32 },
    #[error("cannot start the capture thread: {0}")]
    Thread(std::io::Error),
}

/// Why the loop returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoopEnd {
    /// The stop flag was set (SIGINT/SIGTERM).
    Stopped,
    /// `max_frames` frames were streamed.
    FrameLimit,
    /// The source ended (a replay without looping).
    EndOfStream,
}

/// Percentiles of one latency distribution, microseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LatencySummary {
    pub count: u64,
    pub p50_us: u32,
    pub p99_us: u32,
    pub max_us: u32,
    pub mean_us: f64,
}

impl LatencySummary {
    fn of(histogram: &LatencyHistogram) -> Self {
        Self {
            count: histogram.count(),
            p50_us: histogram.percentile_us(0.5),
            p99_us: histogram.percentile_us(0.99),
            max_us: histogram.max_us(),
            mean_us: histogram.mean_us(),
        }
    }
}

/// What a run did.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopReport {
    pub end: LoopEnd,
    pub elapsed: Duration,
    /// Frames the source delivered.
    pub frames_captured: u64,
    /// Stale frames replaced by a newer one before the processor took them.
    pub frames_dropped: u64,
    /// Frames that reached the processor after their deadline.
    pub frames_skipped: u64,
    /// Frames the processor ran on.
    pub frames_processed: u64,
    pub frames_localized: u64,
    /// Processed frames that finished after their deadline.
    pub budget_overruns: u64,
    /// Poses found through the temporal prior (retrieval skipped).
    pub prior_hits: u64,
    pub corrupt_frames: u64,
    pub source_errors: u64,
    pub source_restarts: u64,
    pub sink: SinkStats,
    /// Processed frames per second of wall time.
    pub achieved_rate_hz: f64,
    /// Capture to pose, processed frames.
    pub latency: LatencySummary,
    /// Time inside `FrameProcessor::process`.
    pub processing: LatencySummary,
    /// Processing time of frames that were handed a prior and localized through it.
    pub processing_with_prior: LatencySummary,
    /// Processing time of all other processed frames.
    pub processing_without_prior: LatencySummary,
}

/// Counters the capture thread shares with the processing thread.
#[derive(Debug, Default)]
struct CaptureCounters {
    captured: AtomicU64,
    dropped: AtomicU64,
    corrupt: AtomicU64,
    errors: AtomicU64,
    restarts: AtomicU64,
}

/// Sets the flag when dropped, so the capture thread stops even if the processor panics.
struct RaiseOnDrop<'a>(&'a AtomicBool);

impl Drop for RaiseOnDrop<'_> {
    fn drop(&mut self) {
        self.0.store(true, Ordering::SeqCst);
    }
}

/// Runs the loop until `stop` is set, `max_frames` frames have been streamed (processed or
/// skipped), or the source ends. Capture runs on a scoped thread; `processor` and `sink` run
/// on the caller's thread. The sink is flushed before returning.
pub fn run_loop<S, P, K>(
    config: &LoopConfig,
    source: &mut S,
    processor: &mut P,
    sink: &mut K,
    stop: &AtomicBool,
    max_frames: Option<u64>,
) -> Result<LoopReport, LoopError>
where
    S: FrameSource + ?Sized,
    P: FrameProcessor + ?Sized,
    K: PoseSink + ?Sized,
{
    let format = source.format();
    if format.width == 0 || format.height == 0 {
        return Err(LoopError::EmptyFormat {
            width: format.width,
            height: format.height,
        });
    }
    let (full_tx, full_rx) = crossbeam_channel::bounded::<GrayFrame>(1);
    let (empty_tx, empty_rx) = crossbeam_channel::bounded::<GrayFrame>(POOL_FRAMES);
    for _ in 0..POOL_FRAMES {
        // The channel has room for the whole pool.
        let _ = empty_tx.try_send(GrayFrame::new(format));
    }
    // The processing thread sleeps with `park` and the capture thread wakes it; channels are
    // only ever used with `try_send`/`try_recv`, because crossbeam's blocking path allocates
    // (the first time a thread waits on a channel), which could happen hours into a run.
    let processing_thread = std::thread::current();
    let counters = CaptureCounters::default();
    let shutdown = AtomicBool::new(false);
    let mut processing = ProcessingState::new(config);
    let started = Instant::now();

    let end = std::thread::scope(|scope| {
        let capture = Capture {
            source: &mut *source,
            full_tx,
            evict_rx: full_rx.clone(),
            empty_rx,
            counters: &counters,
            stop,
            shutdown: &shutdown,
            backoff: config.backoff,
            wake: processing_thread,
        };
        std::thread::Builder::new()
            .name("hfloc-capture".to_owned())
            .spawn_scoped(scope, move || capture.run())
            .map_err(LoopError::Thread)?;
        let _stop_capture = RaiseOnDrop(&shutdown);
        Ok(processing.run(
            &full_rx,
            &empty_tx,
            &mut *processor,
            &mut *sink,
            &counters,
            stop,
            max_frames,
        ))
    })?;

    sink.flush();
    let elapsed = started.elapsed();
    Ok(processing.report(end, elapsed, &counters, sink.stats()))
}

struct Capture<'a, S: FrameSource + ?Sized> {
    source: &'a mut S,
    full_tx: Sender<GrayFrame>,
    evict_rx: Receiver<GrayFrame>,
    empty_rx: Receiver<GrayFrame>,
    counters: &'a CaptureCounters,
    stop: &'a AtomicBool,
    shutdown: &'a AtomicBool,
    backoff: Backoff,
    /// The processing thread, unparked when a frame is published or capture ends.
    wake: std::thread::Thread,
}

fn panic_message(payload: &(dyn Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "non-string panic payload".to_owned())
}

impl<S: FrameSource + ?Sized> Capture<'_, S> {
    fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed) || self.shutdown.load(Ordering::Relaxed)
    }

    /// Captures until stopped or the source ends. Dropping `full_tx` on return tells the
    /// processing thread that no more frames come.
    fn run(self) {
        let wake = self.wake.clone();
        self.capture();
        wake.unpark();
    }

    fn capture(mut self) {
        let mut spare: Option<GrayFrame> = None;
        let mut sequence = 0u64;
        let mut delay = self.backoff.initial;
        while !self.stopping() {
            let mut frame = match spare.take() {
                Some(frame) => frame,
                // The pool guarantees a free buffer here (the processor holds at most one and
                // the hand-over slot another); waiting is only a safety net.
                None => match self.empty_rx.try_recv() {
                    Ok(frame) => frame,
                    Err(TryRecvError::Empty) => {
                        std::thread::sleep(Duration::from_millis(1));
                        continue;
                    }
                    Err(TryRecvError::Disconnected) => return,
                },
            };
            let result = catch_unwind(AssertUnwindSafe(|| self.source.next_frame(&mut frame)))
                .unwrap_or_else(|payload| {
                    Err(SourceError::Panicked {
                        reason: panic_message(payload.as_ref()),
                    })
                });
            match result {
                Ok(()) => {
                    frame.set_sequence(sequence);
                    sequence += 1;
                    self.counters.captured.fetch_add(1, Ordering::Relaxed);
                    delay = self.backoff.initial;
                    match self.publish(frame) {
                        Ok(recycled) => spare = recycled,
                        Err(()) => return,
                    }
                }
                Err(SourceError::EndOfStream) => return,
                Err(error) if !error.needs_restart() => {
                    self.counters.corrupt.fetch_add(1, Ordering::Relaxed);
                    log::debug!("capture: {error}");
                    spare = Some(frame);
                }
                Err(error) => {
                    spare = Some(frame);
                    self.counters.errors.fetch_add(1, Ordering::Relaxed);
                    log::warn!("capture: {error}; reopening in {delay:?}");
                    if !self.restart_with_backoff(&mut delay) {
                        return;
                    }
                }
            }
        }
    }

    /// Hands `frame` over, replacing a frame still waiting (latest-frame semantics). Returns
    /// the buffer the capture thread may fill next, if one came back; `Err` when the
    /// processing side is gone.
    fn publish(&self, frame: GrayFrame) -> Result<Option<GrayFrame>, ()> {
        let frame = match self.full_tx.try_send(frame) {
            Ok(()) => {
                self.wake.unpark();
                return Ok(None);
            }
            Err(TrySendError::Disconnected(_)) => return Err(()),
            Err(TrySendError::Full(frame)) => frame,
        };
        // The waiting frame is stale: take it back (unless the processor just took it).
        let stale = self.evict_rx.try_recv().ok();
        if stale.is_some() {
            self.counters.dropped.fetch_add(1, Ordering::Relaxed);
        }
        // Only this thread sends, so the slot is free now.
        match self.full_tx.try_send(frame) {
            Ok(()) => {
                self.wake.unpark();
                Ok(stale)
            }
            Err(TrySendError::Disconnected(_)) => Err(()),
            Err(TrySendError::Full(frame)) => {
                self.counters.dropped.fetch_add(1, Ordering::Relaxed);
                Ok(Some(stale.unwrap_or(frame)))
            }
        }
    }

    /// Waits `delay`, reopens the source, doubling `delay` up to the maximum after each
    /// failure. Returns false if the loop was stopped meanwhile.
    fn restart_with_backoff(&mut self, delay: &mut Duration) -> bool {
        let mut attempts = 0u32;
        loop {
            if !self.sleep_unless_stopped(*delay) {
                return false;
            }
            attempts += 1;
            let result = catch_unwind(AssertUnwindSafe(|| self.source.restart())).unwrap_or_else(
                |payload| {
                    Err(SourceError::Panicked {
                        reason: panic_message(payload.as_ref()),
                    })
                },
            );
            *delay = (*delay * 2).min(self.backoff.max);
            match result {
                Ok(()) => {
                    self.counters.restarts.fetch_add(1, Ordering::Relaxed);
                    log::info!("capture: source reopened after {attempts} attempt(s)");
                    return true;
                }
                Err(error) => {
                    log::warn!("capture: reopening failed: {error}; next attempt in {delay:?}")
                }
            }
        }
    }

    fn sleep_unless_stopped(&self, duration: Duration) -> bool {
        let until = Instant::now() + duration;
        loop {
            if self.stopping() {
                return false;
            }
            let now = Instant::now();
            if now >= until {
                return true;
            }
            std::thread::sleep((until - now).min(STOP_POLL));
        }
    }
}

/// The processing thread's statistics and temporal prior.
struct ProcessingState {
    config: LoopConfig,
    emitted: u64,
    skipped: u64,
    processed: u64,
    localized: u64,
    overruns: u64,
    prior_hits: u64,
    latency: LatencyHistogram,
    interval_latency: LatencyHistogram,
    processing: LatencyHistogram,
    with_prior: LatencyHistogram,
    without_prior: LatencyHistogram,
    interval_started: Instant,
    interval_processed: u64,
    prior: Option<PoseRecord>,
    prior_captured_at: Option<Instant>,
    prior_restarts: u64,
}

impl ProcessingState {
    fn new(config: &LoopConfig) -> Self {
        Self {
            config: *config,
            emitted: 0,
            skipped: 0,
            processed: 0,
            localized: 0,
            overruns: 0,
            prior_hits: 0,
            latency: LatencyHistogram::new(),
            interval_latency: LatencyHistogram::new(),
            processing: LatencyHistogram::new(),
            with_prior: LatencyHistogram::new(),
            without_prior: LatencyHistogram::new(),
            interval_started: Instant::now(),
            interval_processed: 0,
            prior: None,
            prior_captured_at: None,
            prior_restarts: 0,
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn run<P: FrameProcessor + ?Sized, K: PoseSink + ?Sized>(
        &mut self,
        full_rx: &Receiver<GrayFrame>,
        empty_tx: &Sender<GrayFrame>,
        processor: &mut P,
        sink: &mut K,
        counters: &CaptureCounters,
        stop: &AtomicBool,
        max_frames: Option<u64>,
    ) -> LoopEnd {
        self.interval_started = Instant::now();
        loop {
            if stop.load(Ordering::Relaxed) {
                return LoopEnd::Stopped;
            }
            if max_frames.is_some_and(|max| self.emitted >= max) {
                return LoopEnd::FrameLimit;
            }
            let frame = match full_rx.try_recv() {
                Ok(frame) => frame,
                Err(TryRecvError::Empty) => {
                    // The capture thread unparks after each frame; a wake-up that comes
                    // before the park makes it return at once, so none is lost.
                    std::thread::park_timeout(STOP_POLL);
                    continue;
                }
                Err(TryRecvError::Disconnected) => return LoopEnd::EndOfStream,
            };
            let record = self.process_frame(&frame, processor, counters);
            sink.send(&record);
            // The pool fits in the channel, so this never fails.
            let _ = empty_tx.try_send(frame);
            self.emitted += 1;
            if self.config.log_every_frames > 0
                && self.emitted.is_multiple_of(self.config.log_every_frames)
            {
                self.log_interval(counters, sink.stats());
            }
        }
    }

    fn process_frame<P: FrameProcessor + ?Sized>(
        &mut self,
        frame: &GrayFrame,
        processor: &mut P,
        counters: &CaptureCounters,
    ) -> PoseRecord {
        let started = Instant::now();
        let deadline = frame.captured_at() + self.config.frame_budget;
        // A reconnected camera may point anywhere: forget the prior.
        let restarts = counters.restarts.load(Ordering::Relaxed);
        if restarts != self.prior_restarts {
            self.prior_restarts = restarts;
            self.prior = None;
        }
        if started > deadline {
            self.skipped += 1;
            let outcome = FrameOutcome {
                status: PoseStatus::Skipped,
                ..FrameOutcome::failed()
            };
            return PoseRecord::new(
                frame,
                &outcome,
                started.saturating_duration_since(frame.captured_at()),
            );
        }
        let prior = self
            .prior
            .zip(self.prior_captured_at)
            .map(|(record, captured_at)| TemporalPrior {
                place: record.place,
                qvec: record.qvec,
                tvec: record.tvec,
                sequence: record.sequence,
                age: frame.captured_at().saturating_duration_since(captured_at),
            });
        let context = FrameContext { deadline, prior };
        let outcome = processor.process(frame, &context);
        let finished = Instant::now();

        let processing_time = finished - started;
        let latency = finished.saturating_duration_since(frame.captured_at());
        self.processed += 1;
        self.interval_processed += 1;
        self.processing.record(processing_time);
        if outcome.used_prior && outcome.status == PoseStatus::Localized {
            self.prior_hits += 1;
            self.with_prior.record(processing_time);
        } else {
            self.without_prior.record(processing_time);
        }
        self.latency.record(latency);
        self.interval_latency.record(latency);
        if finished > deadline {
            self.overruns += 1;
        }
        let record = PoseRecord::new(frame, &outcome, latency);
        if outcome.status == PoseStatus::Localized {
            self.localized += 1;
            self.prior = Some(record);
            self.prior_captured_at = Some(frame.captured_at());
        } else {
            self.prior = None;
            self.prior_captured_at = None;
        }
        record
    }

    fn log_interval(&mut self, counters: &CaptureCounters, sink: SinkStats) {
        let elapsed = self.interval_started.elapsed().as_secs_f64();
        let rate = if elapsed > 0.0 {
            self.interval_processed as f64 / elapsed
        } else {
            0.0
        };
        log::info!(
            "loop: {} frames, {:.1} Hz, latency p50 {:.1} ms p99 {:.1} ms, localized {}, dropped {}, skipped {}, \
             overruns {}, source errors {}, sink dropped {} failed {}",
            self.emitted,
            rate,
            f64::from(self.interval_latency.percentile_us(0.5)) / 1000.0,
            f64::from(self.interval_latency.percentile_us(0.99)) / 1000.0,
            self.localized,
            counters.dropped.load(Ordering::Relaxed),
            self.skipped,
            self.overruns,
            counters.errors.load(Ordering::Relaxed),
            sink.dropped,
            sink.failed,
        );
        self.interval_latency.clear();
        self.interval_processed = 0;
        self.interval_started = Instant::now();
    }

    fn report(
        &self,
        end: LoopEnd,
        elapsed: Duration,
        counters: &CaptureCounters,
        sink: SinkStats,
    ) -> LoopReport {
        let seconds = elapsed.as_secs_f64();
        LoopReport {
            end,
            elapsed,
            frames_captured: counters.captured.load(Ordering::Relaxed),
            frames_dropped: counters.dropped.load(Ordering::Relaxed),
            frames_skipped: self.skipped,
            frames_processed: self.processed,
            frames_localized: self.localized,
            budget_overruns: self.overruns,
            prior_hits: self.prior_hits,
            corrupt_frames: counters.corrupt.load(Ordering::Relaxed),
            source_errors: counters.errors.load(Ordering::Relaxed),
            source_restarts: counters.restarts.load(Ordering::Relaxed),
            sink,
            achieved_rate_hz: if seconds > 0.0 {
                self.processed as f64 / seconds
            } else {
                0.0
            },
            latency: LatencySummary::of(&self.latency),
            processing: LatencySummary::of(&self.processing),
            processing_with_prior: LatencySummary::of(&self.with_prior),
            processing_without_prior: LatencySummary::of(&self.without_prior),
        }
    }
}
