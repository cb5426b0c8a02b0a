//! Matching a pair of references whose poses are known.
//!
//! The poses are ground truth, so the epipolar geometry of every pair is known before any
//! descriptor is compared. The default search ([`PairMatching::Epipolar`]) uses it: each
//! keypoint is compared only with the keypoints of the other image within `max_sampson_px`
//! of its epipolar line, and Lowe's ratio test and the mutual check run among those
//! candidates. A repeated pattern elsewhere in the image then no longer hides the true match
//! from the ratio test, which is what leaves wide baselines and repetitive objects with few
//! points when the whole image is searched. [`PairMatching::Descriptors`] is the search
//! without geometry: mutual nearest neighbours over every keypoint with the ratio test, then
//! the same Sampson check on each match.
//!
//! Sampson distances are computed on undistorted bearings and converted to pixels with the
//! cameras' mean focal length. There is no RANSAC: every match is judged on its own.

use hfloc_core::matching::{MatchError, mutual_nn_ratio};
use hfloc_core::triangulate::{essential_from_poses, sampson_distance_normalized};
use nalgebra::{Matrix3, Vector3};

use crate::extract::FeatureSet;
use crate::geometry::View;
use crate::pairs::ImagePair;

/// How a pair's keypoints are searched for matches (`--pair-matching`).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum PairMatching {
    /// Compare each keypoint with those near its epipolar line in the other image.
    Epipolar,
    /// Compare every keypoint with every other, then check the epipolar geometry.
    Descriptors,
}

impl PairMatching {
    /// As the command line, the run manifest and the build report spell it.
    pub fn name(self) -> &'static str {
        match self {
            PairMatching::Epipolar => "epipolar",
            PairMatching::Descriptors => "descriptors",
        }
    }
}

/// Matching and verification parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MatchParams {
    /// Which keypoints are compared.
    pub search: PairMatching,
    /// Lowe ratio on descriptor distances, in `(0, 1]`.
    pub ratio: f32,
    /// Largest Sampson distance of a verified match, in pixels.
    pub max_sampson_px: f64,
    /// Largest descriptor distance of an epipolar match. A keypoint with a single candidate
    /// on its line has no ratio test to pass, so this bound is what rejects a match that only
    /// happens to lie on the line. Unused by [`PairMatching::Descriptors`].
    pub max_distance: f32,
}

