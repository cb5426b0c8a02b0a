//! P3P-RANSAC for absolute pose, as in HF-Net: Lambda Twist minimal solutions, inliers by
//! reprojection error in pixels, adaptive iteration count, local optimisation of every new
//! best model, and a final Levenberg-Marquardt refinement on the inliers.
//!
//! Hypotheses are verified with Wald's sequential probability ratio test (Chum & Matas,
//! "Optimal Randomized RANSAC", PAMI 2008): a wrong pose is usually rejected after a few
//! dozen correspondences instead of all of them, which is what makes low inlier ratios
//! affordable on the device. Only hypotheses that pass are scored completely, so the
//! returned pose and inlier set are exact, never estimates from a partial scan.
//!
//! [`PnpRansac`] is a reusable workspace: [`PnpRansac::new`] sizes every buffer for
//! `capacity` correspondences and [`PnpRansac::estimate`] never allocates. Correspondences
//! beyond the capacity are ignored (the first `capacity` are used) and the estimate says
//! so. Runs are deterministic: the generator is reseeded from the config on every call.

use heapless::Vec as HVec;
use nalgebra::{Point2, Vector3};
use thiserror::Error;

use crate::camera::Camera;
use crate::p3p::lambda_twist;
use crate::pose::Pose;
use crate::refine::{
    Correspondences, RefineConfig, RefineLoss, RefineReport, refine_correspondences,
};
use crate::rng::Rng;

/// Correspondences a P3P hypothesis needs.
const SAMPLE_SIZE: usize = 3;
/// Local-optimisation rounds (refine on inliers, rescore) per new best model.
const LOCAL_OPTIMIZATION_ROUNDS: usize = 3;
/// LM steps per local-optimisation round: a few are enough to re-centre the model.
const LOCAL_OPTIMIZATION_LM_ITERATIONS: u32 = 5;
/// Inliers below which local optimisation is not worth running.
const LOCAL_OPTIMIZATION_MIN_INLIERS: usize = 6;
/// Cost of generating one model (sampling + Lambda Twist, per returned solution) in units
/// of verifying one correspondence; measured at about 40 on x86-64 (1.6 µs per P3P call,
/// about 2 solutions, 20 ns per projection). Sets the SPRT decision threshold.
const SPRT_MODEL_COST: f64 = 40.0;
/// Prior probability that a correspondence agrees with a wrong model, and the weight (in
/// correspondences) of that prior in the running estimate.
const SPRT_INITIAL_DELTA: f64 = 0.01;
const SPRT_DELTA_PRIOR_WEIGHT: f64 = 200.0;
const SPRT_MIN_DELTA: f64 = 1e-3;

/// RANSAC settings; [`Default`] gives the HF-Net paper's values (12 px, 12 inliers).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PnpRansacConfig {
    /// Maximum reprojection error (pixels) of an inlier.
    pub reprojection_threshold_px: f64,
    /// Fewest inliers for a pose to be accepted.
    pub min_inliers: usize,
    /// Probability of drawing at least one all-inlier sample, drives the adaptive stop.
    pub confidence: f64,
    pub max_iterations: u32,
    pub min_iterations: u32,
    /// Run the final LM refinement ([`Self::refinement`]) on the inliers.
    pub refine: bool,
    /// Re-fit every new best model on its inliers (LO-RANSAC), which raises the inlier
    /// count early and so shortens the adaptive run.
    pub local_optimization: bool,
    /// Reject hypotheses early with the SPRT (see module docs). Off: every hypothesis is
    /// scored on all correspondences (slower, same answer in distribution).
    pub early_rejection: bool,
    pub seed: u64,
    /// Settings of the final refinement.
    pub refinement: RefineConfig,
}

impl Default for PnpRansacConfig {
    fn default() -> Self {
        Self {
            reprojection_threshold_px: 12.0,
            min_inliers: 12,
            confidence: 0.9999,
            max_iterations: 10_000,
            min_iterations: 50,
            refine: true,
            local_optimization: true,
            early_rejection: true,
            seed: 0x4846_4c6f_6321_0001,
            refinement: RefineConfig::default(),
        }
    }
}

