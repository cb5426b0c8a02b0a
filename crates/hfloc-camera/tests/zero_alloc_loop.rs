//! The steady-state loop allocates nothing, on any thread: capture (replay), hand-over,
//! processing, statistics logging, the JSON sinks and the sink writer thread. A counting
//! global allocator counts every allocation in the process between two frames well after
//! warm-up. This file holds one test so no other test allocates meanwhile.
#![allow(clippy::unwrap_used)]

mod common;

use std::fmt::Write as _;
use std::net::UdpSocket;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use hfloc_camera::sink::{UdpSink, WriterSink};
use hfloc_camera::{
    Backoff, FrameContext, FrameOutcome, FrameProcessor, GrayFrame, LoopConfig, PoseRecord,
    PoseSink, ReplayOptions, ReplaySize, ReplaySource, SinkOutcome, SinkStats, run_loop,
};
use hfloc_testkit::{CountingAllocator, process_allocations};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

/// A logger that formats each record into a stack buffer, so the loop's statistics line is
/// formatted for real without the logger itself allocating (env_logger would).
struct StackLogger {
    lines: AtomicU64,
}

impl log::Log for StackLogger {
    fn enabled(&self, metadata: &log::Metadata<'_>) -> bool {
        metadata.level() <= log::Level::Info
    }

    fn log(&self, record: &log::Record<'_>) {
        let mut line = heapless::String::<512>::new();
        let _ = write!(line, "{}", record.args());
        if !line.is_empty() {
            self.lines.fetch_add(1, Ordering::Relaxed);
        }
    }

    fn flush(&self) {}
}

static LOGGER: StackLogger = StackLogger {
    lines: AtomicU64::new(0),
};

const WARMUP_FRAMES: u64 = 200;
const MEASURED_FRAMES: u64 = 1500;

/// Reads the allocation counter at two frames, then stops the loop.
struct AllocationWindow<'a> {
    frames: u64,
    at_start: u64,
    at_end: u64,
    logged_at_start: u64,
    logged_at_end: u64,
    stop: &'a AtomicBool,
}

impl FrameProcessor for AllocationWindow<'_> {
    fn process(&mut self, frame: &GrayFrame, context: &FrameContext) -> FrameOutcome {
        self.frames += 1;
        if self.frames == WARMUP_FRAMES {
            self.at_start = process_allocations();
            self.logged_at_start = LOGGER.lines.load(Ordering::SeqCst);
        }
        if self.frames == WARMUP_FRAMES + MEASURED_FRAMES {
            self.at_end = process_allocations();
            self.logged_at_end = LOGGER.lines.load(Ordering::SeqCst);
            self.stop.store(true, Ordering::SeqCst);
        }
        let x = (frame.checksum() % 1000) as f64;
        // Every other frame is slower than the replay (stale frames get evicted), the rest
        // faster (the loop blocks waiting for the camera): both paths run in the window.
        if self.frames.is_multiple_of(2) {
            std::thread::sleep(Duration::from_millis(1));
        }
        FrameOutcome::localized(
            [1.0, 0.0, 0.0, 0.0],
            [x, 1.0, 2.0],
            80,
            1,
            context.prior.is_some(),
        )
    }
}

/// Sends every record to both a stream sink (with its writer thread) and a UDP sink.
struct BothSinks {
    stream: WriterSink,
    udp: UdpSink,
}

impl PoseSink for BothSinks {
    fn send(&mut self, record: &PoseRecord) -> SinkOutcome {
        self.udp.send(record);
        self.stream.send(record)
    }

    fn flush(&mut self) {
        self.stream.flush();
        self.udp.flush();
    }

    fn stats(&self) -> SinkStats {
        self.stream.stats()
    }
}

#[test]
fn steady_state_loop_allocates_nothing_on_any_thread() {
    log::set_logger(&LOGGER).unwrap();
    log::set_max_level(log::LevelFilter::Info);

    // Faster than the loop consumes, so stale frames are evicted (the drop path runs too).
    let options = ReplayOptions {
        rate_hz: Some(10_000.0),
        looping: true,
        size: ReplaySize::Fixed {
            width: 320,
            height: 214,
        },
        ..ReplayOptions::default()
    };
    let mut source = ReplaySource::open(&common::fountain_images(), options).unwrap();
    let receiver = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut sink = BothSinks {
        stream: WriterSink::spawn("null".to_owned(), std::io::sink()).unwrap(),
        udp: UdpSink::connect(receiver.local_addr().unwrap()).unwrap(),
    };
    let stop = AtomicBool::new(false);
    let mut processor = AllocationWindow {
        frames: 0,
        at_start: 0,
        at_end: 0,
        logged_at_start: 0,
        logged_at_end: 0,
        stop: &stop,
    };
    let config = LoopConfig {
        frame_budget: Duration::from_secs(10),
        log_every_frames: 100,
        backoff: Backoff::default(),
    };
    let report = run_loop(&config, &mut source, &mut processor, &mut sink, &stop, None).unwrap();

    let allocations = processor.at_end - processor.at_start;
    let logged = processor.logged_at_end - processor.logged_at_start;
    eprintln!(
        "steady state: {allocations} allocations over {MEASURED_FRAMES} frames ({} captured, {} dropped, {logged} log lines)",
        report.frames_captured, report.frames_dropped
    );
    assert_eq!(report.frames_processed, WARMUP_FRAMES + MEASURED_FRAMES);
    assert!(
        report.frames_dropped > 0,
        "the window should include evictions of stale frames"
    );
    assert!(
        logged >= MEASURED_FRAMES / 100 - 1,
        "the statistics line was logged during the window"
    );
    assert_eq!(allocations, 0, "the steady-state loop allocated");
}
