//! Levenberg-Marquardt refinement of a camera pose on its 2D-3D inliers.
//!
//! Minimises the reprojection error in pixels (the quantity RANSAC thresholds) over the
//! six pose parameters. The update is `x_cam' = exp([ω]) x_cam + τ`, i.e. `R' = exp(ω) R`,
//! `t' = exp(ω) t + τ` on so(3) × R³: at the current estimate the Jacobian of a camera-frame
//! point is simply `[-[p]ₓ | I]`, and the 6x6 normal equations live in fixed-size nalgebra
//! types, so refinement never allocates and is cheap enough for every frame.

use nalgebra::{
    Matrix2x3, Matrix3, Matrix6, Point2, SMatrix, UnitQuaternion, Vector2, Vector3, Vector6,
};
use thiserror::Error;

use crate::camera::Camera;
use crate::pose::Pose;

/// Fewest correspondences that constrain all six degrees of freedom.
pub const MIN_REFINE_CORRESPONDENCES: usize = 3;

/// Robust loss applied to each correspondence's reprojection error (in pixels).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RefineLoss {
    /// Plain least squares.
    Squared,
    /// Quadratic up to `threshold_px`, linear beyond: inliers admitted at a loose RANSAC
    /// threshold (10-12 px) then cannot dominate the solution.
    Huber { threshold_px: f64 },
}

/// Levenberg-Marquardt settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineConfig {
    /// Upper bound on accepted LM steps.
    pub max_iterations: u32,
    pub loss: RefineLoss,
    /// Initial damping relative to the diagonal of the normal equations.
    pub initial_damping: f64,
    /// Stop when an accepted step lowers the cost by less than this fraction.
    pub relative_cost_tolerance: f64,
    /// Stop when the update's norm (radians + world units) falls below this.
    pub step_tolerance: f64,
}

impl Default for RefineConfig {
    fn default() -> Self {
        Self {
            max_iterations: 30,
            loss: RefineLoss::Huber { threshold_px: 2.0 },
            initial_damping: 1e-3,
            relative_cost_tolerance: 1e-10,
            step_tolerance: 1e-12,
        }
    }
}

/// Outcome of one refinement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineReport {
    pub pose: Pose,
    /// Root-mean-square reprojection error (px) over the used correspondences, before.
    pub initial_rmse: f64,
    /// Same, after refinement (plain RMSE even when a robust loss was optimised).
    pub final_rmse: f64,
    /// Accepted LM steps.
    pub iterations: u32,
    /// Correspondences that entered the cost (masked in and in front of the camera).
    pub num_residuals: usize,
}

/// Why refinement could not run.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RefineError {
    #[error(
        "refine_pose: keypoints ({keypoints}), points ({points}) and inlier mask ({mask}) must have equal lengths"
    )]
    LengthMismatch {
        keypoints: usize,
        points: usize,
        mask: usize,
    },
    #[error("refine_pose: {found} usable inliers in front of the camera, need at least {required}")]
    TooFewCorrespondences { found: usize, required: usize },
    #[error("refine_pose: Huber threshold must be finite and positive, got {0}")]
    InvalidHuberThreshold(f64),
}

/// Refines `initial` by Levenberg-Marquardt on the correspondences where `inlier_mask` is
/// true. Keypoints are pixels (COLMAP convention, see [`crate::camera`]); points are
/// world coordinates. Correspondences behind the camera at the start are left out. No
/// allocation.
pub fn refine_pose(
    camera: &Camera,
    initial: &Pose,
    keypoints: &[[f32; 2]],
    points: &[[f32; 3]],
    inlier_mask: &[bool],
    config: &RefineConfig,
) -> Result<RefineReport, RefineError> {
    if keypoints.len() != points.len() || keypoints.len() != inlier_mask.len() {
        return Err(RefineError::LengthMismatch {
            keypoints: keypoints.len(),
            points: points.len(),
            mask: inlier_mask.len(),
        });
    }
    let correspondences = SliceCorrespondences {
        keypoints,
        points,
        mask: inlier_mask,
    };
    refine_correspondences(camera, initial, &correspondences, config)
}

/// Read access to masked 2D-3D correspondences, so RANSAC can refine on its own f64
/// workspace without copying into f32 slices.
pub(crate) trait Correspondences {
    fn len(&self) -> usize;
    /// The pixel and world point of correspondence `i`, or `None` if it is masked out.
    fn get(&self, i: usize) -> Option<(Point2<f64>, Vector3<f64>)>;
}

struct SliceCorrespondences<'a> {
    keypoints: &'a [[f32; 2]],
    points: &'a [[f32; 3]],
    mask: &'a [bool],
}

