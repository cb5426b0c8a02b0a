//! The build report: a small TOML file next to the map (`<map>.report.toml`) with what the map
//! format has no field for, chiefly each image's extracted keypoint count (the denominator of
//! the paper's "ratio of matched keypoints"), plus pair, match and timing totals.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::BuildError;

/// One reference image's counts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageReport {
    pub name: String,
    /// Keypoints the network extracted.
    pub keypoints: usize,
    /// Of those, keypoints that observe a 3D point of the map.
    pub observations: usize,
}

/// Wall time of each stage, in seconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct StageSeconds {
    pub extraction: f64,
    pub matching: f64,
    pub tracks: f64,
    pub triangulation: f64,
    pub writing: f64,
    pub total: f64,
}

/// Everything a build reports about itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BuildReport {
    pub tool_version: String,
    pub model: String,
    pub threads: usize,
    /// `epipolar` or `descriptors` ([`crate::verify::PairMatching`]); empty in reports
    /// written before the epipolar search existed (they matched by descriptors).
    #[serde(default)]
    pub pair_matching: String,
    pub pairs: usize,
    pub pairs_by_pose: usize,
    pub pairs_by_retrieval: usize,
    pub putative_matches: usize,
    pub verified_matches: usize,
    pub conflicting_matches: usize,
    pub tracks: usize,
    pub points: usize,
    pub rejected_too_few_views: usize,
    pub rejected_degenerate: usize,
    pub rejected_small_angle: usize,
    pub dropped_behind: usize,
    pub dropped_reprojection: usize,
    pub seconds: StageSeconds,
    pub images: Vec<ImageReport>,
}

/// Where the report of the map at `map` lives.
pub fn report_path(map: &Path) -> PathBuf {
    let mut name = map
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(".report.toml");
    map.with_file_name(name)
}

/// Writes `report` to `path` atomically, so a reader never sees a half-written report.
pub fn write_report(path: &Path, report: &BuildReport) -> Result<(), BuildError> {
    let text = toml::to_string_pretty(report).map_err(|e| BuildError::Report {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    hfloc_map::atomic::write_atomically(path, text.as_bytes())
        .map_err(|e| BuildError::io(&e.path, e.source))
}

/// Reads a report written by [`write_report`].
pub fn read_report(path: &Path) -> Result<BuildReport, BuildError> {
    let text = std::fs::read_to_string(path).map_err(|e| BuildError::io(path, e))?;
    toml::from_str(&text).map_err(|e| BuildError::Report {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}
