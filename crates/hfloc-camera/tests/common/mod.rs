//! Test doubles shared by the integration tests. They are real implementations of the loop's
//! traits (they compute, sleep, fail), named for what they do; none is used outside tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use hfloc_camera::{
    FrameContext, FrameFormat, FrameOutcome, FrameProcessor, FrameSource, GrayFrame, ReplayOptions,
    ReplaySource, SourceError,
};

/// The Strecha fountain-P11 images (11 JPEGs, 1024x683), from `../shared/datasets`.
pub fn fountain_images() -> PathBuf {
    let path =
        hfloc_testkit::manifest_dir!().join("../../../shared/datasets/strecha/fountain-P11/images");
    assert!(
        path.is_dir(),
        "dataset missing: {} (shared/ must sit beside the repository)",
        path.display()
    );
    path
}

/// A replay of `count` synthetic frames (each filled with its index) of `format`.
pub fn synthetic_replay(
    format: FrameFormat,
    count: usize,
    rate_hz: Option<f64>,
    looping: bool,
) -> ReplaySource {
    let frames = (0..count)
        .map(|i| vec![i as u8; format.pixel_count()])
        .collect();
    let options = ReplayOptions {
        rate_hz,
        looping,
        ..ReplayOptions::default()
    };
    ReplaySource::from_frames(Path::new("synthetic"), format, frames, options).unwrap()
}

/// What the processor saw of one frame.
#[derive(Debug, Clone, Copy)]
pub struct SeenFrame {
    pub sequence: u64,
    pub checksum: u64,
    pub prior_sequence: Option<u64>,
}

/// Checksums each frame (touching every pixel, like a feature extractor would), then sleeps
/// `delay` to stand in for inference time. Localizes every frame unless told to fail, and
/// reports `used_prior` whenever it was handed one. Records what it saw into a vector
/// preallocated with `capacity`; frames beyond it are still processed, just not recorded.
pub struct SleepingProcessor {
    pub delay: Duration,
    pub fail_every: Option<u64>,
    pub seen: Vec<SeenFrame>,
    /// Raised after `stop_after` frames, to end a run from inside.
    pub stop_after: Option<(u64, Arc<AtomicBool>)>,
    processed: u64,
}

impl SleepingProcessor {
    pub fn new(delay: Duration, capacity: usize) -> Self {
        Self {
            delay,
            fail_every: None,
            seen: Vec::with_capacity(capacity),
            stop_after: None,
            processed: 0,
        }
    }
}

impl FrameProcessor for SleepingProcessor {
    fn process(&mut self, frame: &GrayFrame, context: &FrameContext) -> FrameOutcome {
        let checksum = frame.checksum();
        if !self.delay.is_zero() {
            std::thread::sleep(self.delay);
        }
        if self.seen.len() < self.seen.capacity() {
            self.seen.push(SeenFrame {
                sequence: frame.sequence(),
                checksum,
                prior_sequence: context.prior.map(|p| p.sequence),
            });
        }
        self.processed += 1;
        if let Some((after, stop)) = &self.stop_after
            && self.processed >= *after
        {
            stop.store(true, Ordering::SeqCst);
        }
        if self
            .fail_every
            .is_some_and(|n| self.processed.is_multiple_of(n))
        {
            return FrameOutcome::failed();
        }
        let x = (checksum % 1000) as f64 / 1000.0;
        FrameOutcome::localized(
            [1.0, 0.0, 0.0, 0.0],
            [x, -x, 2.0],
            100,
            0,
            context.prior.is_some(),
        )
    }
}

/// A camera that is unplugged after `fail_after` frames: `next_frame` then reports a
/// disconnection and `restart` fails `failed_restarts` times before the camera is back.
pub struct UnpluggedSource<S> {
    pub inner: S,
    pub fail_after: u64,
    pub failed_restarts: u32,
    delivered: u64,
    unplugged: bool,
    was_unplugged: bool,
    restarts_refused: u32,
    pub restart_calls: u32,
}

impl<S> UnpluggedSource<S> {
    pub fn new(inner: S, fail_after: u64, failed_restarts: u32) -> Self {
        Self {
            inner,
            fail_after,
            failed_restarts,
            delivered: 0,
            unplugged: false,
            was_unplugged: false,
            restarts_refused: 0,
            restart_calls: 0,
        }
    }
}

fn unplugged_error() -> SourceError {
    SourceError::Disconnected {
        device: PathBuf::from("/dev/video-test"),
        source: std::io::Error::from_raw_os_error(19),
    }
}

impl<S: FrameSource> FrameSource for UnpluggedSource<S> {
    fn format(&self) -> FrameFormat {
        self.inner.format()
    }

    fn next_frame(&mut self, into: &mut GrayFrame) -> Result<(), SourceError> {
        if !self.was_unplugged && self.delivered == self.fail_after {
            self.unplugged = true;
            self.was_unplugged = true;
        }
        if self.unplugged {
            return Err(unplugged_error());
        }
        self.delivered += 1;
        self.inner.next_frame(into)
    }

    fn restart(&mut self) -> Result<(), SourceError> {
        self.restart_calls += 1;
        if self.unplugged && self.restarts_refused < self.failed_restarts {
            self.restarts_refused += 1;
            return Err(unplugged_error());
        }
        self.unplugged = false;
        self.inner.restart()
    }
}

/// A camera whose every `period`-th frame comes out of the driver queue already `age` old,
/// as when the reader stalled and the driver kept old buffers.
pub struct BackloggedSource<S> {
    pub inner: S,
    pub period: u64,
    pub age: Duration,
    count: u64,
}

impl<S> BackloggedSource<S> {
    pub fn new(inner: S, period: u64, age: Duration) -> Self {
        Self {
            inner,
            period,
            age,
            count: 0,
        }
    }
}

impl<S: FrameSource> FrameSource for BackloggedSource<S> {
    fn format(&self) -> FrameFormat {
        self.inner.format()
    }

    fn next_frame(&mut self, into: &mut GrayFrame) -> Result<(), SourceError> {
        self.inner.next_frame(into)?;
        self.count += 1;
        if self.count.is_multiple_of(self.period) {
            let captured_at = Instant::now().checked_sub(self.age).unwrap();
            into.set_capture_time(
                into.timestamp_ns()
                    .saturating_sub(self.age.as_nanos() as u64),
                captured_at,
            );
        }
        Ok(())
    }

    fn restart(&mut self) -> Result<(), SourceError> {
        self.inner.restart()
    }
}

/// A camera driver that panics once, after `panic_after` frames.
pub struct PanickingSource<S> {
    pub inner: S,
    pub panic_after: u64,
    delivered: u64,
    panicked: bool,
}

impl<S> PanickingSource<S> {
    pub fn new(inner: S, panic_after: u64) -> Self {
        Self {
            inner,
            panic_after,
            delivered: 0,
            panicked: false,
        }
    }
}

impl<S: FrameSource> FrameSource for PanickingSource<S> {
    fn format(&self) -> FrameFormat {
        self.inner.format()
    }

    #[allow(clippy::panic)] // Panicking is what this test double is for.
    fn next_frame(&mut self, into: &mut GrayFrame) -> Result<(), SourceError> {
        if self.delivered == self.panic_after && !self.panicked {
            self.panicked = true;
            panic!("driver bug");
        }
        self.delivered += 1;
        self.inner.next_frame(into)
    }

    fn restart(&mut self) -> Result<(), SourceError> {
        self.inner.restart()
    }
}
