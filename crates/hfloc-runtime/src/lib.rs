//! hfloc-runtime: the on-device localizer.
//!
//! Turns one grayscale frame into a 6-DoF pose against a memory-mapped map, coarse to fine
//! (retrieval → covisibility places → landmark-aware matching → P3P-RANSAC), allocation-free
//! per frame once built. The camera loop in `hfloc-camera` drives it through
//! [`processor::LocalizingProcessor`].

pub mod localizer;
pub mod processor;
pub mod settings;
