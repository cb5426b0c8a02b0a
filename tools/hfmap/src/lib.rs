//! hfmap: the host-side map compiler of hfloc.
//!
//! A map is built from reference images with known poses (a COLMAP model), in stages that are
//! each usable on their own (the tests drive the geometric ones on synthetic data):
//!
//! 1. [`input`]: COLMAP models, image folders and reference lists, one or several scenes;
//! 2. [`extract`]: features of every reference with the device's runtime and model, one
//!    extractor per worker thread;
//! 3. [`pairs`]: pairs covisible by pose (frustum overlap) and by global retrieval;
//! 4. [`verify`]: ratio-test matching among the keypoints near each other's epipolar line
//!    under the known poses (or over all keypoints, then the Sampson check);
//! 5. [`tracks`]: consistent tracks by best-first union-find;
//! 6. [`triangulation`]: DLT + Gauss-Newton with the known poses, outlier and angle checks;
//! 7. [`assemble`]: PCA of the global descriptors and the map contents, written by
//!    [`hfloc_map::write_map`];
//!
//! [`pipeline::build_map`] runs them all in one process, through the stage functions of
//! [`stages`]; [`run`] runs the same functions as separate processes (shards of a Slurm array
//! job) with [`shard`] files between them, giving the same map. [`info::render_info`] prints a
//! map's statistics.

pub mod assemble;
pub mod error;
pub mod eval;
pub mod extract;
pub mod geometry;
pub mod info;
pub mod input;
pub mod pairs;
pub mod pipeline;
pub mod report;
pub mod run;
pub mod shard;
pub mod stages;
pub mod tracks;
pub mod triangulation;
pub mod verify;

pub use error::BuildError;
pub use extract::{FeatureSet, ImageFeatures};
pub use geometry::View;
pub use pipeline::{BuildConfig, build_map};
