//! Geometry and matching kernels of hfloc: camera models, poses, P3P, RANSAC, refinement,
//! triangulation, descriptor matching, retrieval and covisibility clustering.
//!
//! No I/O and no inference here: every function works on caller-provided slices, and every
//! workspace is sized once at construction so the localizer's hot path never allocates.

pub mod camera;
pub mod covis;
pub mod matching;
pub mod p3p;
pub mod pose;
pub mod ransac;
pub mod refine;
pub mod retrieval;
pub mod rng;
#[cfg(target_arch = "aarch64")]
pub mod sdot;
pub mod triangulate;
