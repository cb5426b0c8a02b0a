//! The loop end to end on replayed frames: latest-frame hand-over, deadlines, the temporal
//! prior, recovery from an unplugged camera, stopping. No assertion depends on timing.
#![allow(clippy::unwrap_used)]

mod common;

use std::io::{self, Write};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use common::{
    BackloggedSource, PanickingSource, SleepingProcessor, UnpluggedSource, synthetic_replay,
};
use hfloc_camera::pipeline::{LoopEnd, POOL_FRAMES};
use hfloc_camera::sink::{MemorySink, WriterSink};
use hfloc_camera::{Backoff, FrameFormat, LoopConfig, LoopError, PoseSink, PoseStatus, run_loop};

const TINY: FrameFormat = FrameFormat {
    width: 32,
    height: 24,
};

fn config(budget_ms: u64) -> LoopConfig {
    LoopConfig {
        frame_budget: Duration::from_millis(budget_ms),
        log_every_frames: 10,
        backoff: Backoff {
            initial: Duration::from_millis(1),
            max: Duration::from_millis(4),
        },
    }
}

#[test]
fn replay_streams_every_frame_through_processor_and_sink_then_ends() {
    let mut source = synthetic_replay(TINY, 20, Some(500.0), false);
    let mut processor = SleepingProcessor::new(Duration::ZERO, 64);
    let mut sink = MemorySink::with_capacity(64);
    let stop = AtomicBool::new(false);
    // A generous budget: every frame is processed even on a loaded machine.
    let report = run_loop(
        &config(10_000),
        &mut source,
        &mut processor,
        &mut sink,
        &stop,
        None,
    )
    .unwrap();

    assert_eq!(report.end, LoopEnd::EndOfStream);
    assert_eq!(report.frames_captured, 20);
    let records = sink.records();
    assert_eq!(
        records.len() as u64,
        report.frames_processed + report.frames_skipped
    );
    assert_eq!(
        report.frames_captured,
        report.frames_processed + report.frames_skipped + report.frames_dropped
    );
    assert!(
        records.windows(2).all(|w| w[0].sequence < w[1].sequence),
        "sequences must increase"
    );
    assert!(
        records
            .windows(2)
            .all(|w| w[0].timestamp_ns <= w[1].timestamp_ns)
    );
    // The processor saw each frame's own pixels: frame i of the replay is filled with i.
    for seen in &processor.seen {
        let mut expected = hfloc_camera::GrayFrame::new(TINY);
        expected.pixels_mut().fill(seen.sequence as u8);
        assert_eq!(
            seen.checksum,
            expected.checksum(),
            "frame {}",
            seen.sequence
        );
    }
    assert_eq!(report.sink.sent, records.len() as u64);
    assert!(report.latency.count > 0 && report.latency.p99_us >= report.latency.p50_us);
}

#[test]
fn slow_processor_drops_stale_frames_instead_of_queueing_them() {
    // The camera runs flat out; the processor takes 5 ms a frame.
    let mut source = synthetic_replay(TINY, 8, None, true);
    let mut processor = SleepingProcessor::new(Duration::from_millis(5), 64);
    let mut sink = MemorySink::with_capacity(64);
    let stop = AtomicBool::new(false);
    let report = run_loop(
        &config(10_000),
        &mut source,
        &mut processor,
        &mut sink,
        &stop,
        Some(20),
    )
    .unwrap();

    assert_eq!(report.end, LoopEnd::FrameLimit);
    assert_eq!(sink.records().len(), 20);
    assert!(report.frames_dropped > 0, "{report:?}");
    // Nothing queues: every captured frame was streamed, dropped, or is one of the few
    // buffers in flight when the loop stopped.
    let streamed = report.frames_processed + report.frames_skipped;
    let unaccounted = report.frames_captured - streamed - report.frames_dropped;
    assert!(unaccounted <= POOL_FRAMES as u64, "{report:?}");
    // Drops show up as gaps in the streamed sequence numbers.
    assert!(
        sink.records()
            .windows(2)
            .any(|w| w[1].sequence > w[0].sequence + 1)
    );
}