impl Correspondences for SliceCorrespondences<'_> {
    fn len(&self) -> usize {
        self.mask.len()
    }

    fn get(&self, i: usize) -> Option<(Point2<f64>, Vector3<f64>)> {
        if !self.mask[i] {
            return None;
        }
        let k = self.keypoints[i];
        let p = self.points[i];
        Some((
            Point2::new(f64::from(k[0]), f64::from(k[1])),
            Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])),
        ))
    }
}

/// Cost of a pose over the correspondences.
#[derive(Debug, Clone, Copy)]
struct Evaluation {
    /// Sum of the (robust) loss.
    cost: f64,
    /// Sum of squared pixel errors.
    squared_error: f64,
    in_front: usize,
    behind: usize,
}

impl Evaluation {
    fn rmse(&self) -> f64 {
        if self.in_front == 0 {
            0.0
        } else {
            (self.squared_error / self.in_front as f64).sqrt()
        }
    }
}

/// `ρ(e)` and the IRLS weight for a residual of norm `e`.
fn loss_and_weight(loss: RefineLoss, squared_norm: f64) -> (f64, f64) {
    match loss {
        RefineLoss::Squared => (squared_norm, 1.0),
        RefineLoss::Huber { threshold_px } => {
            if squared_norm <= threshold_px * threshold_px {
                (squared_norm, 1.0)
            } else {
                let norm = squared_norm.sqrt();
                (
                    2.0 * threshold_px * norm - threshold_px * threshold_px,
                    threshold_px / norm,
                )
            }
        }
    }
}

fn evaluate<C: Correspondences>(
    camera: &Camera,
    pose: &Pose,
    data: &C,
    loss: RefineLoss,
) -> Evaluation {
    let mut eval = Evaluation {
        cost: 0.0,
        squared_error: 0.0,
        in_front: 0,
        behind: 0,
    };
    for i in 0..data.len() {
        let Some((pixel, point)) = data.get(i) else {
            continue;
        };
        match camera.project(&pose.transform_vector(&point)) {
            Some(projected) => {
                let squared = (projected - pixel).norm_squared();
                eval.cost += loss_and_weight(loss, squared).0;
                eval.squared_error += squared;
                eval.in_front += 1;
            }
            None => eval.behind += 1,
        }
    }
    eval
}