/// Why no pose was estimated, or why the workspace could not be built.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum PnpError {
    #[error("PnP RANSAC config: {field} {reason}")]
    InvalidConfig {
        field: &'static str,
        reason: &'static str,
    },
    #[error(
        "PnP RANSAC: {keypoints} keypoints but {points} 3D points; they must pair up one to one"
    )]
    LengthMismatch { keypoints: usize, points: usize },
    #[error("PnP RANSAC: {usable} usable (finite) correspondences, need at least {required}")]
    TooFewCorrespondences { usable: usize, required: usize },
    #[error(
        "PnP RANSAC: best pose has {best} inliers after {iterations} iterations, need {required}"
    )]
    NotEnoughInliers {
        best: usize,
        required: usize,
        iterations: u32,
    },
}

/// A successful estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PnpEstimate {
    /// World-to-camera pose.
    pub pose: Pose,
    /// Inliers of `pose` at the reprojection threshold ([`PnpRansac::inliers`] lists them).
    pub num_inliers: usize,
    /// Correspondences considered (at most the capacity).
    pub num_correspondences: usize,
    /// Hypothesis iterations run (minimal samples drawn).
    pub iterations: u32,
    /// More correspondences were given than the capacity; the excess was ignored.
    pub truncated: bool,
    /// RMS reprojection error (px) of the inliers under `pose`.
    pub inlier_rmse_px: f64,
    /// The final refinement's report, when it ran and was kept.
    pub refinement: Option<RefineReport>,
}

/// Inlier count, then sum of truncated squared errors (MSAC) to break ties.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Score {
    inliers: usize,
    truncated_cost: f64,
    inlier_squared_error: f64,
}

impl Score {
    const WORST: Score = Score {
        inliers: 0,
        truncated_cost: f64::INFINITY,
        inlier_squared_error: 0.0,
    };

    fn beats(&self, other: &Score) -> bool {
        self.inliers > other.inliers
            || (self.inliers == other.inliers && self.truncated_cost < other.truncated_cost)
    }
}

/// Outcome of verifying one hypothesis.
#[derive(Debug, Clone, Copy)]
enum Verdict {
    /// Scored on every correspondence.
    Complete(Score),
    /// Cannot beat the best on inlier count.
    Hopeless,
    /// Rejected by the SPRT after `tested` correspondences of which `inliers` agreed.
    Rejected { tested: usize, inliers: usize },
}

/// One SPRT configuration for a given pair of agreement probabilities: `ε` for the
/// correct model (taken from the best model so far) and `δ` for a wrong one (estimated
/// from rejected models).
#[derive(Debug, Clone, Copy)]
struct Sprt {
    /// Log-likelihood-ratio increments for an agreeing / disagreeing correspondence.
    log_inlier: f64,
    log_outlier: f64,
    /// `ln A`: reject once the accumulated log ratio exceeds it.
    log_threshold: f64,
    /// Probability that a correct model survives the test, `1 - 1/A`.
    pass_probability: f64,
    delta: f64,
}

impl Sprt {
    /// `None` when the two hypotheses are too close for the test to pay off.
    fn new(epsilon: f64, delta: f64) -> Option<Sprt> {
        if epsilon <= 1.5 * delta || epsilon >= 1.0 || delta <= 0.0 {
            return None;
        }
        let log_inlier = (delta / epsilon).ln();
        let log_outlier = ((1.0 - delta) / (1.0 - epsilon)).ln();
        // Expected log-ratio increment under a wrong model (a KL divergence, > 0).
        let divergence = (1.0 - delta) * log_outlier + delta * log_inlier;
        if divergence.is_nan() || divergence <= 0.0 {
            return None;
        }
        // Optimal threshold: fixed point of A = t_M / C + 1 + ln A (Chum & Matas, eq. 11).
        let mut a = SPRT_MODEL_COST / divergence + 1.0;
        for _ in 0..8 {
            a = SPRT_MODEL_COST / divergence + 1.0 + a.ln();
        }
        Some(Sprt {
            log_inlier,
            log_outlier,
            log_threshold: a.ln(),
            pass_probability: 1.0 - 1.0 / a,
            delta,
        })
    }
}

