//! Triangulating tracks with the known poses and keeping only well-constrained points.
//!
//! Per track: linear (DLT) triangulation on undistorted bearings, Gauss-Newton refinement on
//! pixel reprojection errors (full camera model), then the worst observation is dropped while
//! it is behind its camera or reprojects worse than `max_reprojection_px`, re-triangulating
//! from the rest each time. A point is kept when at least `min_views` observations survive and
//! its largest triangulation angle is at least `min_angle_deg`.

use hfloc_core::triangulate::{
    PointObservation, refine_point_gauss_newton, reprojection_error_px, triangulate_dlt,
    triangulation_angle_deg,
};
use nalgebra::{Point2, Point3, Vector3};
use rayon::prelude::*;

use crate::extract::FeatureSet;
use crate::geometry::View;
use crate::tracks::Track;

/// Point acceptance parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TriangulationParams {
    /// Fewest observations of a kept point (at least 2).
    pub min_views: usize,
    /// Largest reprojection error of a kept observation, in pixels.
    pub max_reprojection_px: f64,
    /// Smallest triangulation angle of a kept point, in degrees.
    pub min_angle_deg: f64,
    /// Gauss-Newton iterations per triangulation.
    pub refine_iterations: u32,
}

impl Default for TriangulationParams {
    fn default() -> Self {
        TriangulationParams {
            min_views: 2,
            max_reprojection_px: 4.0,
            min_angle_deg: 1.5,
            refine_iterations: 10,
        }
    }
}

/// A triangulated 3D point with the observations that support it, ascending by image.
#[derive(Debug, Clone, PartialEq)]
pub struct TriangulatedPoint {
    pub xyz: Vector3<f64>,
    pub observations: Vec<(u32, u32)>,
    pub mean_reprojection_px: f64,
    pub angle_deg: f64,
}

/// Why a track produced no point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// Fewer than `min_views` observations survived outlier removal.
    TooFewViews,
    /// The rays are (near-)parallel: DLT has no finite solution.
    Degenerate,
    /// Depth is poorly constrained.
    SmallAngle,
}

/// Counts over all tracks.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TriangulationStats {
    pub tracks: usize,
    pub points: usize,
    pub rejected_too_few_views: usize,
    pub rejected_degenerate: usize,
    pub rejected_small_angle: usize,
    /// Observations dropped for being behind their camera.
    pub dropped_behind: usize,
    /// Observations dropped for their reprojection error.
    pub dropped_reprojection: usize,
}

/// Outcome of one track: the point or the reason, plus dropped observations (behind, reprojection).
#[derive(Debug, Clone, PartialEq)]
pub struct TrackOutcome {
    pub result: Result<TriangulatedPoint, Rejection>,
    pub dropped_behind: usize,
    pub dropped_reprojection: usize,
}

