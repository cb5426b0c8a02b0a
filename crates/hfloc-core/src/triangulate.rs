//! Multi-view triangulation and two-view epipolar geometry, for the host map compiler.
//!
//! [`triangulate_dlt`] allocates (an SVD of a 2N x 4 matrix) and is meant for the host;
//! every other function here is allocation-free.
//!
//! Epipolar conventions: for world-to-camera poses `a` and `b`, the relative motion is
//! `x_b = R x_a + t` with `R = R_b R_aᵀ`, `t = t_b - R t_a`, and `E = [t]ₓ R` so that
//! `x_bᵀ E x_a = 0` for normalised coordinates. Pixel-space `F = K_b⁻ᵀ E K_a⁻¹` only holds
//! for the pinhole part of a camera: with distorted cameras (SIMPLE_RADIAL, RADIAL, OPENCV),
//! first map keypoints through [`Camera::pixel_to_normalized`] (or bearings) and use
//! [`essential_from_poses`] with [`sampson_distance_normalized`].

use nalgebra::{DMatrix, Matrix3, Point2, Point3, Vector3, Vector4};

use crate::camera::Camera;
use crate::pose::Pose;

/// One observation of a 3D point for pixel-space refinement.
#[derive(Debug, Clone, Copy)]
pub struct PointObservation<'a> {
    pub camera: &'a Camera,
    pub pose: &'a Pose,
    /// Observed keypoint in pixels (COLMAP convention).
    pub pixel: Point2<f64>,
}

/// Two unit vectors spanning the plane orthogonal to `v` (assumed non-zero).
fn orthonormal_complement(v: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let n = v.normalize();
    // Cross with the axis least aligned with n for a well-conditioned first vector.
    let helper = if n.x.abs() <= n.y.abs() && n.x.abs() <= n.z.abs() {
        Vector3::x()
    } else if n.y.abs() <= n.z.abs() {
        Vector3::y()
    } else {
        Vector3::z()
    };
    let e1 = n.cross(&helper).normalize();
    let e2 = n.cross(&e1);
    (e1, e2)
}

/// Linear (DLT) triangulation from two or more views. Each observation pairs a pose with
/// the observed ray in that camera's frame: a bearing or a normalised point `(x, y, 1)`
/// (both are directions; their length does not matter). Each view contributes the two
/// equations "the projected point has no component orthogonal to the ray", which weighs
/// views evenly regardless of how the ray was scaled. Returns `None` with fewer than two
/// usable views or when the solution lies at infinity (parallel rays).
///
/// Host-side: allocates a 2N x 4 matrix and its SVD. The result is not checked for
/// positive depth; test `pose.transform(&point).z > 0` where it matters.
pub fn triangulate_dlt(observations: &[(Pose, Vector3<f64>)]) -> Option<Vector3<f64>> {
    let usable: Vec<&(Pose, Vector3<f64>)> = observations
        .iter()
        .filter(|(pose, ray)| {
            pose.is_finite() && ray.iter().all(|v| v.is_finite()) && ray.norm() > 0.0
        })
        .collect();
    if usable.len() < 2 {
        return None;
    }
    // Centre and scale the world so the homogeneous system is well conditioned even with
    // map coordinates far from the origin.
    let centres: Vec<Vector3<f64>> = usable
        .iter()
        .map(|(pose, _)| pose.center().coords)
        .collect();
    let mean = centres.iter().sum::<Vector3<f64>>() / centres.len() as f64;
    let spread = centres.iter().map(|c| (c - mean).norm()).sum::<f64>() / centres.len() as f64;
    let scale = if spread > 0.0 { spread } else { 1.0 };

    let mut a = DMatrix::<f64>::zeros(2 * usable.len(), 4);
    for (k, (pose, ray)) in usable.iter().enumerate() {
        let r = pose.rotation_matrix().into_inner();
        // x_cam = R (mean + scale * y) + t = (scale R) y + (R mean + t).
        let offset = r * mean + pose.translation;
        let (e1, e2) = orthonormal_complement(ray);
        for (row, e) in [e1, e2].iter().enumerate() {
            let linear = r.transpose() * e * scale;
            a[(2 * k + row, 0)] = linear.x;
            a[(2 * k + row, 1)] = linear.y;
            a[(2 * k + row, 2)] = linear.z;
            a[(2 * k + row, 3)] = e.dot(&offset);
        }
    }
    let svd = a.svd(false, true);
    let v_t = svd.v_t?;
    let (smallest, _) = svd
        .singular_values
        .iter()
        .enumerate()
        .min_by(|x, y| x.1.total_cmp(y.1))?;
    let h = Vector4::new(
        v_t[(smallest, 0)],
        v_t[(smallest, 1)],
        v_t[(smallest, 2)],
        v_t[(smallest, 3)],
    );
    if h.w.abs() <= 1e-12 * h.norm() {
        return None;
    }
    let y = Vector3::new(h.x, h.y, h.z) / h.w;
    let point = mean + y * scale;
    point.iter().all(|v| v.is_finite()).then_some(point)
}