/// `exp(ω)` applied on the camera side: `R' = exp(ω) R`, `t' = exp(ω) t + τ`.
fn apply_update(pose: &Pose, delta: &Vector6<f64>) -> Pose {
    let omega = Vector3::new(delta[0], delta[1], delta[2]);
    let tau = Vector3::new(delta[3], delta[4], delta[5]);
    let increment = UnitQuaternion::from_scaled_axis(omega);
    // Renormalise so thousands of compounded updates cannot drift off the unit sphere.
    let rotation = UnitQuaternion::new_normalize((increment * pose.rotation).into_inner());
    Pose::new(rotation, increment * pose.translation + tau)
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Builds the Gauss-Newton normal equations `H δ = -g` at `pose`.
fn normal_equations<C: Correspondences>(
    camera: &Camera,
    pose: &Pose,
    data: &C,
    loss: RefineLoss,
) -> (Matrix6<f64>, Vector6<f64>) {
    let mut hessian = Matrix6::zeros();
    let mut gradient = Vector6::zeros();
    for i in 0..data.len() {
        let Some((pixel, point)) = data.get(i) else {
            continue;
        };
        let p_cam = pose.transform_vector(&point);
        let Some((projected, d_pixel)) = camera.project_with_jacobian(&p_cam) else {
            continue;
        };
        let residual: Vector2<f64> = projected - pixel;
        let (_, weight) = loss_and_weight(loss, residual.norm_squared());
        let d_rotation: Matrix2x3<f64> = d_pixel * (-skew(&p_cam));
        let mut jacobian = SMatrix::<f64, 2, 6>::zeros();
        jacobian.fixed_view_mut::<2, 3>(0, 0).copy_from(&d_rotation);
        jacobian.fixed_view_mut::<2, 3>(0, 3).copy_from(&d_pixel);
        hessian += jacobian.transpose() * jacobian * weight;
        gradient += jacobian.transpose() * residual * weight;
    }
    (hessian, gradient)
}

/// Levenberg-Marquardt over any correspondence source; shared with RANSAC's local
/// optimisation.
pub(crate) fn refine_correspondences<C: Correspondences>(
    camera: &Camera,
    initial: &Pose,
    data: &C,
    config: &RefineConfig,
) -> Result<RefineReport, RefineError> {
    if let RefineLoss::Huber { threshold_px } = config.loss
        && !(threshold_px.is_finite() && threshold_px > 0.0)
    {
        return Err(RefineError::InvalidHuberThreshold(threshold_px));
    }
    let loss = config.loss;
    let mut pose = *initial;
    let mut current = evaluate(camera, &pose, data, loss);
    if current.in_front < MIN_REFINE_CORRESPONDENCES {
        return Err(RefineError::TooFewCorrespondences {
            found: current.in_front,
            required: MIN_REFINE_CORRESPONDENCES,
        });
    }
    let initial_rmse = current.rmse();
    let mut damping = config.initial_damping.max(1e-12);
    let mut iterations = 0;
    'outer: while iterations < config.max_iterations {
        let (hessian, gradient) = normal_equations(camera, &pose, data, loss);
        // Retry with growing damping until a step lowers the cost.
        loop {
            let mut damped = hessian;
            for k in 0..6 {
                damped[(k, k)] += damping * hessian[(k, k)].max(1e-12);
            }
            let step = damped.cholesky().map(|c| c.solve(&(-gradient)));
            if let Some(delta) = step.filter(|d| d.iter().all(|v| v.is_finite())) {
                let candidate = apply_update(&pose, &delta);
                let trial = evaluate(camera, &candidate, data, loss);
                // A step that pushes inliers behind the camera changes the problem; reject.
                if trial.behind <= current.behind && trial.cost < current.cost {
                    let decrease =
                        (current.cost - trial.cost) / current.cost.max(f64::MIN_POSITIVE);
                    pose = candidate;
                    current = trial;
                    iterations += 1;
                    damping = (damping * 0.1).max(1e-12);
                    if decrease < config.relative_cost_tolerance
                        || delta.norm() < config.step_tolerance
                    {
                        break 'outer;
                    }
                    break;
                }
                if delta.norm() < config.step_tolerance {
                    break 'outer;
                }
            }
            damping *= 10.0;
            if damping > 1e12 {
                break 'outer;
            }
        }
    }
    Ok(RefineReport {
        pose,
        initial_rmse,
        final_rmse: current.rmse(),
        iterations,
        num_residuals: current.in_front,
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::rng::Rng;
    use nalgebra::Point3;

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
    }

    fn scene(rng: &mut Rng, count: usize, noise_px: f64, camera: Camera) -> Scene {
        let truth = Pose::from_rotation_and_center(
            UnitQuaternion::from_euler_angles(0.1, -0.4, 0.2),
            &Point3::new(1.0, -0.5, -8.0),
        );
        let inverse = truth.inverse();
        let mut keypoints = Vec::new();
        let mut points = Vec::new();
        while keypoints.len() < count {
            let p_cam = Vector3::new(rng.uniform(-0.6, 0.6), rng.uniform(-0.4, 0.4), 1.0)
                * rng.uniform(4.0, 12.0);
            let Some(px) = camera.project(&p_cam) else {
                continue;
            };
            if !camera.contains_pixel(&px) {
                continue;
            }
            let world = inverse.transform_vector(&p_cam);
            keypoints.push([
                (px.x + noise_px * gaussian(rng)) as f32,
                (px.y + noise_px * gaussian(rng)) as f32,
            ]);
            points.push([world.x as f32, world.y as f32, world.z as f32]);
        }
        Scene {
            camera,
            truth,
            keypoints,
            points,
        }
    }

    fn pinhole() -> Camera {
        Camera::from_colmap("PINHOLE", 1024, 683, &[800.0, 805.0, 512.0, 341.5]).unwrap()
    }

    fn perturb(pose: &Pose, rotation_rad: f64, translation: f64) -> Pose {
        let delta = UnitQuaternion::from_scaled_axis(Vector3::new(0.6, -0.8, 0.0) * rotation_rad);
        Pose::new(
            delta * pose.rotation,
            pose.translation + Vector3::new(translation, -translation, 0.5 * translation),
        )
    }

    #[test]
    fn refinement_reduces_error_from_a_perturbed_start() {
        let mut rng = Rng::new(1);
        let s = scene(&mut rng, 200, 0.5, pinhole());
        let start = perturb(&s.truth, 2f64.to_radians(), 0.2);
        let mask = vec![true; s.keypoints.len()];
        for loss in [RefineLoss::Squared, RefineLoss::Huber { threshold_px: 2.0 }] {
            let config = RefineConfig {
                loss,
                ..RefineConfig::default()
            };
            let report =
                refine_pose(&s.camera, &start, &s.keypoints, &s.points, &mask, &config).unwrap();
            assert!(report.initial_rmse > 10.0, "{report:?}");
            assert!(report.final_rmse < 0.8, "{report:?}");
            assert!(
                report.pose.rotation_error_deg(&s.truth) < 0.05,
                "{report:?}"
            );
            assert!(report.pose.position_error(&s.truth) < 0.02, "{report:?}");
            assert!(report.pose.position_error(&s.truth) < start.position_error(&s.truth) / 10.0);
            assert_eq!(report.num_residuals, 200);
            assert!(report.iterations > 0);
        }
    }

    #[test]
    fn noise_free_refinement_converges_to_the_exact_pose_for_distorted_cameras() {
        let mut rng = Rng::new(2);
        let camera = Camera::from_colmap(
            "OPENCV",
            1024,
            683,
            &[800.0, 805.0, 512.0, 341.5, -0.1, 0.02, 0.001, -0.001],
        )
        .unwrap();
        let s = scene(&mut rng, 100, 0.0, camera);
        let start = perturb(&s.truth, 1f64.to_radians(), 0.1);
        let mask = vec![true; s.keypoints.len()];
        let config = RefineConfig {
            loss: RefineLoss::Squared,
            ..RefineConfig::default()
        };
        let report =
            refine_pose(&s.camera, &start, &s.keypoints, &s.points, &mask, &config).unwrap();
        // Only f32 rounding of the inputs remains.
        assert!(report.final_rmse < 1e-3, "{report:?}");
        assert!(report.pose.rotation_error_deg(&s.truth) < 1e-4);
        assert!(report.pose.position_error(&s.truth) < 1e-4);
    }

    #[test]
    fn huber_loss_resists_an_outlier_left_in_the_mask() {
        let mut rng = Rng::new(3);
        let mut s = scene(&mut rng, 60, 0.5, pinhole());
        // Two gross outliers left in the inlier mask (11 px off, below a RANSAC threshold).
        s.keypoints[0][0] += 11.0;
        s.keypoints[1][1] -= 11.0;
        let mask = vec![true; s.keypoints.len()];
        let squared = RefineConfig {
            loss: RefineLoss::Squared,
            ..RefineConfig::default()
        };
        let huber = RefineConfig::default();
        let a = refine_pose(
            &s.camera,
            &s.truth,
            &s.keypoints,
            &s.points,
            &mask,
            &squared,
        )
        .unwrap();
        let b = refine_pose(&s.camera, &s.truth, &s.keypoints, &s.points, &mask, &huber).unwrap();
        assert!(b.pose.position_error(&s.truth) <= a.pose.position_error(&s.truth));
    }

    #[test]
    fn masked_out_correspondences_are_ignored() {
        let mut rng = Rng::new(4);
        let mut s = scene(&mut rng, 50, 0.0, pinhole());
        let mut mask = vec![true; s.keypoints.len()];
        for (keypoint, used) in s.keypoints.iter_mut().zip(mask.iter_mut()).take(10) {
            *keypoint = [5.0, 5.0];
            *used = false;
        }
        let start = perturb(&s.truth, 0.5f64.to_radians(), 0.05);
        let config = RefineConfig {
            loss: RefineLoss::Squared,
            ..RefineConfig::default()
        };
        let report =
            refine_pose(&s.camera, &start, &s.keypoints, &s.points, &mask, &config).unwrap();
        assert_eq!(report.num_residuals, 40);
        assert!(report.final_rmse < 1e-3);
    }

    #[test]
    fn bad_input_is_reported() {
        let camera = pinhole();
        let pose = Pose::identity();
        let err = refine_pose(
            &camera,
            &pose,
            &[[0.0; 2]; 3],
            &[[0.0; 3]; 2],
            &[true; 3],
            &RefineConfig::default(),
        );
        assert!(matches!(
            err,
            Err(RefineError::LengthMismatch {
                keypoints: 3,
                points: 2,
                mask: 3
            })
        ));
        let err = refine_pose(
            &camera,
            &pose,
            &[[0.0; 2]; 3],
            &[[0.0, 0.0, 1.0]; 3],
            &[true, false, false],
            &RefineConfig::default(),
        );
        assert!(matches!(
            err,
            Err(RefineError::TooFewCorrespondences {
                found: 1,
                required: 3
            })
        ));
        let bad = RefineConfig {
            loss: RefineLoss::Huber { threshold_px: -1.0 },
            ..RefineConfig::default()
        };
        let err = refine_pose(
            &camera,
            &pose,
            &[[0.0; 2]; 3],
            &[[0.0, 0.0, 1.0]; 3],
            &[true; 3],
            &bad,
        );
        assert!(matches!(err, Err(RefineError::InvalidHuberThreshold(_))));
    }
}
