//! Which reference images to match: covisible by pose, and similar by global descriptor.
//!
//! There are no 3D points before matching, so covisibility by pose needs a scene depth from
//! the poses alone. The rule (see the README for the reasoning):
//!
//! 1. **Scene depth of a camera.** For every other camera of the scene whose optical axis is
//!    not near-parallel to this one's (≥ [`MIN_CONVERGENCE_DEG`]), take the closest approach
//!    of the two axes; if it lies in front of both cameras, its distance along this axis is one
//!    depth estimate. The camera's depth is their median. Cameras with no converging partner
//!    take the scene's median depth, and a scene with no converging pair at all takes
//!    [`FALLBACK_DEPTH_BASELINES`] times the median nearest-neighbour baseline (or 1 when all
//!    centres coincide: for a purely rotating camera, overlap does not depend on depth).
//! 2. **Frustum overlap.** A 5 × 5 grid of pixels of camera `a`, back-projected to 0.5×, 1× and
//!    2× its depth (75 samples), is projected into camera `b`; the overlap `a → b` is the
//!    fraction that lands inside `b`'s image in front of it.
//! 3. A pair is **covisible by pose** when the angle between the viewing directions is at most
//!    `max_view_angle_deg` and the overlap in either direction is at least `min_overlap`.
//!
//! Retrieval adds, for every image, its `retrieval_top_k` most similar references of the same
//! scene by global descriptor (cosine similarity). Images of different scenes are never paired:
//! their poses live in unrelated world frames.

use hfloc_core::pose::Pose;
use nalgebra::{Point2, Point3, Vector3};

use crate::geometry::View;

/// Axes closer to parallel than this give no usable closest approach.
pub const MIN_CONVERGENCE_DEG: f64 = 2.0;
/// Depth, in median nearest-neighbour baselines, assumed when no two axes converge.
pub const FALLBACK_DEPTH_BASELINES: f64 = 10.0;
/// Frustum samples per image side, and the depth multiples they are placed at.
const GRID: usize = 5;
const DEPTH_FACTORS: [f64; 3] = [0.5, 1.0, 2.0];

/// Pair selection parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PairParams {
    /// Largest angle between two viewing directions for a pose pair.
    pub max_view_angle_deg: f64,
    /// Smallest frustum overlap (in the better direction) for a pose pair, in `[0, 1]`.
    pub min_overlap: f64,
    /// Most similar references per image by global descriptor; 0 disables retrieval pairs.
    pub retrieval_top_k: usize,
}

impl Default for PairParams {
    fn default() -> Self {
        PairParams {
            max_view_angle_deg: 60.0,
            min_overlap: 0.3,
            retrieval_top_k: 5,
        }
    }
}

/// Two images to match, `a < b`, and why they were chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct ImagePair {
    pub a: u32,
    pub b: u32,
    pub by_pose: bool,
    pub by_retrieval: bool,
}

/// Closest approach of two optical axes: depths `(s, t)` along `a`'s and `b`'s axes, or
/// `None` when the axes are near-parallel.
pub fn axes_closest_approach(a: &Pose, b: &Pose) -> Option<(f64, f64)> {
    let (da, db) = (a.viewing_direction(), b.viewing_direction());
    let cos = da.dot(&db).clamp(-1.0, 1.0);
    if cos.acos().to_degrees() < MIN_CONVERGENCE_DEG {
        return None;
    }
    let w = a.center() - b.center();
    let (d, e) = (da.dot(&w), db.dot(&w));
    let denominator = 1.0 - cos * cos;
    Some(((cos * e - d) / denominator, (e - cos * d) / denominator))
}