/// Triangulates one track. `keypoints[i]` and `bearings[i]` are image `i`'s keypoints (pixels)
/// and their unit bearings.
pub fn triangulate_track(
    views: &[View],
    keypoints: &[&[[f32; 2]]],
    bearings: &[Vec<Vector3<f64>>],
    track: &Track,
    params: &TriangulationParams,
) -> TrackOutcome {
    let min_views = params.min_views.max(2);
    let mut observations = track.observations.clone();
    let mut outcome = TrackOutcome {
        result: Err(Rejection::TooFewViews),
        dropped_behind: 0,
        dropped_reprojection: 0,
    };
    let pixel_of = |(image, kp): (u32, u32)| -> Point2<f64> {
        let p = keypoints[image as usize][kp as usize];
        Point2::new(f64::from(p[0]), f64::from(p[1]))
    };
    loop {
        if observations.len() < min_views {
            outcome.result = Err(Rejection::TooFewViews);
            return outcome;
        }
        let rays: Vec<_> = observations
            .iter()
            .map(|&(image, kp)| {
                (
                    views[image as usize].pose,
                    bearings[image as usize][kp as usize],
                )
            })
            .collect();
        let Some(initial) = triangulate_dlt(&rays) else {
            outcome.result = Err(Rejection::Degenerate);
            return outcome;
        };
        let pixel_obs: Vec<PointObservation<'_>> = observations
            .iter()
            .map(|&obs| {
                let view = &views[obs.0 as usize];
                PointObservation {
                    camera: &view.camera,
                    pose: &view.pose,
                    pixel: pixel_of(obs),
                }
            })
            .collect();
        let point = refine_point_gauss_newton(&pixel_obs, &initial, params.refine_iterations);
        // Error per observation; infinite when the point is behind that camera.
        let errors: Vec<f64> = pixel_obs
            .iter()
            .map(|o| {
                if o.pose.transform_vector(&point).z > 0.0 {
                    reprojection_error_px(o.camera, o.pose, &point, &o.pixel)
                        .unwrap_or(f64::INFINITY)
                } else {
                    f64::INFINITY
                }
            })
            .collect();
        let (worst, worst_error) = errors
            .iter()
            .copied()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap_or((0, f64::INFINITY));
        if worst_error > params.max_reprojection_px || !worst_error.is_finite() {
            if worst_error.is_finite() {
                outcome.dropped_reprojection += 1;
            } else {
                outcome.dropped_behind += 1;
            }
            observations.remove(worst);
            continue;
        }
        let centres: Vec<Point3<f64>> = observations
            .iter()
            .map(|&(i, _)| views[i as usize].pose.center())
            .collect();
        let angle_deg = triangulation_angle_deg(&point, &centres);
        if angle_deg < params.min_angle_deg {
            outcome.result = Err(Rejection::SmallAngle);
            return outcome;
        }
        let mean_reprojection_px = errors.iter().sum::<f64>() / errors.len() as f64;
        outcome.result = Ok(TriangulatedPoint {
            xyz: point,
            observations,
            mean_reprojection_px,
            angle_deg,
        });
        return outcome;
    }
}