/// Reprojection error in pixels of `point` in one view; `None` if behind the camera.
pub fn reprojection_error_px(
    camera: &Camera,
    pose: &Pose,
    point: &Vector3<f64>,
    pixel: &Point2<f64>,
) -> Option<f64> {
    camera
        .project(&pose.transform_vector(point))
        .map(|projected| (projected - pixel).norm())
}

fn total_squared_error(observations: &[PointObservation<'_>], point: &Vector3<f64>) -> Option<f64> {
    let mut sum = 0.0;
    for obs in observations {
        let projected = obs.camera.project(&obs.pose.transform_vector(point))?;
        sum += (projected - obs.pixel).norm_squared();
    }
    Some(sum)
}

/// Gauss-Newton refinement of a 3D point on its pixel reprojection errors (full camera
/// models, distortion included). Each step is accepted only if it lowers the error
/// (halving up to 10 times otherwise) and never moves the point behind an observing
/// camera; returns the best point found. Allocation-free.
pub fn refine_point_gauss_newton(
    observations: &[PointObservation<'_>],
    x0: &Vector3<f64>,
    iterations: u32,
) -> Vector3<f64> {
    let mut point = *x0;
    let Some(mut cost) = total_squared_error(observations, &point) else {
        return point;
    };
    for _ in 0..iterations {
        let mut jtj = Matrix3::zeros();
        let mut jtr = Vector3::zeros();
        for obs in observations {
            let p_cam = obs.pose.transform_vector(&point);
            let Some((projected, d_pixel)) = obs.camera.project_with_jacobian(&p_cam) else {
                return point;
            };
            let jacobian = d_pixel * obs.pose.rotation_matrix().into_inner();
            let residual = projected - obs.pixel;
            jtj += jacobian.transpose() * jacobian;
            jtr += jacobian.transpose() * residual;
        }
        let Some(step) = jtj.cholesky().map(|c| c.solve(&(-jtr))) else {
            return point;
        };
        let mut scale = 1.0;
        let mut improved = false;
        for _ in 0..10 {
            let candidate = point + step * scale;
            if let Some(candidate_cost) = total_squared_error(observations, &candidate)
                && candidate_cost < cost
            {
                point = candidate;
                cost = candidate_cost;
                improved = true;
                break;
            }
            scale *= 0.5;
        }
        if !improved || step.norm() * scale <= 1e-14 * (1.0 + point.norm()) {
            break;
        }
    }
    point
}

/// Largest angle (degrees) between the rays from any two camera centres to `point`; small
/// angles mean depth is poorly constrained. 0 with fewer than two centres.
pub fn triangulation_angle_deg(point: &Vector3<f64>, centres: &[Point3<f64>]) -> f64 {
    let mut max_angle: f64 = 0.0;
    for (i, a) in centres.iter().enumerate() {
        let ray_a = point - a.coords;
        for b in &centres[i + 1..] {
            let ray_b = point - b.coords;
            // atan2 of |cross| and dot is accurate for both tiny and near-180° angles.
            let angle = ray_a.cross(&ray_b).norm().atan2(ray_a.dot(&ray_b));
            if angle.is_finite() {
                max_angle = max_angle.max(angle);
            }
        }
    }
    max_angle.to_degrees()
}

/// Essential matrix with `x_bᵀ E x_a = 0` for normalised coordinates (see module docs).
pub fn essential_from_poses(pose_a: &Pose, pose_b: &Pose) -> Matrix3<f64> {
    let relative = pose_b.compose(&pose_a.inverse());
    let t = relative.translation;
    let skew = Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0);
    skew * relative.rotation_matrix().into_inner()
}

/// Fundamental matrix with `p_bᵀ F p_a = 0` for homogeneous pixels, from the pinhole part of
/// both cameras (`F = K_b⁻ᵀ E K_a⁻¹`). Exact only for SIMPLE_PINHOLE/PINHOLE; for
/// distorted cameras see the module docs.
pub fn fundamental_from_poses(
    cam_a: &Camera,
    pose_a: &Pose,
    cam_b: &Camera,
    pose_b: &Pose,
) -> Matrix3<f64> {
    let e = essential_from_poses(pose_a, pose_b);
    // Focal lengths are validated positive, so K is always invertible.
    let ka_inv = cam_a
        .calibration_matrix()
        .try_inverse()
        .unwrap_or_else(Matrix3::identity);
    let kb_inv = cam_b
        .calibration_matrix()
        .try_inverse()
        .unwrap_or_else(Matrix3::identity);
    kb_inv.transpose() * e * ka_inv
}

/// Sampson distance (first-order geometric distance to the epipolar constraint, in the
/// units of the inputs) of the match `x_a ↔ x_b` under `f`, with `x_bᵀ F x_a = 0`.
/// Returns `sqrt` of the usual squared Sampson error; infinite when undefined.
pub fn sampson_distance(f: &Matrix3<f64>, x_a: &Point2<f64>, x_b: &Point2<f64>) -> f64 {
    let a = Vector3::new(x_a.x, x_a.y, 1.0);
    let b = Vector3::new(x_b.x, x_b.y, 1.0);
    let fa = f * a;
    let ftb = f.transpose() * b;
    let numerator = b.dot(&fa);
    let denominator = fa.x * fa.x + fa.y * fa.y + ftb.x * ftb.x + ftb.y * ftb.y;
    if denominator > 0.0 {
        numerator.abs() / denominator.sqrt()
    } else {
        f64::INFINITY
    }
}

/// Sampson distance under an essential matrix for rays given as bearings or normalised
/// points (any positive scale; each is projected to `z = 1`). The result is in normalised
/// image units: multiply by [`Camera::mean_focal`] for an approximate pixel distance.
/// Infinite for rays with `z <= 0` (not representable on the image plane).
pub fn sampson_distance_normalized(
    e: &Matrix3<f64>,
    ray_a: &Vector3<f64>,
    ray_b: &Vector3<f64>,
) -> f64 {
    if !(ray_a.z > 0.0 && ray_b.z > 0.0) {
        return f64::INFINITY;
    }
    sampson_distance(
        e,
        &Point2::new(ray_a.x / ray_a.z, ray_a.y / ray_a.z),
        &Point2::new(ray_b.x / ray_b.z, ray_b.y / ray_b.z),
    )
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::rng::Rng;
    use nalgebra::UnitQuaternion;

    /// Cameras on an arc around the origin, all looking at it.
    fn ring_poses(count: usize, radius: f64) -> Vec<Pose> {
        (0..count)
            .map(|k| {
                let yaw = -0.4 + 0.8 * k as f64 / (count.max(2) - 1) as f64;
                let center = Point3::new(radius * yaw.sin(), 0.3 * k as f64, -radius * yaw.cos());
                // Camera z axis points from the centre towards the origin.
                let forward = (-center.coords).normalize();
                let rotation = UnitQuaternion::face_towards(&forward, &Vector3::y()).inverse();
                Pose::from_rotation_and_center(rotation, &center)
            })
            .collect()
    }

    fn cameras() -> (Camera, Camera) {
        (
            Camera::from_colmap("PINHOLE", 1024, 683, &[800.0, 810.0, 512.0, 341.5]).unwrap(),
            Camera::from_colmap(
                "OPENCV",
                640,
                480,
                &[500.0, 505.0, 320.0, 240.0, -0.1, 0.02, 0.001, 0.0005],
            )
            .unwrap(),
        )
    }

    #[test]
    fn ring_cameras_look_at_the_origin() {
        for pose in ring_poses(4, 10.0) {
            let p = pose.transform(&Point3::origin());
            assert!(p.x.abs() < 1e-9 && p.y.abs() < 1e-9 && p.z > 0.0, "{p:?}");
        }
    }

    #[test]
    fn dlt_recovers_exact_points_from_bearings_and_normalised_points() {
        let poses = ring_poses(5, 10.0);
        let mut rng = Rng::new(1);
        for _ in 0..200 {
            let point = Vector3::new(
                rng.uniform(-2.0, 2.0),
                rng.uniform(-2.0, 2.0),
                rng.uniform(-2.0, 2.0),
            );
            let bearings: Vec<(Pose, Vector3<f64>)> = poses
                .iter()
                .map(|p| (*p, p.transform_vector(&point).normalize()))
                .collect();
            let normalised: Vec<(Pose, Vector3<f64>)> = poses
                .iter()
                .map(|p| {
                    let c = p.transform_vector(&point);
                    (*p, c / c.z)
                })
                .collect();
            for obs in [&bearings, &normalised] {
                let x = triangulate_dlt(obs).unwrap();
                assert!((x - point).norm() < 1e-9, "{x:?} vs {point:?}");
            }
            let two = triangulate_dlt(&bearings[..2]).unwrap();
            assert!((two - point).norm() < 1e-9);
        }
    }

    #[test]
    fn dlt_works_far_from_the_origin() {
        let offset = Vector3::new(4.0e5, -3.0e5, 120.0);
        let poses: Vec<Pose> = ring_poses(3, 10.0)
            .iter()
            .map(|p| Pose::from_rotation_and_center(p.rotation, &(p.center() + offset)))
            .collect();
        let point = offset + Vector3::new(0.5, -0.3, 0.2);
        let obs: Vec<(Pose, Vector3<f64>)> = poses
            .iter()
            .map(|p| (*p, p.transform_vector(&point)))
            .collect();
        let x = triangulate_dlt(&obs).unwrap();
        assert!((x - point).norm() < 1e-6, "{x:?}");
    }

    #[test]
    fn dlt_rejects_too_few_views_and_parallel_rays() {
        let poses = ring_poses(2, 10.0);
        let point = Vector3::new(0.1, 0.2, 0.3);
        assert!(triangulate_dlt(&[(poses[0], poses[0].transform_vector(&point))]).is_none());
        // Same direction from two centres separated along it: a point at infinity.
        let a = Pose::identity();
        let b =
            Pose::from_rotation_and_center(UnitQuaternion::identity(), &Point3::new(1.0, 0.0, 0.0));
        let ray = Vector3::z();
        assert!(triangulate_dlt(&[(a, ray), (b, ray)]).is_none());
        assert!(triangulate_dlt(&[(a, Vector3::zeros()), (b, ray)]).is_none());
    }

    #[test]
    fn gauss_newton_reduces_reprojection_error_with_distorted_cameras() {
        let (pinhole, opencv) = cameras();
        let poses = ring_poses(4, 10.0);
        let cams = [&pinhole, &opencv, &pinhole, &opencv];
        let point = Vector3::new(0.4, -0.2, 0.3);
        let mut rng = Rng::new(5);
        let pixels: Vec<Point2<f64>> = poses
            .iter()
            .zip(cams)
            .map(|(p, c)| {
                let px = c.project(&p.transform_vector(&point)).unwrap();
                Point2::new(px.x + rng.uniform(-0.5, 0.5), px.y + rng.uniform(-0.5, 0.5))
            })
            .collect();
        let observations: Vec<PointObservation> = poses
            .iter()
            .zip(cams)
            .zip(&pixels)
            .map(|((pose, camera), pixel)| PointObservation {
                camera,
                pose,
                pixel: *pixel,
            })
            .collect();
        let start = point + Vector3::new(0.3, -0.2, 0.25);
        let refined = refine_point_gauss_newton(&observations, &start, 20);
        let error = |x: &Vector3<f64>| {
            observations
                .iter()
                .map(|o| reprojection_error_px(o.camera, o.pose, x, &o.pixel).unwrap())
                .fold(0.0, f64::max)
        };
        assert!(error(&start) > 10.0);
        assert!(error(&refined) < 1.0, "{}", error(&refined));
        assert!((refined - point).norm() < 0.02, "{refined:?}");

        // Noise-free: converges to the exact point.
        let exact: Vec<PointObservation> = poses
            .iter()
            .zip(cams)
            .map(|(pose, camera)| PointObservation {
                camera,
                pose,
                pixel: camera.project(&pose.transform_vector(&point)).unwrap(),
            })
            .collect();
        let x = refine_point_gauss_newton(&exact, &start, 20);
        assert!((x - point).norm() < 1e-9, "{x:?}");
    }

    #[test]
    fn reprojection_error_is_none_behind_the_camera() {
        let (pinhole, _) = cameras();
        let pose = Pose::identity();
        assert!(
            reprojection_error_px(
                &pinhole,
                &pose,
                &Vector3::new(0.0, 0.0, -1.0),
                &Point2::origin()
            )
            .is_none()
        );
        let e = reprojection_error_px(
            &pinhole,
            &pose,
            &Vector3::new(0.0, 0.0, 1.0),
            &Point2::new(515.0, 345.5),
        )
        .unwrap();
        assert!((e - 5.0).abs() < 1e-12);
    }

    #[test]
    fn triangulation_angle_is_the_largest_pairwise_angle() {
        let point = Vector3::new(0.0, 0.0, 10.0);
        let centres = [
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(10.0, 0.0, 10.0),
            Point3::new(1.0, 0.0, 0.0),
        ];
        assert!((triangulation_angle_deg(&point, &centres) - 90.0).abs() < 1e-9);
        assert!((triangulation_angle_deg(&point, &centres[..1])).abs() < 1e-12);
        let near = triangulation_angle_deg(&point, &[centres[0], centres[2]]);
        assert!((near - 0.1f64.atan().to_degrees()).abs() < 1e-9);
    }

    #[test]
    fn epipolar_constraint_holds_for_true_matches_and_not_for_wrong_ones() {
        let (pinhole, _) = cameras();
        let pinhole_b =
            Camera::from_colmap("SIMPLE_PINHOLE", 640, 480, &[600.0, 320.0, 240.0]).unwrap();
        let poses = ring_poses(2, 10.0);
        let e = essential_from_poses(&poses[0], &poses[1]);
        let f = fundamental_from_poses(&pinhole, &poses[0], &pinhole_b, &poses[1]);
        let mut rng = Rng::new(3);
        for _ in 0..100 {
            let point = Vector3::new(
                rng.uniform(-2.0, 2.0),
                rng.uniform(-2.0, 2.0),
                rng.uniform(-2.0, 2.0),
            );
            let ca = poses[0].transform_vector(&point);
            let cb = poses[1].transform_vector(&point);
            assert!(sampson_distance_normalized(&e, &ca, &cb) < 1e-12);
            assert!(sampson_distance_normalized(&e, &ca.normalize(), &(cb * 3.0)) < 1e-12);
            let pa = pinhole.project(&ca).unwrap();
            let pb = pinhole_b.project(&cb).unwrap();
            assert!(sampson_distance(&f, &pa, &pb) < 1e-8);
            // Moving the second keypoint 5 px off its epipolar line: Sampson spreads the
            // correction over both images, so the distance is at most 5 px but of that order.
            let line = f * Vector3::new(pa.x, pa.y, 1.0);
            let normal = Vector3::new(line.x, line.y, 0.0).normalize();
            let moved = Point2::new(pb.x + 5.0 * normal.x, pb.y + 5.0 * normal.y);
            let d = sampson_distance(&f, &pa, &moved);
            assert!(d <= 5.0 + 1e-9 && d > 2.0, "{d}");
        }
        assert!(
            sampson_distance_normalized(&e, &Vector3::new(0.0, 0.0, -1.0), &Vector3::z())
                .is_infinite()
        );
    }

    #[test]
    fn essential_matrix_has_two_equal_singular_values_and_a_zero() {
        let poses = ring_poses(2, 10.0);
        let e = essential_from_poses(&poses[0], &poses[1]);
        let sv = e.singular_values();
        let mut s: Vec<f64> = sv.iter().copied().collect();
        s.sort_by(f64::total_cmp);
        assert!(s[0].abs() < 1e-9 * s[2]);
        assert!((s[1] - s[2]).abs() < 1e-9 * s[2]);
    }
}
