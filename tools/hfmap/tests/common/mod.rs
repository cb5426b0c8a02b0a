//! A synthetic posed scene for the geometric stages: known 3D points projected into known
//! cameras give keypoints, and each point carries one random descriptor shared (up to noise)
//! by all its observations. Ground truth is kept per keypoint.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use hfloc_core::camera::Camera;
use hfloc_core::pose::Pose;
use hfloc_core::rng::Rng;
use hfmap::{FeatureSet, ImageFeatures, View};
use nalgebra::{Point2, Point3, UnitQuaternion, Vector3};

pub const DIM: usize = 32;

/// Keypoint `k` of image `i` observes `truth[i][k]` (`None` for distractors).
pub struct Scene {
    pub views: Vec<View>,
    pub points: Vec<Vector3<f64>>,
    pub features: FeatureSet,
    pub truth: Vec<Vec<Option<usize>>>,
}

/// A camera at `center` looking at the world origin.
pub fn looking_at_origin(center: Point3<f64>) -> Pose {
    let forward = (-center.coords).normalize();
    let rotation = UnitQuaternion::face_towards(&forward, &Vector3::y()).inverse();
    Pose::from_rotation_and_center(rotation, &center)
}

pub fn pinhole() -> Camera {
    Camera::from_colmap("PINHOLE", 800, 600, &[700.0, 710.0, 400.0, 300.0]).unwrap()
}

pub fn opencv() -> Camera {
    Camera::from_colmap(
        "OPENCV",
        800,
        600,
        &[690.0, 700.0, 405.0, 295.0, -0.08, 0.01, 0.0008, -0.0005],
    )
    .unwrap()
}

fn unit(rng: &mut Rng, dim: usize) -> Vec<f32> {
    let mut v: Vec<f32> = (0..dim).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.iter_mut().for_each(|x| *x /= n);
    v
}

fn noisy(rng: &mut Rng, base: &[f32], noise: f32) -> Vec<f32> {
    let mut v: Vec<f32> = base
        .iter()
        .map(|x| x + noise * rng.uniform(-1.0, 1.0) as f32)
        .collect();
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.iter_mut().for_each(|x| *x /= n);
    v
}

/// `n_cameras` on an arc of radius 5 around the origin (`step_deg` apart, every third camera
/// with lens distortion), `n_points` in a 4 × 3 × 2 box at the origin, `distractors` random
/// keypoints per image. Keypoint order is shuffled per image.
pub fn scene(
    n_cameras: usize,
    step_deg: f64,
    n_points: usize,
    distractors: usize,
    seed: u64,
) -> Scene {
    let mut rng = Rng::new(seed);
    let views: Vec<View> = (0..n_cameras)
        .map(|k| {
            let yaw = (k as f64 - (n_cameras as f64 - 1.0) / 2.0) * step_deg.to_radians();
            let center = Point3::new(5.0 * yaw.sin(), 0.2 * (k % 2) as f64, -5.0 * yaw.cos());
            let camera = if k % 3 == 2 { opencv() } else { pinhole() };
            View {
                camera,
                pose: looking_at_origin(center),
                scene: 0,
            }
        })
        .collect();
    let points: Vec<Vector3<f64>> = (0..n_points)
        .map(|_| {
            Vector3::new(
                rng.uniform(-2.0, 2.0),
                rng.uniform(-1.5, 1.5),
                rng.uniform(-1.0, 1.0),
            )
        })
        .collect();
    let bases: Vec<Vec<f32>> = (0..n_points).map(|_| unit(&mut rng, DIM)).collect();
    let mut images = Vec::new();
    let mut truth = Vec::new();
    for view in &views {
        let mut entries: Vec<([f32; 2], Vec<f32>, Option<usize>)> = Vec::new();
        for (p, point) in points.iter().enumerate() {
            let Some(px) = view.camera.project(&view.pose.transform_vector(point)) else {
                continue;
            };
            if view.camera.contains_pixel(&px) {
                entries.push((
                    [px.x as f32, px.y as f32],
                    noisy(&mut rng, &bases[p], 0.02),
                    Some(p),
                ));
            }
        }
        for _ in 0..distractors {
            let xy = [
                rng.uniform(0.0, 800.0) as f32,
                rng.uniform(0.0, 600.0) as f32,
            ];
            entries.push((xy, unit(&mut rng, DIM), None));
        }
        // Fisher-Yates with the deterministic generator.
        for i in (1..entries.len()).rev() {
            let j = rng.below(i + 1);
            entries.swap(i, j);
        }
        let mut f = ImageFeatures::default();
        let mut t = Vec::new();
        for (xy, desc, id) in entries {
            f.keypoints.push(xy);
            f.descriptors.extend(desc);
            t.push(id);
        }
        f.global = vec![1.0, 0.0];
        images.push(f);
        truth.push(t);
    }
    Scene {
        views,
        points,
        features: FeatureSet {
            dim: DIM,
            global_dim: 2,
            images,
        },
        truth,
    }
}

impl Scene {
    /// Index of the keypoint of image `image` that observes point `point`.
    pub fn keypoint_of(&self, image: usize, point: usize) -> Option<usize> {
        self.truth[image].iter().position(|t| *t == Some(point))
    }

    /// Moves keypoint `kp` of image `image` by `delta` pixels.
    pub fn shift(&mut self, image: usize, kp: usize, delta: [f32; 2]) {
        let k = &mut self.features.images[image].keypoints[kp];
        k[0] += delta[0];
        k[1] += delta[1];
    }

    pub fn pixel(&self, image: usize, kp: usize) -> Point2<f64> {
        let k = self.features.images[image].keypoints[kp];
        Point2::new(f64::from(k[0]), f64::from(k[1]))
    }
}

/// The shared datasets folder (`../shared/datasets` from the repository root), if present.
pub fn dataset(relative: &str) -> Option<std::path::PathBuf> {
    let root = hfloc_testkit::manifest_dir!().join("../../../shared/datasets");
    let dir = root.join(relative);
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("skipping: dataset {} not found", dir.display());
        None
    }
}

/// A file under the repository's `build/` folder (generated models), if present.
pub fn build_file(relative: &str) -> Option<std::path::PathBuf> {
    let path = hfloc_testkit::manifest_dir!()
        .join("../../build")
        .join(relative);
    if path.is_file() {
        Some(path)
    } else {
        eprintln!(
            "skipping: {} not found (generate it with tools/model)",
            path.display()
        );
        None
    }
}