#[test]
fn frames_that_arrive_after_their_deadline_are_skipped_not_processed() {
    // Every third frame leaves the "driver" a second old; the budget is 500 ms.
    let replay = synthetic_replay(TINY, 30, Some(1000.0), false);
    let mut source = BackloggedSource::new(replay, 3, Duration::from_secs(1));
    let mut processor = SleepingProcessor::new(Duration::ZERO, 64);
    let mut sink = MemorySink::with_capacity(64);
    let stop = AtomicBool::new(false);
    let report = run_loop(
        &config(500),
        &mut source,
        &mut processor,
        &mut sink,
        &stop,
        None,
    )
    .unwrap();

    assert!(report.frames_skipped > 0, "{report:?}");
    let skipped: Vec<u64> = sink
        .records()
        .iter()
        .filter(|r| r.status == PoseStatus::Skipped)
        .map(|r| r.sequence)
        .collect();
    assert_eq!(skipped.len() as u64, report.frames_skipped);
    // Only the backlogged frames (sequence 2, 5, 8, ...) were skipped, and the processor never saw them.
    assert!(skipped.iter().all(|s| s % 3 == 2), "{skipped:?}");
    assert!(
        processor
            .seen
            .iter()
            .all(|seen| !skipped.contains(&seen.sequence))
    );
    assert!(
        sink.records()
            .iter()
            .filter(|r| r.status == PoseStatus::Skipped)
            .all(|r| r.latency_us >= 1_000_000)
    );
}

#[test]
fn temporal_prior_is_the_last_localized_frame_and_is_cleared_by_a_failure() {
    let mut source = synthetic_replay(TINY, 12, Some(500.0), false);
    let mut processor = SleepingProcessor::new(Duration::ZERO, 64);
    processor.fail_every = Some(4);
    let mut sink = MemorySink::with_capacity(64);
    let stop = AtomicBool::new(false);
    let report = run_loop(
        &config(10_000),
        &mut source,
        &mut processor,
        &mut sink,
        &stop,
        None,
    )
    .unwrap();

    let seen = &processor.seen;
    assert_eq!(seen[0].prior_sequence, None, "the first frame has no prior");
    for pair in seen.windows(2) {
        let (previous, current) = (pair[0], pair[1]);
        let previous_failed = sink
            .records()
            .iter()
            .any(|r| r.sequence == previous.sequence && r.status == PoseStatus::Failed);
        if previous_failed {
            assert_eq!(current.prior_sequence, None, "a failure clears the prior");
        } else {
            assert_eq!(current.prior_sequence, Some(previous.sequence));
        }
    }
    assert!(report.prior_hits > 0);
    assert_eq!(
        report.processing_with_prior.count + report.processing_without_prior.count,
        report.frames_processed
    );
    assert!(sink.records().iter().any(|r| r.used_prior));
}

#[test]
fn unplugged_camera_is_reopened_with_backoff_and_the_loop_resumes() {
    // Unplugged after 10 frames; the first 3 reopen attempts fail.
    let replay = synthetic_replay(TINY, 5, Some(1000.0), true);
    let mut source = UnpluggedSource::new(replay, 10, 3);
    let mut processor = SleepingProcessor::new(Duration::ZERO, 64);
    let mut sink = MemorySink::with_capacity(64);
    let stop = AtomicBool::new(false);
    let report = run_loop(
        &config(10_000),
        &mut source,
        &mut processor,
        &mut sink,
        &stop,
        Some(30),
    )
    .unwrap();

    assert_eq!(report.end, LoopEnd::FrameLimit);
    assert_eq!(
        sink.records().len(),
        30,
        "the loop resumed after the outage"
    );
    assert_eq!(report.source_errors, 1);
    assert_eq!(report.source_restarts, 1);
    assert_eq!(
        source.restart_calls, 4,
        "three refused attempts, then success"
    );
    // Sequence numbers keep increasing across the reconnection.
    assert!(
        sink.records()
            .windows(2)
            .all(|w| w[0].sequence < w[1].sequence)
    );
    // The first frame after the reconnection gets no prior.
    let after = processor.seen.iter().find(|s| s.sequence >= 10).unwrap();
    assert_eq!(after.prior_sequence, None);
}