/// Reusable P3P-RANSAC workspace.
#[derive(Debug)]
pub struct PnpRansac {
    config: PnpRansacConfig,
    capacity: usize,
    /// Per correspondence: unit bearing, pixel and world point (f64 copies of the input).
    bearings: Vec<Vector3<f64>>,
    pixels: Vec<Point2<f64>>,
    points: Vec<Vector3<f64>>,
    /// Indices of finite correspondences, the population minimal samples are drawn from.
    pool: Vec<usize>,
    scratch_mask: Vec<bool>,
    best_mask: Vec<bool>,
    /// Correspondences used by the last call (`best_mask[..used]` is meaningful).
    used: usize,
    rng: Rng,
}

/// Masked view of the workspace for the shared LM code.
struct MaskedWorkspace<'a> {
    pixels: &'a [Point2<f64>],
    points: &'a [Vector3<f64>],
    mask: &'a [bool],
}

impl Correspondences for MaskedWorkspace<'_> {
    fn len(&self) -> usize {
        self.mask.len()
    }

    fn get(&self, i: usize) -> Option<(Point2<f64>, Vector3<f64>)> {
        self.mask[i].then(|| (self.pixels[i], self.points[i]))
    }
}

/// What a hypothesis is verified against.
struct Verifier<'a> {
    camera: &'a Camera,
    pixels: &'a [Point2<f64>],
    points: &'a [Vector3<f64>],
    threshold_sq: f64,
}

impl Verifier<'_> {
    /// Scores `pose`, writing its inlier mask. Gives up early when `target` can no longer
    /// be beaten on inlier count, or when `sprt` (with the scan's start offset, so input
    /// order cannot bias the test) rejects the model.
    fn verify(
        &self,
        pose: &Pose,
        mask: &mut [bool],
        target: &Score,
        sprt: Option<(&Sprt, usize)>,
    ) -> Verdict {
        let n = mask.len();
        let start = sprt.map_or(0, |(_, offset)| offset.min(n.saturating_sub(1)));
        let mut score = Score {
            inliers: 0,
            truncated_cost: 0.0,
            inlier_squared_error: 0.0,
        };
        let mut log_ratio = 0.0;
        for k in 0..n {
            let i = if k < n - start {
                start + k
            } else {
                k - (n - start)
            };
            let error_sq = self
                .camera
                .project(&pose.transform_vector(&self.points[i]))
                .map_or(f64::INFINITY, |projected| {
                    (projected - self.pixels[i]).norm_squared()
                });
            // NaN (non-finite input) compares false and counts as an outlier.
            let inlier = error_sq < self.threshold_sq;
            mask[i] = inlier;
            if inlier {
                score.inliers += 1;
                score.truncated_cost += error_sq;
                score.inlier_squared_error += error_sq;
            } else {
                score.truncated_cost += self.threshold_sq;
                if score.inliers + (n - 1 - k) < target.inliers {
                    return Verdict::Hopeless;
                }
            }
            if let Some((test, _)) = sprt {
                log_ratio += if inlier {
                    test.log_inlier
                } else {
                    test.log_outlier
                };
                if log_ratio > test.log_threshold {
                    return Verdict::Rejected {
                        tested: k + 1,
                        inliers: score.inliers,
                    };
                }
            }
        }
        Verdict::Complete(score)
    }
}

fn validate(config: &PnpRansacConfig) -> Result<(), PnpError> {
    let invalid = |field, reason| Err(PnpError::InvalidConfig { field, reason });
    let t = config.reprojection_threshold_px;
    if !(t.is_finite() && t > 0.0) {
        return invalid("reprojection_threshold_px", "must be finite and positive");
    }
    if !(config.confidence > 0.0 && config.confidence < 1.0) {
        return invalid("confidence", "must lie strictly between 0 and 1");
    }
    if config.max_iterations == 0 {
        return invalid("max_iterations", "must be at least 1");
    }
    if config.min_iterations > config.max_iterations {
        return invalid("min_iterations", "must not exceed max_iterations");
    }
    if let RefineLoss::Huber { threshold_px } = config.refinement.loss
        && !(threshold_px.is_finite() && threshold_px > 0.0)
    {
        return invalid(
            "refinement.loss",
            "Huber threshold must be finite and positive",
        );
    }
    Ok(())
}

