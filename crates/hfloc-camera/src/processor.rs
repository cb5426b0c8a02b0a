//! What the loop asks of a localizer, and the per-frame record it streams.

use std::time::{Duration, Instant};

use crate::frame::GrayFrame;

/// How a frame ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoseStatus {
    /// A pose passed verification (RANSAC inliers above the localizer's threshold).
    Localized,
    /// Retrieval found places but no place gave a valid pose.
    CoarseOnly,
    /// Nothing usable: no retrieval result, or the localizer gave up.
    Failed,
    /// The frame could not start before its deadline and was not processed.
    Skipped,
}

impl PoseStatus {
    /// The word written to the sinks.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Localized => "localized",
            Self::CoarseOnly => "coarse_only",
            Self::Failed => "failed",
            Self::Skipped => "skipped",
        }
    }
}

/// The last pose the loop streamed, handed to the next frame so the localizer can match
/// against that place first and skip retrieval (the temporal prior). The loop forgets it
/// after a source restart, since a reconnected camera may point anywhere.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TemporalPrior {
    /// Place (covisibility cluster) index the previous pose was found in.
    pub place: u32,
    /// World-to-camera rotation `[w, x, y, z]`, COLMAP convention.
    pub qvec: [f64; 4],
    /// World-to-camera translation.
    pub tvec: [f64; 3],
    /// Loop sequence number of that frame; `frame.sequence() - sequence` frames have passed
    /// (skipped and dropped ones included), so the localizer can judge how stale it is.
    pub sequence: u64,
    /// Time between that frame's capture and this one's.
    pub age: Duration,
}

/// Everything the loop knows about a frame beyond its pixels.
#[derive(Debug, Clone, Copy)]
pub struct FrameContext {
    /// When the frame's budget runs out; a localizer may stop trying further places after it.
    pub deadline: Instant,
    pub prior: Option<TemporalPrior>,
}

/// A localizer's answer for one frame; the loop adds sequence, timestamp and latency to make
/// the [`PoseRecord`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameOutcome {
    pub status: PoseStatus,
    /// World-to-camera rotation `[w, x, y, z]`; meaningful when `status` is `Localized`.
    pub qvec: [f64; 4],
    /// World-to-camera translation; meaningful when `status` is `Localized`.
    pub tvec: [f64; 3],
    pub inliers: u32,
    /// Place the pose was found in (or the best place tried).
    pub place: u32,
    /// True when the temporal prior gave the pose and retrieval was skipped.
    pub used_prior: bool,
}

impl FrameOutcome {
    /// An outcome with no pose.
    pub fn failed() -> Self {
        Self {
            status: PoseStatus::Failed,
            qvec: [1.0, 0.0, 0.0, 0.0],
            tvec: [0.0; 3],
            inliers: 0,
            place: u32::MAX,
            used_prior: false,
        }
    }

    /// A verified pose.
    pub fn localized(
        qvec: [f64; 4],
        tvec: [f64; 3],
        inliers: u32,
        place: u32,
        used_prior: bool,
    ) -> Self {
        Self {
            status: PoseStatus::Localized,
            qvec,
            tvec,
            inliers,
            place,
            used_prior,
        }
    }
}

/// Turns frames into poses. Implementations keep whatever state they like between frames
/// (the temporal prior, workspaces sized at construction) and must not allocate per frame;
/// the loop calls `process` on one thread only.
pub trait FrameProcessor {
    fn process(&mut self, frame: &GrayFrame, context: &FrameContext) -> FrameOutcome;
}

impl<P: FrameProcessor + ?Sized> FrameProcessor for &mut P {
    fn process(&mut self, frame: &GrayFrame, context: &FrameContext) -> FrameOutcome {
        (**self).process(frame, context)
    }
}

impl<P: FrameProcessor + ?Sized> FrameProcessor for Box<P> {
    fn process(&mut self, frame: &GrayFrame, context: &FrameContext) -> FrameOutcome {
        (**self).process(frame, context)
    }
}

/// One line of output per frame. Plain data, so sinks format it without allocating.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseRecord {
    /// Loop sequence number ([`GrayFrame::sequence`]).
    pub sequence: u64,
    /// Capture time, `CLOCK_MONOTONIC` nanoseconds ([`GrayFrame::timestamp_ns`]).
    pub timestamp_ns: u64,
    pub status: PoseStatus,
    /// World-to-camera rotation `[w, x, y, z]`; written only when `status` is `Localized`.
    pub qvec: [f64; 4],
    /// World-to-camera translation; written only when `status` is `Localized`.
    pub tvec: [f64; 3],
    pub inliers: u32,
    /// Place index, `u32::MAX` when none.
    pub place: u32,
    pub used_prior: bool,
    /// Capture to pose (or to the skip decision), microseconds.
    pub latency_us: u32,
}

impl PoseRecord {
    pub(crate) fn new(frame: &GrayFrame, outcome: &FrameOutcome, latency: Duration) -> Self {
        Self {
            sequence: frame.sequence(),
            timestamp_ns: frame.timestamp_ns(),
            status: outcome.status,
            qvec: outcome.qvec,
            tvec: outcome.tvec,
            inliers: outcome.inliers,
            place: outcome.place,
            used_prior: outcome.used_prior,
            latency_us: u32::try_from(latency.as_micros()).unwrap_or(u32::MAX),
        }
    }
}
