//! Soak: 6,000 frames of the fountain-P11 sequence through the whole loop, sampling the
//! process's resident memory (VmRSS) every 250 frames. Memory must stay flat after warm-up.
#![allow(clippy::unwrap_used)]

mod common;

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use hfloc_camera::sink::WriterSink;
use hfloc_camera::{
    FrameContext, FrameOutcome, FrameProcessor, GrayFrame, LoopConfig, ReplayOptions, ReplaySize,
    ReplaySource, run_loop,
};

const FRAMES: u64 = 6000;
const SAMPLE_EVERY: u64 = 250;
const WARMUP_SAMPLES: usize = 2;
/// Allowed growth from the first post-warm-up sample to the last.
const RSS_MARGIN_KIB: u64 = 512;

fn resident_kib() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = status.lines().find(|l| l.starts_with("VmRSS:")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

/// Checksums each frame and samples RSS every `SAMPLE_EVERY` frames into a preallocated list.
struct RssSampler<'a> {
    frames: u64,
    samples: Vec<u64>,
    stop: &'a AtomicBool,
}

impl FrameProcessor for RssSampler<'_> {
    fn process(&mut self, frame: &GrayFrame, _: &FrameContext) -> FrameOutcome {
        self.frames += 1;
        if self.frames.is_multiple_of(SAMPLE_EVERY) && self.samples.len() < self.samples.capacity()
        {
            self.samples.push(resident_kib());
        }
        if self.frames == FRAMES {
            self.stop.store(true, Ordering::SeqCst);
        }
        let x = (frame.checksum() % 997) as f64;
        FrameOutcome::localized([1.0, 0.0, 0.0, 0.0], [x, 0.0, 1.0], 120, 0, false)
    }
}

#[test]
fn soak_replays_6000_frames_with_flat_memory() {
    let options = ReplayOptions {
        // Far above any camera, so the soak is quick, yet paced like one.
        rate_hz: Some(2000.0),
        looping: true,
        size: ReplaySize::Fixed {
            width: 256,
            height: 171,
        },
        ..ReplayOptions::default()
    };
    let mut source = ReplaySource::open(&common::fountain_images(), options).unwrap();
    let mut sink = WriterSink::spawn("null".to_owned(), std::io::sink()).unwrap();
    let stop = AtomicBool::new(false);
    let mut processor = RssSampler {
        frames: 0,
        samples: Vec::with_capacity((FRAMES / SAMPLE_EVERY) as usize),
        stop: &stop,
    };
    let config = LoopConfig {
        frame_budget: Duration::from_secs(10),
        log_every_frames: 1000,
        ..LoopConfig::default()
    };
    let report = run_loop(&config, &mut source, &mut processor, &mut sink, &stop, None).unwrap();

    let samples = &processor.samples;
    eprintln!(
        "soak: {} frames processed ({} captured, {} dropped) in {:.2?}, {:.0} Hz; VmRSS KiB every {SAMPLE_EVERY} frames: {samples:?}",
        report.frames_processed,
        report.frames_captured,
        report.frames_dropped,
        report.elapsed,
        report.achieved_rate_hz
    );
    assert_eq!(report.frames_processed, FRAMES);
    assert_eq!(report.sink.sent, FRAMES);
    let baseline = samples[WARMUP_SAMPLES];
    let last = *samples.last().unwrap();
    let peak = *samples[WARMUP_SAMPLES..].iter().max().unwrap();
    assert!(
        last <= baseline + RSS_MARGIN_KIB,
        "RSS grew from {baseline} KiB to {last} KiB"
    );
    assert!(
        peak <= baseline + RSS_MARGIN_KIB,
        "RSS peaked at {peak} KiB (baseline {baseline} KiB)"
    );
}