/// Angle in degrees between two cameras' viewing directions.
pub fn view_angle_deg(a: &Pose, b: &Pose) -> f64 {
    a.viewing_direction()
        .dot(&b.viewing_direction())
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

fn median(values: &mut [f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let mid = values.len() / 2;
    Some(if values.len().is_multiple_of(2) {
        0.5 * (values[mid - 1] + values[mid])
    } else {
        values[mid]
    })
}

/// Scene depth of every view along its optical axis (rule 1 of the module docs).
pub fn scene_depths(views: &[View]) -> Vec<f64> {
    let mut depths: Vec<Option<f64>> = views
        .iter()
        .enumerate()
        .map(|(i, view)| {
            let mut estimates: Vec<f64> = views
                .iter()
                .enumerate()
                .filter(|(j, other)| *j != i && other.scene == view.scene)
                .filter_map(|(_, other)| axes_closest_approach(&view.pose, &other.pose))
                .filter(|&(s, t)| s > 0.0 && t > 0.0)
                .map(|(s, _)| s)
                .collect();
            median(&mut estimates)
        })
        .collect();
    let scenes: Vec<u32> = {
        let mut s: Vec<u32> = views.iter().map(|v| v.scene).collect();
        s.sort_unstable();
        s.dedup();
        s
    };
    for scene in scenes {
        let members: Vec<usize> = (0..views.len())
            .filter(|&i| views[i].scene == scene)
            .collect();
        let mut known: Vec<f64> = members.iter().filter_map(|&i| depths[i]).collect();
        let fallback = median(&mut known).or_else(|| {
            let mut nearest: Vec<f64> = members
                .iter()
                .filter_map(|&i| {
                    members
                        .iter()
                        .filter(|&&j| j != i)
                        .map(|&j| (views[i].pose.center() - views[j].pose.center()).norm())
                        .filter(|d| *d > 0.0)
                        .min_by(f64::total_cmp)
                })
                .collect();
            // All centres coincide (a rotating camera): overlap does not depend on depth.
            Some(median(&mut nearest).map_or(1.0, |b| b * FALLBACK_DEPTH_BASELINES))
        });
        for &i in &members {
            if depths[i].is_none() {
                depths[i] = fallback;
            }
        }
    }
    depths.into_iter().map(|d| d.unwrap_or(1.0)).collect()
}

/// Fraction of `from`'s frustum samples at `depth` that `to` sees (rule 2).
pub fn frustum_overlap(from: &View, depth: f64, to: &View) -> f64 {
    let camera_to_world = from.pose.inverse();
    let (w, h) = (f64::from(from.camera.width), f64::from(from.camera.height));
    let mut seen = 0usize;
    let mut total = 0usize;
    for v in 0..GRID {
        for u in 0..GRID {
            let pixel = Point2::new(
                (u as f64 + 0.5) / GRID as f64 * w,
                (v as f64 + 0.5) / GRID as f64 * h,
            );
            let n = from.camera.pixel_to_normalized(&pixel);
            for factor in DEPTH_FACTORS {
                total += 1;
                let z = depth * factor;
                let world = camera_to_world.transform(&Point3::new(n.x * z, n.y * z, z));
                let p_to: Vector3<f64> = to.pose.transform(&world).coords;
                if let Some(px) = to.camera.project(&p_to)
                    && to.camera.contains_pixel(&px)
                {
                    seen += 1;
                }
            }
        }
    }
    seen as f64 / total as f64
}

/// Whether two views are covisible by pose (rule 3), given their scene depths.
pub fn covisible_by_pose(
    a: &View,
    depth_a: f64,
    b: &View,
    depth_b: f64,
    params: &PairParams,
) -> bool {
    a.scene == b.scene
        && view_angle_deg(&a.pose, &b.pose) <= params.max_view_angle_deg
        && frustum_overlap(a, depth_a, b).max(frustum_overlap(b, depth_b, a)) >= params.min_overlap
}

/// All pose pairs `(a, b)`, `a < b`.
pub fn pose_pairs(views: &[View], params: &PairParams) -> Vec<(u32, u32)> {
    let depths = scene_depths(views);
    let mut pairs = Vec::new();
    for a in 0..views.len() {
        for b in a + 1..views.len() {
            if covisible_by_pose(&views[a], depths[a], &views[b], depths[b], params) {
                pairs.push((a as u32, b as u32));
            }
        }
    }
    pairs
}

/// For every image, its `k` most similar other images of the same scene by cosine similarity
/// of global descriptors (`views.len() × dim`, row-major); ties keep the lower index.
/// Returned as `(a, b)` with `a < b`, sorted, without duplicates.
pub fn retrieval_pairs(views: &[View], globals: &[f32], dim: usize, k: usize) -> Vec<(u32, u32)> {
    if k == 0 || dim == 0 || globals.len() != views.len() * dim {
        return Vec::new();
    }
    let normalised: Vec<Vec<f32>> = globals
        .chunks_exact(dim)
        .map(|row| {
            let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            let inv = if norm > 0.0 && norm.is_finite() {
                1.0 / norm
            } else {
                0.0
            };
            row.iter().map(|v| v * inv).collect()
        })
        .collect();
    let mut pairs = Vec::new();
    for (i, row) in normalised.iter().enumerate() {
        let mut scored: Vec<(f32, usize)> = normalised
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != i && views[*j].scene == views[i].scene)
            .map(|(j, other)| {
                let score: f32 = row.iter().zip(other).map(|(a, b)| a * b).sum();
                (
                    if score.is_nan() {
                        f32::NEG_INFINITY
                    } else {
                        score
                    },
                    j,
                )
            })
            .collect();
        scored.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
        for &(_, j) in scored.iter().take(k) {
            pairs.push(((i.min(j)) as u32, (i.max(j)) as u32));
        }
    }
    pairs.sort_unstable();
    pairs.dedup();
    pairs
}

/// The union of pose and retrieval pairs, sorted by `(a, b)`.
pub fn select_pairs(
    views: &[View],
    globals: Option<(&[f32], usize)>,
    params: &PairParams,
) -> Vec<ImagePair> {
    let by_pose = pose_pairs(views, params);
    let by_retrieval = match globals {
        Some((g, dim)) => retrieval_pairs(views, g, dim, params.retrieval_top_k),
        None => Vec::new(),
    };
    let mut all: Vec<(u32, u32)> = by_pose.iter().chain(&by_retrieval).copied().collect();
    all.sort_unstable();
    all.dedup();
    all.into_iter()
        .map(|(a, b)| ImagePair {
            a,
            b,
            by_pose: by_pose.binary_search(&(a, b)).is_ok(),
            by_retrieval: by_retrieval.binary_search(&(a, b)).is_ok(),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use hfloc_core::camera::Camera;
    use nalgebra::UnitQuaternion;

    fn camera() -> Camera {
        Camera::from_colmap("PINHOLE", 640, 480, &[500.0, 500.0, 320.0, 240.0]).unwrap()
    }

    /// A view at `center` looking at `target`.
    fn view(center: [f64; 3], target: [f64; 3], scene: u32) -> View {
        let c = Point3::from(center);
        let forward = (Point3::from(target) - c).normalize();
        let rotation = UnitQuaternion::face_towards(&forward, &Vector3::y()).inverse();
        View {
            camera: camera(),
            pose: Pose::from_rotation_and_center(rotation, &c),
            scene,
        }
    }

    /// Views on a circle of radius 4 around the origin, `step` degrees apart.
    fn ring(n: usize, step: f64) -> Vec<View> {
        (0..n)
            .map(|k| {
                let a = (k as f64 * step).to_radians();
                view([4.0 * a.sin(), 0.0, -4.0 * a.cos()], [0.0; 3], 0)
            })
            .collect()
    }

    #[test]
    fn converging_axes_meet_at_the_common_target() {
        let views = ring(2, 30.0);
        let (s, t) = axes_closest_approach(&views[0].pose, &views[1].pose).unwrap();
        assert!((s - 4.0).abs() < 1e-9 && (t - 4.0).abs() < 1e-9, "{s} {t}");
        let depths = scene_depths(&views);
        assert!((depths[0] - 4.0).abs() < 1e-9);
    }

    #[test]
    fn parallel_axes_have_no_closest_approach_and_fall_back_to_baselines() {
        let views = vec![
            view([0.0, 0.0, 0.0], [0.0, 0.0, 10.0], 0),
            view([1.0, 0.0, 0.0], [1.0, 0.0, 10.0], 0),
        ];
        assert!(axes_closest_approach(&views[0].pose, &views[1].pose).is_none());
        let depths = scene_depths(&views);
        assert!(
            (depths[0] - FALLBACK_DEPTH_BASELINES).abs() < 1e-9,
            "{depths:?}"
        );
        // Sideways by a tenth of the depth: the frustums overlap almost entirely.
        assert!(covisible_by_pose(
            &views[0],
            10.0,
            &views[1],
            10.0,
            &PairParams::default()
        ));
    }

    #[test]
    fn identical_views_overlap_fully() {
        let v = ring(1, 0.0)[0];
        assert_eq!(frustum_overlap(&v, 4.0, &v), 1.0);
    }

    #[test]
    fn ring_neighbours_pair_and_opposite_views_do_not() {
        let views = ring(14, 25.0);
        let pairs = pose_pairs(&views, &PairParams::default());
        assert!(pairs.contains(&(0, 1)) && pairs.contains(&(0, 2)) && pairs.contains(&(0, 13)));
        // 75° apart exceeds the view angle; 175° apart the views share the target (their
        // frustums overlap) yet look at its opposite faces.
        assert!(!pairs.contains(&(0, 3)) && !pairs.contains(&(0, 7)));
    }

    #[test]
    fn views_looking_away_from_each_other_are_not_covisible() {
        let a = view([0.0, 0.0, 0.0], [0.0, 0.0, 10.0], 0);
        let b = view([0.0, 0.0, -1.0], [0.0, 0.0, -10.0], 0);
        assert!(!covisible_by_pose(
            &a,
            10.0,
            &b,
            10.0,
            &PairParams {
                max_view_angle_deg: 180.0,
                ..PairParams::default()
            }
        ));
    }

    #[test]
    fn images_of_different_scenes_are_never_paired() {
        let mut views = ring(3, 20.0);
        views[1].scene = 1;
        let globals = vec![1.0, 0.0, 1.0, 0.0, 1.0, 0.0];
        let pairs = select_pairs(&views, Some((&globals, 2)), &PairParams::default());
        assert_eq!(
            pairs.iter().map(|p| (p.a, p.b)).collect::<Vec<_>>(),
            vec![(0, 2)]
        );
    }

    #[test]
    fn retrieval_pairs_take_the_most_similar_images() {
        // Images 0 and 2 are near-identical; image 1 is orthogonal to both.
        let views = vec![view([0.0; 3], [0.0, 0.0, 1.0], 0); 3];
        let globals = vec![1.0, 0.0, 0.0, 1.0, 0.9, 0.1];
        assert_eq!(
            retrieval_pairs(&views, &globals, 2, 1),
            vec![(0, 2), (1, 2)]
        );
        let pairs = select_pairs(
            &views,
            Some((&globals, 2)),
            &PairParams {
                retrieval_top_k: 1,
                ..PairParams::default()
            },
        );
        let p02 = pairs.iter().find(|p| (p.a, p.b) == (0, 2)).unwrap();
        assert!(p02.by_pose && p02.by_retrieval);
    }
}