/// Triangulates every track (in parallel on the current rayon pool), keeping accepted points in
/// track order.
pub fn triangulate_tracks(
    views: &[View],
    features: &FeatureSet,
    bearings: &[Vec<Vector3<f64>>],
    tracks: &[Track],
    params: &TriangulationParams,
) -> (Vec<TriangulatedPoint>, TriangulationStats) {
    let keypoints: Vec<&[[f32; 2]]> = features
        .images
        .iter()
        .map(|f| f.keypoints.as_slice())
        .collect();
    let outcomes: Vec<TrackOutcome> = tracks
        .par_iter()
        .map(|track| triangulate_track(views, &keypoints, bearings, track, params))
        .collect();
    let mut stats = TriangulationStats {
        tracks: tracks.len(),
        ..TriangulationStats::default()
    };
    let mut points = Vec::with_capacity(outcomes.len());
    for outcome in outcomes {
        stats.dropped_behind += outcome.dropped_behind;
        stats.dropped_reprojection += outcome.dropped_reprojection;
        match outcome.result {
            Ok(point) => points.push(point),
            Err(Rejection::TooFewViews) => stats.rejected_too_few_views += 1,
            Err(Rejection::Degenerate) => stats.rejected_degenerate += 1,
            Err(Rejection::SmallAngle) => stats.rejected_small_angle += 1,
        }
    }
    stats.points = points.len();
    (points, stats)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use hfloc_core::camera::Camera;
    use hfloc_core::pose::Pose;
    use nalgebra::UnitQuaternion;

    /// Four views on an arc of radius 5 looking at the origin, `step` degrees apart.
    fn views(step: f64) -> Vec<View> {
        let camera =
            Camera::from_colmap("PINHOLE", 800, 600, &[700.0, 700.0, 400.0, 300.0]).unwrap();
        (0..4)
            .map(|k| {
                let a = (k as f64 * step).to_radians();
                let c = Point3::new(5.0 * a.sin(), 0.0, -5.0 * a.cos());
                let rotation =
                    UnitQuaternion::face_towards(&(-c.coords).normalize(), &Vector3::y()).inverse();
                View {
                    camera,
                    pose: Pose::from_rotation_and_center(rotation, &c),
                    scene: 0,
                }
            })
            .collect()
    }

    type Keypoints = Vec<Vec<[f32; 2]>>;
    type Bearings = Vec<Vec<Vector3<f64>>>;

    /// One keypoint per view observing `point`, plus per-view pixel offsets.
    fn observe(
        views: &[View],
        point: &Vector3<f64>,
        offsets: &[[f32; 2]],
    ) -> (Keypoints, Bearings) {
        let keypoints: Vec<Vec<[f32; 2]>> = views
            .iter()
            .zip(offsets)
            .map(|(v, o)| {
                let px = v.camera.project(&v.pose.transform_vector(point)).unwrap();
                vec![[px.x as f32 + o[0], px.y as f32 + o[1]]]
            })
            .collect();
        let bearings = views
            .iter()
            .zip(&keypoints)
            .map(|(v, k)| crate::geometry::bearings(&v.camera, k))
            .collect();
        (keypoints, bearings)
    }

    fn track(n: u32) -> Track {
        Track {
            observations: (0..n).map(|i| (i, 0)).collect(),
        }
    }

    fn run(
        views: &[View],
        keypoints: &[Vec<[f32; 2]>],
        bearings: &[Vec<Vector3<f64>>],
        n: u32,
    ) -> TrackOutcome {
        let kps: Vec<&[[f32; 2]]> = keypoints.iter().map(Vec::as_slice).collect();
        triangulate_track(
            views,
            &kps,
            bearings,
            &track(n),
            &TriangulationParams::default(),
        )
    }

    #[test]
    fn exact_observations_give_the_point() {
        let views = views(10.0);
        let point = Vector3::new(0.3, -0.2, 0.5);
        let (k, b) = observe(&views, &point, &[[0.0; 2]; 4]);
        let outcome = run(&views, &k, &b, 4);
        let p = outcome.result.unwrap();
        assert!((p.xyz - point).norm() < 1e-6, "{:?}", p.xyz);
        assert_eq!(p.observations.len(), 4);
        assert!(p.angle_deg > 25.0 && p.mean_reprojection_px < 1e-3);
    }

    #[test]
    fn a_far_off_observation_is_dropped_and_the_rest_kept() {
        let views = views(10.0);
        let point = Vector3::new(0.3, -0.2, 0.5);
        let (k, b) = observe(
            &views,
            &point,
            &[[0.0; 2], [0.0; 2], [25.0, -18.0], [0.0; 2]],
        );
        let outcome = run(&views, &k, &b, 4);
        assert_eq!(outcome.dropped_reprojection, 1);
        let p = outcome.result.unwrap();
        assert_eq!(p.observations, vec![(0, 0), (1, 0), (3, 0)]);
        assert!((p.xyz - point).norm() < 1e-6);
    }

    #[test]
    fn an_inconsistent_two_view_track_is_rejected() {
        let views = views(10.0);
        let (k, b) = observe(
            &views,
            &Vector3::zeros(),
            &[[0.0; 2], [0.0, 30.0], [0.0; 2], [0.0; 2]],
        );
        assert_eq!(run(&views, &k, &b, 2).result, Err(Rejection::TooFewViews));
    }

    #[test]
    fn a_narrow_baseline_point_is_rejected_for_its_angle() {
        let views = views(0.2);
        let (k, b) = observe(&views, &Vector3::zeros(), &[[0.0; 2]; 4]);
        assert_eq!(run(&views, &k, &b, 4).result, Err(Rejection::SmallAngle));
    }
}