/// Iterations needed to draw, with probability `confidence`, an all-inlier sample whose
/// model also survives verification (probability `pass_probability`).
fn required_iterations(
    inlier_ratio: f64,
    pass_probability: f64,
    confidence: f64,
    max_iterations: u32,
) -> u32 {
    let success_probability = inlier_ratio.powi(SAMPLE_SIZE as i32) * pass_probability;
    if success_probability >= 1.0 {
        return 1;
    }
    if success_probability.is_nan() || success_probability <= 0.0 {
        return max_iterations;
    }
    let needed = (1.0 - confidence).ln() / (-success_probability).ln_1p();
    if needed.is_finite() && needed < f64::from(max_iterations) {
        (needed.ceil() as u32).max(1)
    } else {
        max_iterations
    }
}

impl PnpRansac {
    /// Allocates a workspace for up to `capacity` correspondences per call.
    pub fn new(capacity: usize, config: PnpRansacConfig) -> Result<Self, PnpError> {
        validate(&config)?;
        Ok(Self {
            config,
            capacity,
            bearings: vec![Vector3::zeros(); capacity],
            pixels: vec![Point2::origin(); capacity],
            points: vec![Vector3::zeros(); capacity],
            pool: vec![0; capacity],
            scratch_mask: vec![false; capacity],
            best_mask: vec![false; capacity],
            used: 0,
            rng: Rng::new(config.seed),
        })
    }

