//! Turning references, features and triangulated points into the map image's contents.
//!
//! Layout choices follow the map format's reading pattern (crates/hfloc-map/README.md):
//! points are ordered by their first observation `(image, keypoint)`, so a place's points are
//! clustered; each image's observations are one contiguous run, in keypoint order (strongest
//! first, as the detector ranks them), except that observations with a stand-in (a
//! near-duplicate observation of the same point in another image, [`MapData::obs_stand_in`])
//! follow the others, grouped by stand-in image.

use half::f16;
use hfloc_core::retrieval::fit_pca;
use hfloc_map::map::{
    BuildParams, DescriptorEncoding, MapData, MapImage, NO_STAND_IN, ObsDescriptors,
};

use crate::error::BuildError;
use crate::extract::FeatureSet;
use crate::input::ReferenceSet;
use crate::triangulation::TriangulatedPoint;

/// Largest PCA output dimension, as in HF-Net (4096 → 1024).
pub const MAX_PCA_DIM: usize = 1024;
/// Default [`AssembleSettings::stand_in_cos`]. At 0.95 a place of fountain-P11's epipolar map
/// searches 6,652 of its 10,079 rows; lower cosines cost day recall at (0.25 m, 2°) on the
/// shared scenes (BENCHMARKS.md, "Stand-ins" and "The map's defaults").
pub const DEFAULT_STAND_IN_COS: f32 = 0.95;
/// Default local descriptor storage: int8 halves the rows' bytes and runs the device's
/// integer matching kernels, 1.4-1.5x faster than f16 on AVX2 (BENCHMARKS.md, "The map's
/// defaults").
pub const DEFAULT_DESCRIPTORS: DescriptorStorage = DescriptorStorage::I8;

/// How the map stores its local descriptors, as `--descriptors` spells it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DescriptorStorage {
    F16,
    I8,
}

impl DescriptorStorage {
    pub fn encoding(self) -> DescriptorEncoding {
        match self {
            DescriptorStorage::F16 => DescriptorEncoding::F16,
            DescriptorStorage::I8 => DescriptorEncoding::I8,
        }
    }
}

/// How the map's contents are laid out, beyond the extractor's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AssembleSettings {
    pub encoding: DescriptorEncoding,
    /// Largest PCA dimension of the global descriptor (also capped at references − 1).
    pub max_pca_dim: usize,
    /// Smallest descriptor cosine at which an observation's descriptor counts as a
    /// near-duplicate of an earlier observation of the same point, which then stands in for
    /// it in matching; 0: no stand-ins, every row is searched.
    pub stand_in_cos: f32,
}

/// Version string recorded in maps.
pub fn tool_version() -> String {
    format!("hfmap {}", env!("CARGO_PKG_VERSION"))
}

fn u32_of(what: &'static str, count: usize) -> Result<u32, BuildError> {
    u32::try_from(count).map_err(|_| BuildError::TooMany { what, count })
}

/// Int8 encoding with one per-map scale: the largest magnitude maps to ±127.
pub fn quantize_i8(values: &[f32]) -> (Vec<i8>, f32) {
    let max_abs = values.iter().fold(
        0.0f32,
        |m, v| if v.is_finite() { m.max(v.abs()) } else { m },
    );
    let scale = if max_abs > 0.0 {
        max_abs / 127.0
    } else {
        1.0 / 127.0
    };
    let data = values
        .iter()
        .map(|v| (v / scale).round().clamp(-127.0, 127.0) as i8)
        .collect();
    (data, scale)
}

