//! Matching a pair of references and verifying the matches against their known poses.
//!
//! Descriptors are matched by mutual nearest neighbours with Lowe's ratio test; a match is
//! kept when its Sampson distance to the epipolar geometry of the two known poses, computed on
//! undistorted bearings and converted to pixels with the cameras' focal lengths, is below
//! `max_sampson_px`. Poses are ground truth here, so there is no RANSAC: every match is judged
//! on its own.

use hfloc_core::matching::{MatchError, mutual_nn_ratio};
use hfloc_core::triangulate::{essential_from_poses, sampson_distance_normalized};
use nalgebra::Vector3;

use crate::extract::FeatureSet;
use crate::geometry::View;
use crate::pairs::ImagePair;

/// Matching and verification parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MatchParams {
    /// Lowe ratio on descriptor distances, in `(0, 1]`.
    pub ratio: f32,
    /// Largest Sampson distance of a verified match, in pixels.
    pub max_sampson_px: f64,
}

impl Default for MatchParams {
    fn default() -> Self {
        MatchParams {
            ratio: 0.8,
            max_sampson_px: 3.0,
        }
    }
}

/// A verified match between keypoint `kp_a` of the pair's image `a` and `kp_b` of image `b`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TwoViewMatch {
    pub kp_a: u32,
    pub kp_b: u32,
    /// Sampson distance in pixels.
    pub sampson_px: f64,
}

/// What matching one pair produced.
#[derive(Debug, Clone, PartialEq)]
pub struct PairMatches {
    pub pair: ImagePair,
    /// Mutual nearest neighbours passing the ratio test.
    pub putative: usize,
    pub verified: Vec<TwoViewMatch>,
}

/// Keeps the putative matches `(i, j)` (keypoint `i` of `a`, `j` of `b`) whose Sampson
/// distance under the poses' essential matrix is at most `max_sampson_px`.
pub fn verify_epipolar(
    view_a: &View,
    bearings_a: &[Vector3<f64>],
    view_b: &View,
    bearings_b: &[Vector3<f64>],
    putative: &[(u32, u32)],
    max_sampson_px: f64,
) -> Vec<TwoViewMatch> {
    let essential = essential_from_poses(&view_a.pose, &view_b.pose);
    let focal = 0.5 * (view_a.focal() + view_b.focal());
    putative
        .iter()
        .filter_map(|&(i, j)| {
            let (ray_a, ray_b) = (bearings_a.get(i as usize)?, bearings_b.get(j as usize)?);
            let sampson_px = sampson_distance_normalized(&essential, ray_a, ray_b) * focal;
            (sampson_px <= max_sampson_px).then_some(TwoViewMatch {
                kp_a: i,
                kp_b: j,
                sampson_px,
            })
        })
        .collect()
}

/// Matches and verifies one pair.
pub fn match_pair(
    pair: ImagePair,
    views: &[View],
    features: &FeatureSet,
    bearings: &[Vec<Vector3<f64>>],
    params: &MatchParams,
) -> Result<PairMatches, MatchError> {
    let (a, b) = (pair.a as usize, pair.b as usize);
    let putative = mutual_nn_ratio(
        &features.images[a].descriptors,
        &features.images[b].descriptors,
        features.dim,
        params.ratio,
    )?;
    let verified = verify_epipolar(
        &views[a],
        &bearings[a],
        &views[b],
        &bearings[b],
        &putative,
        params.max_sampson_px,
    );
    Ok(PairMatches {
        pair,
        putative: putative.len(),
        verified,
    })
}
