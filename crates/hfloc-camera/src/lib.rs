//! The device's camera loop: capture → localize → stream the pose, within a fixed per-frame
//! budget, for hours, without allocating in steady state.
//!
//! The pieces are split the embassy way, driver traits apart from their implementations, so
//! the loop never knows which camera, localizer or output it drives:
//!
//! - [`FrameSource`] produces grayscale frames into preallocated [`GrayFrame`]s:
//!   [`ReplaySource`] (an image folder or list file, decoded once at start) and, with the
//!   `v4l2` feature, [`V4l2Source`] (memory-mapped V4L2 streaming, GREY/YUYV/MJPEG).
//! - [`FrameProcessor`] turns a frame into a [`FrameOutcome`]; the real localizer lives in
//!   `hfloc-runtime` and plugs in through this trait. It receives the previous pose as a
//!   [`TemporalPrior`] so it can match against that place first and skip retrieval.
//! - [`PoseSink`] writes one [`PoseRecord`] per frame as a JSON line (stdout, file, UDP) and
//!   drops, never blocks, when the output is slow.
//! - [`run_loop`] ties them together: capture on its own thread, latest-frame hand-over
//!   through capacity-1 channels, deadlines, statistics ([`LoopReport`]).
//!
//! Everything here takes plain typed parameters ([`LoopConfig`], [`ReplayOptions`],
//! `V4l2Options`, [`SinkTarget`]); the board TOML schema and the run plan built from it live
//! on top, in `hfloc-board`.

pub mod convert;
pub mod frame;
pub mod pipeline;
pub mod platform;
pub mod processor;
pub mod sink;
pub mod source;
pub mod stats;
#[cfg(feature = "v4l2")]
pub mod v4l2;

pub use convert::PixelFormat;
pub use frame::{FrameFormat, GrayFrame};
pub use pipeline::{Backoff, LatencySummary, LoopConfig, LoopEnd, LoopError, LoopReport, run_loop};
pub use platform::{install_stop_signals, pin_current_thread};
pub use processor::{
    FrameContext, FrameOutcome, FrameProcessor, PoseRecord, PoseStatus, TemporalPrior,
};
pub use sink::{
    JsonLine, MemorySink, PoseSink, SinkError, SinkOutcome, SinkStats, SinkTarget, UdpSink,
    WriterSink, format_json_line, open_sink,
};
pub use source::{FrameSource, ReplayOptions, ReplaySize, ReplaySource, SourceError};
#[cfg(feature = "v4l2")]
pub use v4l2::{V4l2Options, V4l2Source};
