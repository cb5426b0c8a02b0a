//! SIGTERM ends the loop cleanly: the frame in progress finishes, the sink is flushed, the
//! loop returns (and `hfloc run` exits 0). Its own test binary, since handlers are process-wide.
#![allow(clippy::unwrap_used)]

mod common;

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use common::synthetic_replay;
use hfloc_camera::pipeline::LoopEnd;
use hfloc_camera::platform::install_stop_signals;
use hfloc_camera::sink::MemorySink;
use hfloc_camera::{
    FrameContext, FrameFormat, FrameOutcome, FrameProcessor, GrayFrame, LoopConfig, run_loop,
};

/// Sends SIGTERM to its own process at the fifth frame, mid-processing.
struct TerminatingProcessor {
    frames: u64,
}

impl FrameProcessor for TerminatingProcessor {
    fn process(&mut self, frame: &GrayFrame, _: &FrameContext) -> FrameOutcome {
        self.frames += 1;
        if self.frames == 5 {
            signal_hook::low_level::raise(signal_hook::consts::SIGTERM).unwrap();
        }
        let x = frame.checksum() as f64;
        FrameOutcome::localized([1.0, 0.0, 0.0, 0.0], [x, 0.0, 0.0], 50, 0, false)
    }
}

#[test]
fn sigterm_finishes_the_frame_and_returns_normally() {
    let stop = Arc::new(AtomicBool::new(false));
    install_stop_signals(&stop).unwrap();
    let mut source = synthetic_replay(
        FrameFormat {
            width: 16,
            height: 16,
        },
        4,
        Some(1000.0),
        true,
    );
    let mut processor = TerminatingProcessor { frames: 0 };
    let mut sink = MemorySink::with_capacity(64);
    let config = LoopConfig {
        frame_budget: Duration::from_secs(10),
        ..LoopConfig::default()
    };
    let report = run_loop(&config, &mut source, &mut processor, &mut sink, &stop, None).unwrap();
    assert_eq!(report.end, LoopEnd::Stopped);
    assert_eq!(
        report.frames_processed, 5,
        "the signalled frame completes, no further frame starts"
    );
    assert_eq!(sink.records().len(), 5);
}