    /// Largest number of correspondences one call considers.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn config(&self) -> &PnpRansacConfig {
        &self.config
    }

    /// Replaces the settings (e.g. a per-dataset threshold) without reallocating.
    pub fn set_config(&mut self, config: PnpRansacConfig) -> Result<(), PnpError> {
        validate(&config)?;
        self.config = config;
        Ok(())
    }

    /// Inlier flags of the last estimate, one per considered correspondence (same order as
    /// the input, length `num_correspondences`). Empty after a call that found no pose.
    pub fn inliers(&self) -> &[bool] {
        &self.best_mask[..self.used]
    }

    /// Estimates the world-to-camera pose from 2D-3D matches: `keypoints[i]` (pixels, COLMAP
    /// convention) observes `points[i]` (world). Never allocates.
    pub fn estimate(
        &mut self,
        camera: &Camera,
        keypoints: &[[f32; 2]],
        points: &[[f32; 3]],
    ) -> Result<PnpEstimate, PnpError> {
        self.used = 0;
        if keypoints.len() != points.len() {
            return Err(PnpError::LengthMismatch {
                keypoints: keypoints.len(),
                points: points.len(),
            });
        }
        let n = keypoints.len().min(self.capacity);
        let truncated = keypoints.len() > self.capacity;
        let config = self.config;
        let required = config.min_inliers.max(SAMPLE_SIZE);

        let mut pool_len = 0;
        for (i, (k, p)) in keypoints.iter().zip(points).take(n).enumerate() {
            let pixel = Point2::new(f64::from(k[0]), f64::from(k[1]));
            let point = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            let finite = pixel.iter().chain(point.iter()).all(|v| v.is_finite());
            self.pixels[i] = if finite {
                pixel
            } else {
                Point2::new(f64::NAN, f64::NAN)
            };
            self.points[i] = point;
            self.bearings[i] = if finite {
                camera.pixel_to_bearing(&pixel)
            } else {
                Vector3::zeros()
            };
            if finite && self.bearings[i].iter().all(|v| v.is_finite()) {
                self.pool[pool_len] = i;
                pool_len += 1;
            }
        }
        if pool_len < required {
            return Err(PnpError::TooFewCorrespondences {
                usable: pool_len,
                required,
            });
        }

        self.rng.reseed(config.seed);
        let threshold_sq = config.reprojection_threshold_px * config.reprojection_threshold_px;
        let mut best = Score::WORST;
        let mut best_pose = Pose::identity();
        let mut iterations = 0u32;
        let mut needed = config.max_iterations;
        let mut solutions: HVec<Pose, 4> = HVec::new();
        // Running estimate of δ from SPRT-rejected models, seeded with a prior.
        let mut delta_inliers = SPRT_INITIAL_DELTA * SPRT_DELTA_PRIOR_WEIGHT;
        let mut delta_tested = SPRT_DELTA_PRIOR_WEIGHT;
        let mut sprt: Option<Sprt> = None;

        while iterations < needed.max(config.min_iterations).min(config.max_iterations) {
            iterations += 1;
            let Some(sample) = self.rng.sample_distinct::<SAMPLE_SIZE>(pool_len) else {
                break;
            };
            let idx = sample.map(|s| self.pool[s]);
            let bearings = idx.map(|i| self.bearings[i]);
            let world = idx.map(|i| self.points[i]);
            lambda_twist(&bearings, &world, &mut solutions);
            for candidate in &solutions {
                let test = sprt.as_ref().map(|t| (t, self.rng.below(n)));
                let verifier = Verifier {
                    camera,
                    pixels: &self.pixels[..n],
                    points: &self.points[..n],
                    threshold_sq,
                };
                let score =
                    match verifier.verify(candidate, &mut self.scratch_mask[..n], &best, test) {
                        Verdict::Complete(score) if score.beats(&best) => score,
                        Verdict::Rejected { tested, inliers } => {
                            delta_tested += tested as f64;
                            delta_inliers += inliers as f64;
                            let delta = (delta_inliers / delta_tested).max(SPRT_MIN_DELTA);
                            if let Some(current) = sprt
                                && !(0.67..=1.5).contains(&(delta / current.delta))
                            {
                                sprt = Sprt::new(best.inliers as f64 / pool_len as f64, delta);
                            }
                            continue;
                        }
                        Verdict::Complete(_) | Verdict::Hopeless => continue,
                    };
                best = score;
                best_pose = *candidate;
                core::mem::swap(&mut self.scratch_mask, &mut self.best_mask);
                if config.local_optimization && best.inliers >= LOCAL_OPTIMIZATION_MIN_INLIERS {
                    self.local_optimization(camera, n, threshold_sq, &mut best, &mut best_pose);
                }
                let ratio = best.inliers as f64 / pool_len as f64;
                if config.early_rejection {
                    sprt = Sprt::new(ratio, (delta_inliers / delta_tested).max(SPRT_MIN_DELTA));
                }
                let pass = sprt.map_or(1.0, |t| t.pass_probability);
                needed = required_iterations(ratio, pass, config.confidence, config.max_iterations);
            }
        }

        if best.inliers < required {
            return Err(PnpError::NotEnoughInliers {
                best: best.inliers,
                required,
                iterations,
            });
        }

        let mut refinement = None;
        if config.refine {
            let data = MaskedWorkspace {
                pixels: &self.pixels[..n],
                points: &self.points[..n],
                mask: &self.best_mask[..n],
            };
            if let Ok(report) =
                refine_correspondences(camera, &best_pose, &data, &config.refinement)
            {
                let verifier = Verifier {
                    camera,
                    pixels: &self.pixels[..n],
                    points: &self.points[..n],
                    threshold_sq,
                };
                // Refinement fits the inliers more tightly and may shed borderline ones;
                // keep it unless it would drop the pose below the acceptance bar.
                if let Verdict::Complete(refined) = verifier.verify(
                    &report.pose,
                    &mut self.scratch_mask[..n],
                    &Score::WORST,
                    None,
                ) && refined.inliers >= required
                {
                    best = refined;
                    best_pose = report.pose;
                    core::mem::swap(&mut self.scratch_mask, &mut self.best_mask);
                    refinement = Some(report);
                }
            }
        }

        self.used = n;
        Ok(PnpEstimate {
            pose: best_pose,
            num_inliers: best.inliers,
            num_correspondences: n,
            iterations,
            truncated,
            inlier_rmse_px: (best.inlier_squared_error / best.inliers as f64).sqrt(),
            refinement,
        })
    }

    /// LO-RANSAC step: least-squares refit on the current inliers, rescore, repeat while
    /// the score improves. Updates `best`, `best_pose` and `best_mask` in place.
    fn local_optimization(
        &mut self,
        camera: &Camera,
        n: usize,
        threshold_sq: f64,
        best: &mut Score,
        best_pose: &mut Pose,
    ) {
        let lo_config = RefineConfig {
            max_iterations: LOCAL_OPTIMIZATION_LM_ITERATIONS,
            loss: RefineLoss::Squared,
            ..RefineConfig::default()
        };
        for _ in 0..LOCAL_OPTIMIZATION_ROUNDS {
            let data = MaskedWorkspace {
                pixels: &self.pixels[..n],
                points: &self.points[..n],
                mask: &self.best_mask[..n],
            };
            let Ok(report) = refine_correspondences(camera, best_pose, &data, &lo_config) else {
                return;
            };
            let verifier = Verifier {
                camera,
                pixels: &self.pixels[..n],
                points: &self.points[..n],
                threshold_sq,
            };
            let Verdict::Complete(score) =
                verifier.verify(&report.pose, &mut self.scratch_mask[..n], best, None)
            else {
                return;
            };
            if !score.beats(best) {
                return;
            }
            *best = score;
            *best_pose = report.pose;
            core::mem::swap(&mut self.scratch_mask, &mut self.best_mask);
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use nalgebra::{Point3, UnitQuaternion};

    fn gaussian(rng: &mut Rng) -> f64 {
        let u1 = rng.next_f64().max(1e-300);
        let u2 = rng.next_f64();
        (-2.0 * u1.ln()).sqrt() * (2.0 * core::f64::consts::PI * u2).cos()
    }

    struct Scene {
        camera: Camera,
        truth: Pose,
        keypoints: Vec<[f32; 2]>,
        points: Vec<[f32; 3]>,
        is_inlier: Vec<bool>,
    }

    /// `count` matches, a fraction `outlier_ratio` of them random pixel/point pairs, the
    /// rest true projections with Gaussian pixel noise. Shuffled so outliers are not
    /// clustered at the end.
    fn scene(seed: u64, count: usize, outlier_ratio: f64, noise_px: f64, camera: Camera) -> Scene {
        let mut rng = Rng::new(seed);
        let truth = Pose::from_rotation_and_center(
            UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1),
            &Point3::new(3.0, 1.0, -6.0),
        );
        let inverse = truth.inverse();
        let outliers = (count as f64 * outlier_ratio).round() as usize;
        let mut keypoints = Vec::new();
        let mut points = Vec::new();
        let mut is_inlier = Vec::new();
        let (w, h) = (f64::from(camera.width), f64::from(camera.height));
        while keypoints.len() < count {
            let p_cam = Vector3::new(rng.uniform(-0.6, 0.6), rng.uniform(-0.4, 0.4), 1.0)
                * rng.uniform(3.0, 15.0);
            let world = inverse.transform_vector(&p_cam);
            let outlier = keypoints.len() < outliers;
            let px = if outlier {
                Point2::new(rng.uniform(0.0, w), rng.uniform(0.0, h))
            } else {
                let Some(px) = camera.project(&p_cam) else {
                    continue;
                };
                if !camera.contains_pixel(&px) {
                    continue;
                }
                Point2::new(
                    px.x + noise_px * gaussian(&mut rng),
                    px.y + noise_px * gaussian(&mut rng),
                )
            };
            keypoints.push([px.x as f32, px.y as f32]);
            points.push([world.x as f32, world.y as f32, world.z as f32]);
            is_inlier.push(!outlier);
        }
        for i in (1..count).rev() {
            let j = rng.below(i + 1);
            keypoints.swap(i, j);
            points.swap(i, j);
            is_inlier.swap(i, j);
        }
        Scene {
            camera,
            truth,
            keypoints,
            points,
            is_inlier,
        }
    }

    fn pinhole() -> Camera {
        Camera::from_colmap("PINHOLE", 1024, 683, &[800.0, 805.0, 512.0, 341.5]).unwrap()
    }

    fn check_recovery(s: &Scene, estimate: &PnpEstimate, ransac: &PnpRansac) {
        assert!(
            estimate.pose.rotation_error_deg(&s.truth) < 0.1,
            "{estimate:?}"
        );
        assert!(
            estimate.pose.position_error(&s.truth) < 0.03,
            "{estimate:?}"
        );
        let true_inliers = s.is_inlier.iter().filter(|&&b| b).count();
        let recovered = ransac
            .inliers()
            .iter()
            .zip(&s.is_inlier)
            .filter(|&(&a, &b)| a && b)
            .count();
        assert!(
            recovered as f64 >= 0.98 * true_inliers as f64,
            "{recovered}/{true_inliers}"
        );
        assert_eq!(
            ransac.inliers().iter().filter(|&&b| b).count(),
            estimate.num_inliers
        );
        assert!(estimate.inlier_rmse_px < 1.5, "{estimate:?}");
    }

    #[test]
    fn recovers_the_pose_with_half_outliers() {
        let s = scene(10, 400, 0.5, 0.5, pinhole());
        let mut ransac = PnpRansac::new(1000, PnpRansacConfig::default()).unwrap();
        let estimate = ransac.estimate(&s.camera, &s.keypoints, &s.points).unwrap();
        check_recovery(&s, &estimate, &ransac);
        assert!(
            estimate.iterations < 1000,
            "adaptive stop should be early: {estimate:?}"
        );
        assert!(estimate.refinement.is_some());
        assert!(!estimate.truncated);
    }

    #[test]
    fn recovers_the_pose_with_ninety_percent_outliers() {
        let camera =
            Camera::from_colmap("SIMPLE_RADIAL", 1024, 683, &[800.0, 512.0, 341.5, -0.05]).unwrap();
        let s = scene(11, 600, 0.9, 0.5, camera);
        let mut ransac = PnpRansac::new(1000, PnpRansacConfig::default()).unwrap();
        let estimate = ransac.estimate(&s.camera, &s.keypoints, &s.points).unwrap();
        check_recovery(&s, &estimate, &ransac);
    }

    #[test]
    fn early_rejection_is_not_fooled_by_outliers_listed_first() {
        let s = scene(18, 500, 0.8, 0.5, pinhole());
        // Reorder: every outlier before every inlier, the worst case for a sequential test.
        let mut order: Vec<usize> = (0..s.keypoints.len()).collect();
        order.sort_by_key(|&i| s.is_inlier[i]);
        let sorted = Scene {
            camera: s.camera,
            truth: s.truth,
            keypoints: order.iter().map(|&i| s.keypoints[i]).collect(),
            points: order.iter().map(|&i| s.points[i]).collect(),
            is_inlier: order.iter().map(|&i| s.is_inlier[i]).collect(),
        };
        for early_rejection in [true, false] {
            let config = PnpRansacConfig {
                early_rejection,
                ..PnpRansacConfig::default()
            };
            let mut ransac = PnpRansac::new(500, config).unwrap();
            let estimate = ransac
                .estimate(&sorted.camera, &sorted.keypoints, &sorted.points)
                .unwrap();
            check_recovery(&sorted, &estimate, &ransac);
        }
    }

    #[test]
    fn sprt_threshold_grows_as_hypotheses_become_harder_to_tell_apart() {
        let easy = Sprt::new(0.5, 0.01).unwrap();
        let hard = Sprt::new(0.1, 0.01).unwrap();
        assert!(hard.log_threshold > easy.log_threshold);
        assert!(easy.pass_probability > 0.95 && hard.pass_probability > 0.99);
        assert!(Sprt::new(0.012, 0.01).is_none());
    }

    #[test]
    fn same_seed_gives_identical_results_and_workspace_is_reusable() {
        let s = scene(12, 300, 0.6, 0.5, pinhole());
        let mut ransac = PnpRansac::new(300, PnpRansacConfig::default()).unwrap();
        let a = ransac.estimate(&s.camera, &s.keypoints, &s.points).unwrap();
        let mask_a: Vec<bool> = ransac.inliers().to_vec();
        let other = scene(13, 200, 0.3, 0.5, pinhole());
        ransac
            .estimate(&other.camera, &other.keypoints, &other.points)
            .unwrap();
        assert_eq!(ransac.inliers().len(), 200);
        let b = ransac.estimate(&s.camera, &s.keypoints, &s.points).unwrap();
        assert_eq!(a, b);
        assert_eq!(mask_a, ransac.inliers());
    }

    #[test]
    fn input_beyond_capacity_is_ignored_and_reported() {
        let s = scene(14, 300, 0.3, 0.5, pinhole());
        let mut ransac = PnpRansac::new(200, PnpRansacConfig::default()).unwrap();
        let estimate = ransac.estimate(&s.camera, &s.keypoints, &s.points).unwrap();
        assert!(estimate.truncated);
        assert_eq!(estimate.num_correspondences, 200);
        assert_eq!(ransac.inliers().len(), 200);
        let mut exact = PnpRansac::new(200, PnpRansacConfig::default()).unwrap();
        let first_200 = exact
            .estimate(&s.camera, &s.keypoints[..200], &s.points[..200])
            .unwrap();
        assert_eq!(first_200.pose, estimate.pose);
        assert!(!first_200.truncated);
    }

    #[test]
    fn too_few_inliers_is_an_error() {
        // Pure outliers: no pose can reach 12 inliers.
        let s = scene(15, 200, 1.0, 0.5, pinhole());
        let mut ransac = PnpRansac::new(
            200,
            PnpRansacConfig {
                max_iterations: 500,
                ..PnpRansacConfig::default()
            },
        )
        .unwrap();
        let err = ransac
            .estimate(&s.camera, &s.keypoints, &s.points)
            .unwrap_err();
        assert!(
            matches!(
                err,
                PnpError::NotEnoughInliers {
                    required: 12,
                    iterations: 500,
                    ..
                }
            ),
            "{err}"
        );
        assert!(ransac.inliers().is_empty());
        let err = ransac
            .estimate(&s.camera, &s.keypoints[..5], &s.points[..5])
            .unwrap_err();
        assert_eq!(
            err,
            PnpError::TooFewCorrespondences {
                usable: 5,
                required: 12
            }
        );
        let err = ransac
            .estimate(&s.camera, &s.keypoints[..5], &s.points[..6])
            .unwrap_err();
        assert_eq!(
            err,
            PnpError::LengthMismatch {
                keypoints: 5,
                points: 6
            }
        );
    }

    #[test]
    fn non_finite_correspondences_are_never_inliers() {
        let mut s = scene(16, 200, 0.2, 0.5, pinhole());
        for i in 0..20 {
            s.points[i][0] = f32::NAN;
            s.keypoints[i + 20][1] = f32::INFINITY;
        }
        let mut ransac = PnpRansac::new(200, PnpRansacConfig::default()).unwrap();
        let estimate = ransac.estimate(&s.camera, &s.keypoints, &s.points).unwrap();
        assert!(ransac.inliers()[..40].iter().all(|&b| !b));
        assert!(estimate.pose.position_error(&s.truth) < 0.05);
    }

    #[test]
    fn invalid_config_is_rejected() {
        let bad = |c: PnpRansacConfig| PnpRansac::new(10, c).unwrap_err();
        let d = PnpRansacConfig::default();
        assert!(matches!(
            bad(PnpRansacConfig {
                reprojection_threshold_px: 0.0,
                ..d
            }),
            PnpError::InvalidConfig {
                field: "reprojection_threshold_px",
                ..
            }
        ));
        assert!(matches!(
            bad(PnpRansacConfig {
                confidence: 1.0,
                ..d
            }),
            PnpError::InvalidConfig {
                field: "confidence",
                ..
            }
        ));
        assert!(matches!(
            bad(PnpRansacConfig {
                min_iterations: 20_000,
                ..d
            }),
            PnpError::InvalidConfig {
                field: "min_iterations",
                ..
            }
        ));
    }

    #[test]
    fn refinement_can_be_disabled() {
        let s = scene(17, 200, 0.5, 0.5, pinhole());
        let config = PnpRansacConfig {
            refine: false,
            local_optimization: false,
            ..PnpRansacConfig::default()
        };
        let mut ransac = PnpRansac::new(200, config).unwrap();
        let estimate = ransac.estimate(&s.camera, &s.keypoints, &s.points).unwrap();
        assert!(estimate.refinement.is_none());
        assert!(estimate.pose.position_error(&s.truth) < 0.3);
    }

    #[test]
    fn required_iterations_follow_the_standard_formula() {
        // 50% inliers, 99.99%: log(1e-4)/log(1-0.125) ≈ 68.97.
        assert_eq!(required_iterations(0.5, 1.0, 0.9999, 10_000), 69);
        assert_eq!(required_iterations(0.0, 1.0, 0.9999, 10_000), 10_000);
        assert_eq!(required_iterations(1.0, 1.0, 0.9999, 10_000), 1);
        assert_eq!(required_iterations(0.01, 1.0, 0.9999, 10_000), 10_000);
        // A verification test that loses 1 in 2 good models doubles the work (roughly).
        assert_eq!(required_iterations(0.5, 0.5, 0.9999, 10_000), 143);
    }
}