#[test]
fn panicking_driver_is_restarted_instead_of_crashing_the_loop() {
    let replay = synthetic_replay(TINY, 5, Some(1000.0), true);
    let mut source = PanickingSource::new(replay, 3);
    let mut processor = SleepingProcessor::new(Duration::ZERO, 64);
    let mut sink = MemorySink::with_capacity(64);
    let stop = AtomicBool::new(false);
    let report = run_loop(
        &config(10_000),
        &mut source,
        &mut processor,
        &mut sink,
        &stop,
        Some(10),
    )
    .unwrap();
    assert_eq!(sink.records().len(), 10);
    assert_eq!(report.source_errors, 1);
    assert_eq!(report.source_restarts, 1);
}

#[derive(Clone, Default)]
struct SharedBuffer(Arc<Mutex<Vec<u8>>>);

impl Write for SharedBuffer {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

#[test]
fn stop_flag_finishes_the_frame_flushes_the_sink_and_returns() {
    let stop = Arc::new(AtomicBool::new(false));
    let mut source = synthetic_replay(TINY, 5, Some(1000.0), true);
    let mut processor = SleepingProcessor::new(Duration::ZERO, 64);
    processor.stop_after = Some((7, Arc::clone(&stop)));
    let buffer = SharedBuffer::default();
    let mut sink = WriterSink::spawn("test".to_owned(), buffer.clone()).unwrap();
    let report = run_loop(
        &config(10_000),
        &mut source,
        &mut processor,
        &mut sink,
        &stop,
        None,
    )
    .unwrap();

    assert_eq!(report.end, LoopEnd::Stopped);
    let streamed = report.frames_processed + report.frames_skipped;
    assert_eq!(
        streamed, 7,
        "the frame in progress is finished, no new one is started"
    );
    // Flushed before run_loop returned: every streamed line is in the output already.
    let text = String::from_utf8(buffer.0.lock().unwrap().clone()).unwrap();
    assert_eq!(text.lines().count() as u64, streamed);
    assert_eq!(sink.stats().sent, streamed);
}

#[test]
fn zero_frame_limit_returns_at_once() {
    let mut source = synthetic_replay(TINY, 5, Some(1000.0), true);
    let mut processor = SleepingProcessor::new(Duration::ZERO, 1);
    let mut sink = MemorySink::with_capacity(1);
    let stop = AtomicBool::new(false);
    let report = run_loop(
        &config(50),
        &mut source,
        &mut processor,
        &mut sink,
        &stop,
        Some(0),
    )
    .unwrap();
    assert_eq!(report.end, LoopEnd::FrameLimit);
    assert!(sink.records().is_empty());
}

#[test]
fn source_with_an_empty_frame_size_is_refused() {
    struct EmptySource;
    impl hfloc_camera::FrameSource for EmptySource {
        fn format(&self) -> FrameFormat {
            FrameFormat {
                width: 0,
                height: 480,
            }
        }
        fn next_frame(
            &mut self,
            _: &mut hfloc_camera::GrayFrame,
        ) -> Result<(), hfloc_camera::SourceError> {
            Err(hfloc_camera::SourceError::EndOfStream)
        }
        fn restart(&mut self) -> Result<(), hfloc_camera::SourceError> {
            Ok(())
        }
    }
    let mut processor = SleepingProcessor::new(Duration::ZERO, 1);
    let mut sink = MemorySink::with_capacity(1);
    let stop = AtomicBool::new(false);
    let error = run_loop(
        &config(50),
        &mut EmptySource,
        &mut processor,
        &mut sink,
        &stop,
        None,
    )
    .unwrap_err();
    assert!(
        matches!(
            error,
            LoopError::EmptyFormat {
                width: 0,
                height: 480
            }
        ),
        "{error}"
    );
}

#[test]
fn boxed_trait_objects_drive_the_loop() {
    let mut source: Box<dyn hfloc_camera::FrameSource> =
        Box::new(synthetic_replay(TINY, 3, Some(1000.0), false));
    let mut processor: Box<dyn hfloc_camera::FrameProcessor> =
        Box::new(SleepingProcessor::new(Duration::ZERO, 8));
    let mut sink: Box<dyn PoseSink> = Box::new(MemorySink::with_capacity(8));
    let stop = AtomicBool::new(false);
    let report = run_loop(
        &config(10_000),
        &mut source,
        &mut processor,
        &mut sink,
        &stop,
        None,
    )
    .unwrap();
    assert_eq!(report.frames_captured, 3);
    assert_eq!(
        sink.stats().sent,
        report.frames_processed + report.frames_skipped
    );
}
