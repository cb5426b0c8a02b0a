//! Board configuration for `hfloc run`: the `firmware-config/*.toml` schema ([`BoardConfig`])
//! and the run plan built from it ([`RunPlan`]: overrides applied, files checked, intrinsics
//! resolved, source and sink opened).
//!
//! It sits on top of `hfloc-camera`, which knows nothing of TOML: the loop, the sources and
//! the sinks take plain typed parameters, and this crate is the one place that turns a board
//! file into them. It builds without tract, so the schema's tests run in seconds.

pub mod config;
pub mod plan;

pub use config::{
    BoardConfig, CameraConfig, ConfigError, IntrinsicsConfig, MapConfig, ModelConfig, ReplayConfig,
    RuntimeConfig, SinkConfig,
};
pub use plan::{CameraIntrinsics, PlanError, RunOverrides, RunPlan, SourceSpec};
