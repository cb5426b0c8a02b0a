//! hfloc-net: the model runtime.
//!
//! Loads ONNX models that keep to the contract in this crate's README with tract, optimises
//! them once for a fixed input size, and turns an image into keypoints, local descriptors and
//! a global descriptor. Pre- and post-processing (resize, softmax over cells, depth-to-space,
//! NMS, top-k, descriptor sampling) run here in Rust into buffers sized once at start-up.

pub mod arena;
mod contract;
mod error;
mod extractor;
pub mod fused;
mod model;
mod postprocess;
mod preprocess;
mod split;

pub use contract::{KeypointLayout, OutputLayout};
pub use error::NetError;
pub use extractor::{ExtractTimings, FeatureExtractor, Features, ModelSet};
#[cfg(target_arch = "x86_64")]
pub use model::EXCLUDED_TRACT_KERNELS;
pub use model::{Model, ModelConfig, ModelOutputs, NodeProfile, declared_input_size};
pub use postprocess::{
    DEFAULT_EXPOSURE_TARGET, DetectorConfig, KeypointDetector, sample_descriptors,
};
pub use preprocess::{GrayImage, Resampler, load_gray, normalize_exposure};
