//! Shared fixtures of the criterion benches (see BENCHMARKS.md).
//!
//! Benches are not tests: a group whose model or data file is missing is skipped with a line
//! on stderr, never failed. Under plain `cargo test` criterion runs every bench once as a
//! smoke test; the scaling groups then use only their smallest size (see [`sizes`]), so the
//! whole suite stays a few seconds in CI. `--bench` measures everything.
//!
//! Paths are relative to the repository root, or to `$HFLOC_ROOT` when set (a board that got
//! the binaries, models and maps from `benches/run_on_board.sh` has no checkout).

use std::fmt::Display;
use std::path::PathBuf;
use std::time::Duration;

use criterion::Criterion;
use half::f16;
use hfloc_core::camera::{Camera, CameraError};
use hfloc_core::pose::{Pose, PoseError};
use hfloc_core::rng::Rng;
use hfloc_map::map::{
    BuildParams, DescriptorEncoding, MapCamera, MapData, MapImage, ObsDescriptors,
};
use hfloc_map::{ColmapError, MapError};
use hfloc_net::{GrayImage, NetError, load_gray};
use nalgebra::{Point2, Point3, UnitQuaternion, Vector3};

/// Why a fixture could not be built; the bench prints it and skips the group.
#[derive(Debug, thiserror::Error)]
pub enum FixtureError {
    #[error("{path}: missing (build it first, see BENCHMARKS.md)")]
    Missing { path: PathBuf },
    #[error(transparent)]
    Net(#[from] NetError),
    #[error(transparent)]
    Map(#[from] MapError),
    #[error(transparent)]
    Colmap(#[from] ColmapError),
    #[error(transparent)]
    Camera(#[from] CameraError),
    #[error(transparent)]
    Pose(#[from] PoseError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{0}")]
    Invalid(String),
}

/// Repository root, or `$HFLOC_ROOT`.
pub fn root() -> PathBuf {
    match std::env::var_os("HFLOC_ROOT") {
        Some(dir) => PathBuf::from(dir),
        None => hfloc_testkit::manifest_dir!().join(".."),
    }
}

/// `root()/relative` if it is a file, else a [`FixtureError::Missing`].
pub fn existing(relative: &str) -> Result<PathBuf, FixtureError> {
    let path = root().join(relative);
    if path.is_file() {
        Ok(path)
    } else {
        Err(FixtureError::Missing { path })
    }
}

/// Says on stderr that `group` is skipped and why (benches never fail on missing inputs).
pub fn skip(group: &str, why: impl Display) {
    eprintln!("skipping bench group {group}: {why}");
}

/// Whether criterion measures (`--bench` without `--test`), as opposed to the smoke run of
/// plain `cargo test`. Mirrors criterion's own decision.
pub fn measuring() -> bool {
    let args: Vec<String> = std::env::args().collect();
    args.iter().any(|a| a == "--bench") && !args.iter().any(|a| a == "--test")
}

/// `HFLOC_BENCH_LARGE=1`: also the sizes that take minutes (1 GB maps, DISK at 640x480).
pub fn large() -> bool {
    std::env::var("HFLOC_BENCH_LARGE").is_ok_and(|v| v == "1")
}

/// The sizes of a scaling group to run: all of them when measuring, only the first (the
/// smallest) in the smoke run, where the code path, not the number, is what matters.
pub fn sizes<T>(all: &[T]) -> &[T] {
    if measuring() {
        all
    } else {
        &all[..all.len().min(1)]
    }
}

/// Short measurements: the machine is shared and noisy, and medians of 10 samples are what
/// BENCHMARKS.md reports. Command-line flags (`--sample-size`, `--measurement-time`) still win.
pub fn criterion() -> Criterion {
    Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(3))
        .configure_from_args()
}

/// Where criterion writes its reports (`$CRITERION_HOME`, else `<root>/target/criterion`):
/// benches that print extra tables (the frame bench's per-stage medians) write them there
/// too, so a board run collects them with the rest.
pub fn report_dir() -> PathBuf {
    match std::env::var_os("CRITERION_HOME") {
        Some(dir) => PathBuf::from(dir),
        None => match std::env::var_os("CARGO_TARGET_DIR") {
            Some(dir) => PathBuf::from(dir).join("criterion"),
            None => root().join("target/criterion"),
        },
    }
}

/// L2-normalises `v` in place (left as is when it is all zeros).
pub fn normalise(v: &mut [f32]) {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm > 0.0 {
        v.iter_mut().for_each(|x| *x /= norm);
    }
}

/// `rows × dim` random unit vectors.
pub fn unit_rows(rng: &mut Rng, rows: usize, dim: usize) -> Vec<f32> {
    let mut data: Vec<f32> = (0..rows * dim)
        .map(|_| rng.uniform(-1.0, 1.0) as f32)
        .collect();
    data.chunks_exact_mut(dim).for_each(normalise);
    data
}

pub fn to_f16(values: &[f32]) -> Vec<f16> {
    values.iter().copied().map(f16::from_f32).collect()
}

/// Symmetric int8 quantisation with one scale for the whole array, as maps store it.
pub fn quantise_i8(values: &[f32]) -> (Vec<i8>, f32) {
    let max = values.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let scale = if max > 0.0 { max / 127.0 } else { 1.0 };
    let data = values
        .iter()
        .map(|v| (v / scale).round().clamp(-127.0, 127.0) as i8)
        .collect();
    (data, scale)
}

/// Database observations with landmark structure, and queries that have true matches in it.
#[derive(Debug, Clone)]
pub struct Observations {
    pub dim: usize,
    /// `rows × dim` unit rows: each point's observations are noisy copies of one descriptor.
    pub db: Vec<f32>,
    /// 3D point of each row.
    pub db_point: Vec<u32>,
    /// `queries × dim` unit rows, each a noisy copy of a random point's descriptor.
    pub queries: Vec<f32>,
}

/// `rows` observations of `rows / track` points (`track` observations per point, as in a
/// map built from overlapping references) and `queries` query descriptors.
pub fn observations(
    rows: usize,
    dim: usize,
    track: usize,
    queries: usize,
    seed: u64,
) -> Observations {
    let mut rng = Rng::new(seed);
    let n_points = rows.div_ceil(track.max(1)).max(1);
    let centres = unit_rows(&mut rng, n_points, dim);
    let noisy = |rng: &mut Rng, point: usize, noise: f64| {
        let mut row: Vec<f32> = centres[point * dim..(point + 1) * dim]
            .iter()
            .map(|&c| c + (noise * rng.uniform(-1.0, 1.0)) as f32)
            .collect();
        normalise(&mut row);
        row
    };
    let mut db = Vec::with_capacity(rows * dim);
    let mut db_point = Vec::with_capacity(rows);
    for r in 0..rows {
        let point = r % n_points;
        db.extend(noisy(&mut rng, point, 0.05));
        db_point.push(point as u32);
    }
    let mut query = Vec::with_capacity(queries * dim);
    for _ in 0..queries {
        let point = rng.below(n_points);
        query.extend(noisy(&mut rng, point, 0.08));
    }
    Observations {
        dim,
        db,
        db_point,
        queries: query,
    }
}

/// The Strecha fountain-P11 camera (PINHOLE, from its cameras.txt).
pub fn fountain_camera() -> Result<Camera, FixtureError> {
    Ok(Camera::from_colmap(
        "PINHOLE",
        1024,
        683,
        &[919.826667, 921.836562, 506.563333, 335.433950],
    )?)
}

/// 2D-3D correspondences seen by a known camera, a fraction of them outliers.
#[derive(Debug, Clone)]
pub struct PnpScene {
    pub camera: Camera,
    /// World-to-camera ground truth.
    pub truth: Pose,
    pub keypoints: Vec<[f32; 2]>,
    pub points: Vec<[f32; 3]>,
    pub inlier: Vec<bool>,
}

/// `count` correspondences for the fountain camera: points 3–15 m in front of it, inliers
/// projected with ±1 px uniform noise, outliers paired with a uniformly random pixel.
pub fn pnp_scene(count: usize, outlier_ratio: f64, seed: u64) -> Result<PnpScene, FixtureError> {
    let camera = fountain_camera()?;
    let truth = Pose::from_rotation_and_center(
        UnitQuaternion::from_euler_angles(0.1, 0.5, -0.3),
        &Point3::new(2.0, 0.0, -7.0),
    );
    let inverse = truth.inverse();
    let mut rng = Rng::new(seed);
    let (w, h) = (f64::from(camera.width), f64::from(camera.height));
    let mut scene = PnpScene {
        camera,
        truth,
        keypoints: Vec::with_capacity(count),
        points: Vec::with_capacity(count),
        inlier: Vec::with_capacity(count),
    };
    while scene.keypoints.len() < count {
        let pixel = Point2::new(rng.uniform(0.0, w), rng.uniform(0.0, h));
        let p_cam = camera.pixel_to_bearing(&pixel) * rng.uniform(3.0, 15.0);
        let world = inverse.transform_vector(&p_cam);
        let outlier = rng.next_f64() < outlier_ratio;
        let px = if outlier {
            Point2::new(rng.uniform(0.0, w), rng.uniform(0.0, h))
        } else {
            let Some(px) = camera.project(&p_cam) else {
                continue;
            };
            Point2::new(px.x + rng.uniform(-1.0, 1.0), px.y + rng.uniform(-1.0, 1.0))
        };
        scene.keypoints.push([px.x as f32, px.y as f32]);
        scene
            .points
            .push([world.x as f32, world.y as f32, world.z as f32]);
        scene.inlier.push(!outlier);
    }
    Ok(scene)
}

/// A Strecha query image with its ground truth.
#[derive(Debug, Clone)]
pub struct StrechaQuery {
    pub name: String,
    pub image: GrayImage,
    pub camera: Camera,
    /// World-to-camera ground truth from the dataset's images.txt.
    pub pose: Pose,
}

/// The first query of fountain-P11 (`maps/fountain-P11/queries.txt`).
pub fn strecha_query() -> Result<StrechaQuery, FixtureError> {
    scene_query("fountain-P11")
}

/// The folder of dataset `scene`: `maps/<scene>` in the repository, else
/// `../shared/datasets/<group>/<scene>` beside it.
pub fn scene_dir(scene: &str) -> Option<PathBuf> {
    let local = root().join("maps").join(scene);
    if local.join("queries.txt").is_file() {
        return Some(local);
    }
    let shared = root().join("../shared/datasets");
    std::fs::read_dir(&shared)
        .ok()?
        .filter_map(Result::ok)
        .map(|group| group.path().join(scene))
        .find(|dir| dir.join("queries.txt").is_file())
}

/// The first query of dataset `scene` (see [`scene_dir`]) with its ground truth.
pub fn scene_query(scene: &str) -> Result<StrechaQuery, FixtureError> {
    let dir = scene_dir(scene).ok_or_else(|| FixtureError::Missing {
        path: root().join("maps").join(scene),
    })?;
    let queries = dir.join("queries.txt");
    let names = hfloc_map::read_name_list(&queries)?;
    let name = names
        .into_iter()
        .next()
        .ok_or_else(|| FixtureError::Invalid(format!("{}: lists no query", queries.display())))?;
    let model = hfloc_map::read_model(&dir)?;
    let entry = model
        .image_by_name(&name)
        .ok_or_else(|| FixtureError::Invalid(format!("{}: no image {name}", dir.display())))?;
    let colmap_camera = model.camera_of(entry).ok_or_else(|| {
        FixtureError::Invalid(format!("{}: image {name} has no camera", dir.display()))
    })?;
    let camera = Camera::from_colmap(
        &colmap_camera.model,
        colmap_camera.width,
        colmap_camera.height,
        &colmap_camera.params,
    )?;
    let pose = Pose::from_colmap(entry.qvec, entry.tvec)?;
    let image = load_gray(&dir.join("images").join(&name))?;
    Ok(StrechaQuery {
        name,
        image,
        camera,
        pose,
    })
}

/// One reference image of a map under construction.
#[derive(Debug, Clone, Default)]
pub struct ImageObservations {
    pub name: String,
    pub qvec: [f64; 4],
    pub tvec: [f64; 3],
    pub points: Vec<u32>,
    pub xy: Vec<[f32; 2]>,
    /// `points.len() × dim` descriptor rows (f32, encoded by [`assemble_map`]).
    pub descriptors: Vec<f32>,
}

/// Everything but the observations of a map under construction.
#[derive(Debug, Clone)]
pub struct MapShapeSpec {
    pub input_width: u32,
    pub input_height: u32,
    pub dim: usize,
    pub camera: MapCamera,
    pub pca_mean: Vec<f32>,
    /// `k × G` rows.
    pub pca_basis: Vec<f32>,
    /// PCA-reduced global descriptor of each image, `n_images × k`.
    pub globals: Vec<f32>,
    pub points_xyz: Vec<[f32; 3]>,
    pub encoding: DescriptorEncoding,
}

/// Builds a [`MapData`] satisfying every invariant (point → image CSR included) from
/// per-image observations.
pub fn assemble_map(
    spec: MapShapeSpec,
    images: &[ImageObservations],
) -> Result<MapData, FixtureError> {
    let global_dim = spec.pca_mean.len();
    let reduced = spec.pca_basis.len().checked_div(global_dim).unwrap_or(0);
    let n_points = spec.points_xyz.len();
    let mut point_images: Vec<Vec<u32>> = vec![Vec::new(); n_points];
    let mut map_images = Vec::with_capacity(images.len());
    let (mut obs_point, mut obs_xy, mut desc) = (Vec::new(), Vec::new(), Vec::new());
    for (index, image) in images.iter().enumerate() {
        if image.xy.len() != image.points.len()
            || image.descriptors.len() != image.points.len() * spec.dim
        {
            return Err(FixtureError::Invalid(format!(
                "image {}: observation arrays disagree",
                image.name
            )));
        }
        let start = obs_point.len() as u32;
        for &point in &image.points {
            let list = point_images.get_mut(point as usize).ok_or_else(|| {
                FixtureError::Invalid(format!("image {}: point {point} out of range", image.name))
            })?;
            if list.last() != Some(&(index as u32)) {
                list.push(index as u32);
            }
        }
        obs_point.extend_from_slice(&image.points);
        obs_xy.extend_from_slice(&image.xy);
        desc.extend_from_slice(&image.descriptors);
        map_images.push(MapImage {
            name: image.name.clone(),
            camera: 0,
            qvec: image.qvec,
            tvec: image.tvec,
            obs_start: start,
            obs_end: obs_point.len() as u32,
        });
    }
    let mut offsets = Vec::with_capacity(n_points + 1);
    offsets.push(0u32);
    let mut indices = Vec::new();
    for list in &point_images {
        indices.extend_from_slice(list);
        offsets.push(indices.len() as u32);
    }
    let obs_desc = match spec.encoding {
        DescriptorEncoding::F16 => ObsDescriptors::F16(to_f16(&desc)),
        DescriptorEncoding::I8 => {
            let (data, scale) = quantise_i8(&desc);
            ObsDescriptors::I8 { data, scale }
        }
    };
    Ok(MapData {
        params: BuildParams {
            model_name: "hfloc-benches synthetic".into(),
            model_xxh3: 0,
            global_model_xxh3: 0,
            input_width: spec.input_width,
            input_height: spec.input_height,
            global_input_width: spec.input_width,
            global_input_height: spec.input_height,
            detector: hfloc_map::map::DetectorParams {
                nms_radius: 4,
                max_keypoints: 2000,
                threshold: 0.005,
                border: 4,
                subpixel: false,
                exposure_target: 0.0,
            },
            local_desc_dim: spec.dim as u32,
            global_desc_dim: global_dim as u32,
            reduced_global_dim: reduced as u32,
            tool_version: concat!("hfloc-benches ", env!("CARGO_PKG_VERSION")).into(),
        },
        cameras: vec![spec.camera],
        images: map_images,
        pca_mean: spec.pca_mean,
        pca_basis: spec.pca_basis,
        global_descriptors: to_f16(&spec.globals),
        points_xyz: spec.points_xyz,
        point_image_offsets: offsets,
        point_image_indices: indices,
        obs_point,
        obs_xy,
        obs_stand_in: Vec::new(),
        obs_desc,
    })
}

/// The fountain camera as a map camera.
pub fn fountain_map_camera() -> MapCamera {
    MapCamera {
        model: "PINHOLE".into(),
        width: 1024,
        height: 683,
        params: vec![919.826667, 921.836562, 506.563333, 335.433950],
    }
}

/// Distractor references: `count` images of `per_image` random observations each, over a
/// pool of points starting at `first_point`, consecutive images sharing most points (a
/// path), poses spread along x. Their descriptors match nothing a real frame produces.
pub fn distractor_images(
    count: usize,
    per_image: usize,
    first_point: u32,
    n_points: u32,
    dim: usize,
    rng: &mut Rng,
) -> Vec<ImageObservations> {
    (0..count)
        .map(|i| {
            let points: Vec<u32> = (0..per_image)
                .map(|j| first_point + ((i * 97 + j) % n_points as usize) as u32)
                .collect();
            ImageObservations {
                name: format!("distractor{i:03}.jpg"),
                qvec: [1.0, 0.0, 0.0, 0.0],
                tvec: [i as f64 * 0.5, 0.0, 0.0],
                xy: (0..per_image)
                    .map(|_| {
                        [
                            rng.uniform(0.0, 1024.0) as f32,
                            rng.uniform(0.0, 683.0) as f32,
                        ]
                    })
                    .collect(),
                descriptors: unit_rows(rng, per_image, dim),
                points,
            }
        })
        .collect()
}

/// A random PCA (zero mean, `reduced` unit rows of `global_dim`).
pub fn random_pca(global_dim: usize, reduced: usize, rng: &mut Rng) -> (Vec<f32>, Vec<f32>) {
    (vec![0.0; global_dim], unit_rows(rng, reduced, global_dim))
}

/// Back-projects `pixel` seen from world-to-camera `pose` to a world point at `depth`.
pub fn back_project(camera: &Camera, pose: &Pose, pixel: [f32; 2], depth: f64) -> [f32; 3] {
    let bearing = camera.pixel_to_bearing(&Point2::new(f64::from(pixel[0]), f64::from(pixel[1])));
    let p_cam: Vector3<f64> = bearing / bearing.z.max(1e-9) * depth;
    let world = pose.inverse().transform_vector(&p_cam);
    [world.x as f32, world.y as f32, world.z as f32]
}

/// Median of `values` (sorted in place); NaN when empty.
pub fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(f64::total_cmp);
    let mid = values.len() / 2;
    if values.len() % 2 == 1 {
        values[mid]
    } else {
        0.5 * (values[mid - 1] + values[mid])
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    #[test]
    fn observations_queries_find_their_point_first() {
        let obs = observations(400, 32, 4, 20, 3);
        for q in obs.queries.chunks_exact(32) {
            let best = obs
                .db
                .chunks_exact(32)
                .map(|r| r.iter().zip(q).map(|(a, b)| a * b).sum::<f32>())
                .fold(f32::NEG_INFINITY, f32::max);
            assert!(best > 0.9, "{best}");
        }
        assert_eq!(obs.db_point.len(), 400);
    }

    #[test]
    fn pnp_scene_inliers_reproject_within_a_pixel_and_a_half() {
        let s = pnp_scene(200, 0.3, 1).unwrap();
        for ((k, p), inlier) in s.keypoints.iter().zip(&s.points).zip(&s.inlier) {
            if *inlier {
                let world = Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                let px = s.camera.project(&s.truth.transform(&world).coords).unwrap();
                assert!((px - Point2::new(f64::from(k[0]), f64::from(k[1]))).norm() < 1.5);
            }
        }
        let outliers = s.inlier.iter().filter(|i| !**i).count();
        assert!((30..100).contains(&outliers), "{outliers}");
    }

    #[test]
    fn assembled_maps_pass_validation() {
        let mut rng = Rng::new(5);
        let images = distractor_images(6, 40, 0, 120, 16, &mut rng);
        let (pca_mean, pca_basis) = random_pca(32, 8, &mut rng);
        for encoding in [DescriptorEncoding::F16, DescriptorEncoding::I8] {
            let spec = MapShapeSpec {
                input_width: 320,
                input_height: 240,
                dim: 16,
                camera: fountain_map_camera(),
                pca_mean: pca_mean.clone(),
                pca_basis: pca_basis.clone(),
                globals: unit_rows(&mut rng, 6, 8),
                points_xyz: (0..120).map(|p| [p as f32, 0.0, 10.0]).collect(),
                encoding,
            };
            let map = assemble_map(spec, &images).unwrap();
            map.validate().unwrap();
        }
    }

    #[test]
    fn back_projection_reprojects_to_the_pixel() {
        let camera = fountain_camera().unwrap();
        let pose = Pose::from_rotation_and_center(
            UnitQuaternion::from_euler_angles(0.2, -0.1, 0.4),
            &Point3::new(1.0, 2.0, 3.0),
        );
        let p = back_project(&camera, &pose, [300.0, 200.0], 7.0);
        let world = Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        let px = camera.project(&pose.transform(&world).coords).unwrap();
        assert!((px - Point2::new(300.0, 200.0)).norm() < 1e-3);
    }
}