impl Default for MatchParams {
    fn default() -> Self {
        MatchParams {
            search: PairMatching::Epipolar,
            ratio: 0.8,
            max_sampson_px: 3.0,
            // The device's matching by projection uses the same bound for the same job.
            max_distance: 0.8,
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
    /// Mutual nearest neighbours passing the ratio test, before the Sampson check (the
    /// epipolar search has none after it: there this is the verified count).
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
    let (descriptors_a, descriptors_b) = (
        features.images[a].descriptors.as_slice(),
        features.images[b].descriptors.as_slice(),
    );
    match params.search {
        PairMatching::Epipolar => {
            let verified = match_epipolar(
                [&views[a], &views[b]],
                [&bearings[a], &bearings[b]],
                [descriptors_a, descriptors_b],
                features.dim,
                params,
            )?;
            Ok(PairMatches {
                pair,
                putative: verified.len(),
                verified,
            })
        }
        PairMatching::Descriptors => {
            let putative =
                mutual_nn_ratio(descriptors_a, descriptors_b, features.dim, params.ratio)?;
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
    }
}

/// A keypoint's two nearest candidates: squared descriptor distance and row.
#[derive(Debug, Clone, Copy)]
struct NearestTwo {
    best: (f32, u32),
    second: f32,
}

impl NearestTwo {
    const NONE: NearestTwo = NearestTwo {
        best: (f32::INFINITY, u32::MAX),
        second: f32::INFINITY,
    };

    fn offer(&mut self, distance: f32, row: u32) {
        if distance < self.best.0 {
            self.second = self.best.0;
            self.best = (distance, row);
        } else if distance < self.second {
            self.second = distance;
        }
    }
}

/// A keypoint's ray on the plane `z = 1` and the two terms of its Sampson denominator: its
/// epipolar line in the other image (`E x` or `Eᵀ x`, of which only the first two components
/// enter the distance).
struct EpipolarRay {
    point: Vector3<f64>,
    line: Vector3<f64>,
}

fn epipolar_rays(bearings: &[Vector3<f64>], e: &Matrix3<f64>) -> Vec<Option<EpipolarRay>> {
    bearings
        .iter()
        .map(|ray| {
            (ray.z > 0.0).then(|| {
                let point = ray / ray.z;
                EpipolarRay {
                    point,
                    line: e * point,
                }
            })
        })
        .collect()
}

/// Squared Euclidean distance, in eight independent sums so the compiler can vectorise it.
fn squared_distance(a: &[f32], b: &[f32]) -> f32 {
    let mut sums = [0.0f32; 8];
    let (a_chunks, b_chunks) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = a_chunks
        .remainder()
        .iter()
        .zip(b_chunks.remainder())
        .map(|(x, y)| (x - y) * (x - y))
        .sum();
    for (ca, cb) in a_chunks.zip(b_chunks) {
        for ((s, x), y) in sums.iter_mut().zip(ca).zip(cb) {
            *s += (x - y) * (x - y);
        }
    }
    sums.iter().sum::<f32>() + tail
}

/// The epipolar search of [`PairMatching::Epipolar`]: every keypoint pair within
/// `max_sampson_px` is a candidate, each side keeps its two nearest candidates, and a match
/// is kept when it is mutual, passes the ratio test against the second candidate (a lone
/// candidate passes) and is within `max_distance`. Cost: one Sampson test per keypoint pair
/// and one descriptor distance per candidate, a few percent of the exhaustive search's
/// descriptor work. Keypoints are the rows both `bearings` and `descriptors` hold.
pub fn match_epipolar(
    views: [&View; 2],
    bearings: [&[Vector3<f64>]; 2],
    descriptors: [&[f32]; 2],
    dim: usize,
    params: &MatchParams,
) -> Result<Vec<TwoViewMatch>, MatchError> {
    if dim == 0 {
        return Err(MatchError::ZeroDimension);
    }
    for (what, d) in ["first image descriptors", "second image descriptors"]
        .into_iter()
        .zip(descriptors)
    {
        if d.len() % dim != 0 {
            return Err(MatchError::RaggedDescriptors {
                what,
                len: d.len(),
                dim,
            });
        }
    }
    let essential = essential_from_poses(&views[0].pose, &views[1].pose);
    let focal = 0.5 * (views[0].focal() + views[1].focal());
    let rays_a = epipolar_rays(bearings[0], &essential);
    let rays_b = epipolar_rays(bearings[1], &essential.transpose());
    let max_sampson = params.max_sampson_px / focal;
    let max_sampson_squared = max_sampson * max_sampson;
    let mut nearest_a = vec![NearestTwo::NONE; rays_a.len()];
    let mut nearest_b = vec![NearestTwo::NONE; rays_b.len()];
    for (i, (ray_a, row_a)) in rays_a
        .iter()
        .zip(descriptors[0].chunks_exact(dim))
        .enumerate()
    {
        let Some(ray_a) = ray_a else { continue };
        let line_norm = ray_a.line.x * ray_a.line.x + ray_a.line.y * ray_a.line.y;
        for (j, (ray_b, row_b)) in rays_b
            .iter()
            .zip(descriptors[1].chunks_exact(dim))
            .enumerate()
        {
            let Some(ray_b) = ray_b else { continue };
            // Sampson: (x_bᵀ E x_a)² / (|(E x_a)₁₂|² + |(Eᵀ x_b)₁₂|²), compared squared.
            let residual = ray_b.point.dot(&ray_a.line);
            let norm = line_norm + ray_b.line.x * ray_b.line.x + ray_b.line.y * ray_b.line.y;
            if residual * residual > max_sampson_squared * norm {
                continue;
            }
            let distance = squared_distance(row_a, row_b);
            // Fits: `j` and `i` index keypoint lists whose counts the map stores as u32.
            nearest_a[i].offer(distance, j as u32);
            nearest_b[j].offer(distance, i as u32);
        }
    }
    let ratio_squared = params.ratio * params.ratio;
    let max_distance_squared = params.max_distance * params.max_distance;
    let mut matches = Vec::new();
    for (i, found) in nearest_a.iter().enumerate() {
        let (distance, j) = found.best;
        let Some(back) = nearest_b.get(j as usize) else {
            continue;
        };
        let mutual = back.best.1 as usize == i;
        let distinct = found.second.is_infinite() || distance < ratio_squared * found.second;
        if mutual && distinct && distance <= max_distance_squared {
            let sampson_px =
                sampson_distance_normalized(&essential, &bearings[0][i], &bearings[1][j as usize])
                    * focal;
            matches.push(TwoViewMatch {
                kp_a: i as u32,
                kp_b: j,
                sampson_px,
            });
        }
    }
    Ok(matches)
}