/// Builds the map contents. Points are re-ordered by first observation; their observations
/// must reference existing keypoints (they do when they come from this crate's stages).
pub fn assemble_map(
    references: &ReferenceSet,
    features: &FeatureSet,
    points: &[TriangulatedPoint],
    extractor: &BuildParams,
    settings: &AssembleSettings,
) -> Result<MapData, BuildError> {
    let AssembleSettings {
        encoding,
        max_pca_dim,
        stand_in_cos,
    } = *settings;
    let n_images = references.images.len();
    if features.images.len() != n_images {
        return Err(BuildError::FeatureShape {
            name: "<all images>".into(),
            what: "feature set",
            got: features.images.len(),
            expected: n_images,
        });
    }
    if features.global_dim == 0 {
        return Err(BuildError::NoGlobalDescriptor {
            identity: extractor.model_name.clone(),
        });
    }
    let dim = features.dim;
    for (image, f) in references.images.iter().zip(&features.images) {
        let checks = [
            ("global descriptor", f.global.len(), features.global_dim),
            (
                "local descriptors",
                f.descriptors.len(),
                f.keypoints.len() * dim,
            ),
        ];
        for (what, got, expected) in checks {
            if got != expected {
                return Err(BuildError::FeatureShape {
                    name: image.name.clone(),
                    what,
                    got,
                    expected,
                });
            }
        }
    }

    // Retrieval: PCA learned on the references themselves.
    let globals = features.stacked_globals();
    let pca = fit_pca(&globals, n_images, features.global_dim, max_pca_dim).map_err(|source| {
        BuildError::Pca {
            images: n_images,
            source,
        }
    })?;
    let projector = pca.as_pca().map_err(|source| BuildError::Pca {
        images: n_images,
        source,
    })?;
    let mut reduced = vec![0.0f32; pca.out_dim];
    let mut global_descriptors = Vec::with_capacity(n_images * pca.out_dim);
    for row in globals.chunks_exact(features.global_dim) {
        projector
            .project(row, &mut reduced)
            .map_err(|source| BuildError::Pca {
                images: n_images,
                source,
            })?;
        global_descriptors.extend(reduced.iter().map(|&v| f16::from_f32(v)));
    }

    // Points by first observation.
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_by_key(|&p| points[p].observations.first().copied());
    let mut points_xyz = Vec::with_capacity(points.len());
    let mut point_image_offsets = Vec::with_capacity(points.len() + 1);
    let mut point_image_indices = Vec::new();
    point_image_offsets.push(0u32);
    // Per image: (stand-in sort key, keypoint, point id); the key is 0 without a stand-in,
    // else the stand-in image + 1, so sorting puts the always-searched rows first.
    let mut per_image: Vec<Vec<(u32, u32, u32)>> = vec![Vec::new(); n_images];
    let mut keys = Vec::new();
    for (id, &p) in order.iter().enumerate() {
        let point = &points[p];
        let id = u32_of("points", id)?;
        points_xyz.push([point.xyz.x as f32, point.xyz.y as f32, point.xyz.z as f32]);
        stand_in_keys(point, references, features, stand_in_cos, &mut keys)?;
        for (&(image, kp), &key) in point.observations.iter().zip(&keys) {
            point_image_indices.push(image);
            per_image
                .get_mut(image as usize)
                .ok_or(BuildError::TooMany {
                    what: "image index of an observation",
                    count: image as usize,
                })?
                .push((key, kp, id));
        }
        point_image_offsets.push(u32_of("observations", point_image_indices.len())?);
    }

    let n_obs: usize = per_image.iter().map(Vec::len).sum();
    let mut obs_point = Vec::with_capacity(n_obs);
    let mut obs_stand_in = Vec::with_capacity(if stand_in_cos > 0.0 { n_obs } else { 0 });
    let mut obs_xy = Vec::with_capacity(n_obs);
    let mut desc = Vec::with_capacity(n_obs * dim);
    let mut images = Vec::with_capacity(n_images);
    for ((reference, f), observations) in references
        .images
        .iter()
        .zip(&features.images)
        .zip(&mut per_image)
    {
        observations.sort_unstable();
        let obs_start = u32_of("observations", obs_point.len())?;
        for &(key, kp, point) in observations.iter() {
            let k = kp as usize;
            let (Some(xy), Some(row)) = (
                f.keypoints.get(k),
                f.descriptors.get(k * dim..(k + 1) * dim),
            ) else {
                return Err(BuildError::FeatureShape {
                    name: reference.name.clone(),
                    what: "keypoint index of an observation",
                    got: k,
                    expected: f.keypoints.len(),
                });
            };
            obs_point.push(point);
            if stand_in_cos > 0.0 {
                obs_stand_in.push(key.checked_sub(1).unwrap_or(NO_STAND_IN));
            }
            obs_xy.push(*xy);
            desc.extend_from_slice(row);
        }
        images.push(MapImage {
            name: reference.name.clone(),
            camera: reference.camera,
            qvec: reference.qvec,
            tvec: reference.tvec,
            obs_start,
            obs_end: u32_of("observations", obs_point.len())?,
        });
    }
    let obs_desc = match encoding {
        DescriptorEncoding::F16 => {
            ObsDescriptors::F16(desc.iter().map(|&v| f16::from_f32(v)).collect())
        }
        DescriptorEncoding::I8 => {
            let (data, scale) = quantize_i8(&desc);
            ObsDescriptors::I8 { data, scale }
        }
    };
    Ok(MapData {
        params: BuildParams {
            local_desc_dim: u32_of("local descriptor dimension", dim)?,
            global_desc_dim: u32_of("global descriptor dimension", features.global_dim)?,
            reduced_global_dim: u32_of("PCA dimension", pca.out_dim)?,
            ..extractor.clone()
        },
        cameras: references.cameras.clone(),
        images,
        pca_mean: pca.mean,
        pca_basis: pca.basis,
        global_descriptors,
        points_xyz,
        point_image_offsets,
        point_image_indices,
        obs_point,
        obs_stand_in,
        obs_xy,
        obs_desc,
    })
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The stand-in sort key of each of `point`'s observations, in its observation order (by
/// image): greedily, an observation whose descriptor has cosine `>= cos` with an earlier
/// observation that has no stand-in itself gets the most similar one's image as its stand-in
/// (key = image + 1); the others have none (key 0). Stand-ins are never chained, so each
/// skipped row is within `cos` of a row that is searched whenever its image is.
fn stand_in_keys(
    point: &TriangulatedPoint,
    references: &ReferenceSet,
    features: &FeatureSet,
    cos: f32,
    keys: &mut Vec<u32>,
) -> Result<(), BuildError> {
    keys.clear();
    keys.resize(point.observations.len(), 0);
    if cos <= 0.0 {
        return Ok(());
    }
    let dim = features.dim;
    let row = |(image, kp): (u32, u32)| {
        let name = || {
            references
                .images
                .get(image as usize)
                .map_or_else(|| format!("image {image}"), |r| r.name.clone())
        };
        let f = features
            .images
            .get(image as usize)
            .ok_or(BuildError::TooMany {
                what: "image index of an observation",
                count: image as usize,
            })?;
        let k = kp as usize;
        f.descriptors
            .get(k * dim..(k + 1) * dim)
            .ok_or_else(|| BuildError::FeatureShape {
                name: name(),
                what: "keypoint index of an observation",
                got: k,
                expected: f.keypoints.len(),
            })
    };
    let mut searched: Vec<(u32, &[f32])> = Vec::with_capacity(point.observations.len());
    for (key, &observation) in keys.iter_mut().zip(&point.observations) {
        let descriptor = row(observation)?;
        let best = searched
            .iter()
            .map(|&(image, other)| (image, dot(descriptor, other)))
            .max_by(|a, b| a.1.total_cmp(&b.1));
        match best {
            Some((image, similarity)) if similarity >= cos => *key = image + 1,
            _ => searched.push((observation.0, descriptor)),
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use crate::extract::ImageFeatures;
    use crate::geometry::View;
    use crate::input::ReferenceImage;
    use hfloc_core::camera::Camera;
    use hfloc_core::pose::Pose;
    use hfloc_map::map::MapCamera;
    use nalgebra::Vector3;

    fn references(n: usize) -> ReferenceSet {
        let camera = Camera::from_colmap("PINHOLE", 64, 48, &[50.0, 50.0, 32.0, 24.0]).unwrap();
        ReferenceSet {
            scenes: vec!["s".into()],
            cameras: vec![MapCamera {
                model: "PINHOLE".into(),
                width: 64,
                height: 48,
                params: vec![50.0, 50.0, 32.0, 24.0],
            }],
            images: (0..n)
                .map(|i| ReferenceImage {
                    name: format!("{i}.png"),
                    colmap_name: format!("{i}.png"),
                    path: format!("/nonexistent/{i}.png").into(),
                    camera: 0,
                    colmap_camera_id: 1,
                    qvec: [1.0, 0.0, 0.0, 0.0],
                    tvec: [i as f64, 0.0, 0.0],
                    view: View {
                        camera,
                        pose: Pose::identity(),
                        scene: 0,
                    },
                })
                .collect(),
            model_points: 0,
        }
    }

    fn features(n: usize) -> FeatureSet {
        FeatureSet {
            dim: 2,
            global_dim: 3,
            images: (0..n)
                .map(|i| ImageFeatures {
                    keypoints: vec![[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]],
                    descriptors: vec![1.0, 0.0, 0.0, 1.0, -0.6, 0.8],
                    global: vec![1.0, i as f32, (i * i) as f32],
                })
                .collect(),
        }
    }

    fn point(observations: Vec<(u32, u32)>) -> TriangulatedPoint {
        TriangulatedPoint {
            xyz: Vector3::new(0.0, 0.0, 1.0),
            observations,
            mean_reprojection_px: 0.0,
            angle_deg: 5.0,
        }
    }

    fn settings(encoding: DescriptorEncoding, stand_in_cos: f32) -> AssembleSettings {
        AssembleSettings {
            encoding,
            max_pca_dim: 1024,
            stand_in_cos,
        }
    }

    fn identity() -> BuildParams {
        BuildParams {
            model_name: "m.onnx:0".into(),
            model_xxh3: 7,
            global_model_xxh3: 0,
            input_width: 64,
            input_height: 48,
            global_input_width: 64,
            global_input_height: 48,
            detector: hfloc_map::map::DetectorParams {
                nms_radius: 4,
                max_keypoints: 100,
                threshold: 0.005,
                border: 4,
                subpixel: false,
                exposure_target: 0.0,
            },
            local_desc_dim: 0,
            global_desc_dim: 0,
            reduced_global_dim: 0,
            tool_version: tool_version(),
        }
    }

    #[test]
    fn map_contents_validate_and_keep_points_by_first_observation() {
        let points = vec![
            point(vec![(1, 2), (2, 0)]),
            point(vec![(0, 1), (1, 0), (2, 2)]),
        ];
        let data = assemble_map(
            &references(3),
            &features(3),
            &points,
            &identity(),
            &settings(DescriptorEncoding::F16, 0.0),
        )
        .unwrap();
        data.validate().unwrap();
        assert_eq!(data.point_image_indices, vec![0, 1, 2, 1, 2]);
        assert_eq!(data.point_image_offsets, vec![0, 3, 5]);
        // Image 1 sees keypoint 0 (point 0) and 2 (point 1), in keypoint order.
        assert_eq!((data.images[1].obs_start, data.images[1].obs_end), (1, 3));
        assert_eq!(&data.obs_point[1..3], &[0, 1]);
        assert_eq!(data.obs_xy[2], [3.0, 3.0]);
        // PCA: 3 references give at most 2 directions.
        assert_eq!(data.params.reduced_global_dim, 2);
        assert_eq!(data.global_descriptors.len(), 6);
    }

    #[test]
    fn a_near_duplicate_observation_names_its_stand_in_and_follows_the_searched_rows() {
        // Keypoints 0, 1, 2 have descriptors [1, 0], [0, 1], [-0.6, 0.8] in every image.
        let points = vec![
            point(vec![(0, 0), (1, 0), (2, 1)]),
            point(vec![(1, 1), (2, 2)]),
        ];
        let build = |cos| {
            assemble_map(
                &references(3),
                &features(3),
                &points,
                &identity(),
                &settings(DescriptorEncoding::F16, cos),
            )
            .unwrap()
        };
        let data = build(0.9);
        data.validate().unwrap();
        // Image 1: point 0's row duplicates image 0's (cosine 1), so point 1's row comes first.
        assert_eq!((data.images[1].obs_start, data.images[1].obs_end), (1, 3));
        assert_eq!(&data.obs_point[1..3], &[1, 0]);
        assert_eq!(&data.obs_stand_in[1..3], &[NO_STAND_IN, 0]);
        assert_eq!(data.obs_xy[1], [2.0, 2.0]);
        // Cosines 0 and 0.8 are below 0.9: every other row is searched.
        assert_eq!(
            data.obs_stand_in
                .iter()
                .filter(|&&s| s != NO_STAND_IN)
                .count(),
            1
        );
        // At 0.75, image 1's row of point 1 stands in for image 2's.
        let looser = build(0.75);
        assert_eq!(&looser.obs_stand_in[3..5], &[NO_STAND_IN, 1]);
        // 0 turns stand-ins off and keeps keypoint order.
        let off = build(0.0);
        assert!(off.obs_stand_in.is_empty());
        assert_eq!(&off.obs_point[1..3], &[0, 1]);
    }

    #[test]
    fn int8_descriptors_round_trip_within_one_step() {
        let values = [0.5f32, -0.25, 0.125, -0.5];
        let (data, scale) = quantize_i8(&values);
        assert_eq!(data[0], 127);
        assert_eq!(data[3], -127);
        for (q, v) in data.iter().zip(values) {
            assert!((f32::from(*q) * scale - v).abs() <= scale * 0.5 + 1e-7);
        }
        let points = vec![point(vec![(0, 0), (1, 0)])];
        let map = assemble_map(
            &references(2),
            &features(2),
            &points,
            &identity(),
            &settings(DescriptorEncoding::I8, 0.0),
        )
        .unwrap();
        map.validate().unwrap();
        assert_eq!(map.obs_desc.encoding(), DescriptorEncoding::I8);
    }

    #[test]
    fn a_model_without_global_descriptor_is_refused() {
        let mut f = features(2);
        f.global_dim = 0;
        f.images.iter_mut().for_each(|i| i.global.clear());
        let e = assemble_map(
            &references(2),
            &f,
            &[],
            &identity(),
            &settings(DescriptorEncoding::F16, 0.0),
        )
        .unwrap_err();
        assert!(e.to_string().contains("--global-model"), "{e}");
    }

    #[test]
    fn a_single_reference_cannot_train_the_pca() {
        let e = assemble_map(
            &references(1),
            &features(1),
            &[],
            &identity(),
            &settings(DescriptorEncoding::F16, 0.0),
        )
        .unwrap_err();
        assert!(e.to_string().contains("PCA"), "{e}");
    }
}
