//! The owned map contents ([`MapData`]) and their archived, read-in-place twins.
//!
//! Field order is file order: rkyv writes each field's out-of-line data in declaration order,
//! then the root record at the very end. Small metadata therefore comes first, then the global
//! retrieval data, then points, then the three observation arrays, which dominate the file.

use half::f16;
use rkyv::rancor::Fallible;
use rkyv::ser::{Allocator, Writer};
use rkyv::vec::{ArchivedVec, VecResolver};
use rkyv::with::{ArchiveWith, SerializeWith};
use rkyv::{Archive, Archived, Place, Serialize};

use super::MapError;
use super::check::{MapShape, check_shape};
use crate::colmap::camera_model_by_name;

/// Stores a `Vec<f16>` as its bit patterns (`u16`), since rkyv has no `half` support; readers
/// reinterpret the archived `u16_le` slice as `&[f16]` without copying.
#[derive(Debug)]
pub struct AsF16Bits;

impl ArchiveWith<Vec<f16>> for AsF16Bits {
    type Archived = ArchivedVec<Archived<u16>>;
    type Resolver = VecResolver;

    fn resolve_with(field: &Vec<f16>, resolver: VecResolver, out: Place<Self::Archived>) {
        ArchivedVec::resolve_from_len(field.len(), resolver, out);
    }
}

impl<S> SerializeWith<Vec<f16>, S> for AsF16Bits
where
    S: Fallible + Allocator + Writer + ?Sized,
{
    fn serialize_with(field: &Vec<f16>, serializer: &mut S) -> Result<VecResolver, S::Error> {
        let bits: &[u16] = bytemuck::cast_slice(field.as_slice());
        ArchivedVec::<Archived<u16>>::serialize_from_slice(bits, serializer)
    }
}

/// How local descriptors are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DescriptorEncoding {
    /// IEEE half precision, 2 bytes per component.
    F16,
    /// Signed bytes times one per-map scale, 1 byte per component: half the size and bandwidth
    /// of `F16`, for boards where the map does not fit in memory otherwise.
    I8,
}

impl DescriptorEncoding {
    pub fn name(self) -> &'static str {
        match self {
            DescriptorEncoding::F16 => "f16",
            DescriptorEncoding::I8 => "i8",
        }
    }

    pub fn bytes_per_component(self) -> usize {
        match self {
            DescriptorEncoding::F16 => 2,
            DescriptorEncoding::I8 => 1,
        }
    }
}

/// What the map was built with: every extractor setting the map's descriptors depend on, so
/// the device runs exactly the extractor that built it (`hfloc_runtime::settings` reads them
/// and refuses other model files). Descriptors from another model, input size or detector are
/// not comparable with the map's.
#[derive(Debug, Clone, PartialEq, Archive, Serialize)]
#[rkyv(derive(Debug))]
pub struct BuildParams {
    /// Identity of the model set, e.g. `hfnet-fp32.onnx:<hash>` (for people; the checks use
    /// the hashes).
    pub model_name: String,
    /// [`crate::model_file_xxh3`] of the HF-Net file, or of the local model of the
    /// two-network configuration.
    pub model_xxh3: u64,
    /// [`crate::model_file_xxh3`] of the separate global model; 0 when one network gives
    /// both descriptors.
    pub global_model_xxh3: u64,
    /// Input size in pixels of the (local) model that keypoints were extracted at.
    pub input_width: u32,
    pub input_height: u32,
    /// Input size of the separate global model (equal to the local size for one network).
    pub global_input_width: u32,
    pub global_input_height: u32,
    /// The keypoint detector's settings.
    pub detector: DetectorParams,
    /// Local descriptor dimension `D`.
    pub local_desc_dim: u32,
    /// Global descriptor dimension `G` before PCA.
    pub global_desc_dim: u32,
    /// Global descriptor dimension `k` after PCA (`k <= G`).
    pub reduced_global_dim: u32,
    /// Version string of the tool that wrote the map.
    pub tool_version: String,
}

/// Keypoint detection as the map was built (`hfloc_net::DetectorConfig`).
#[derive(Debug, Clone, Copy, PartialEq, Archive, Serialize)]
#[rkyv(derive(Debug))]
pub struct DetectorParams {
    /// NMS radius in network pixels.
    pub nms_radius: u32,
    /// Keypoints kept per image.
    pub max_keypoints: u32,
    /// Minimum keypoint score.
    pub threshold: f32,
    /// Keypoints closer than this to the border are dropped, network pixels.
    pub border: u32,
    /// Keypoints refined to their 3x3 probability centroid.
    pub subpixel: bool,
    /// Level the frame's 99th percentile was brightened to before inference; 0: off.
    pub exposure_target: f32,
}

/// Camera intrinsics in COLMAP's convention.
#[derive(Debug, Clone, PartialEq, Archive, Serialize)]
#[rkyv(derive(Debug))]
pub struct MapCamera {
    /// COLMAP model name, e.g. `PINHOLE`.
    pub model: String,
    pub width: u32,
    pub height: u32,
    /// Intrinsics in COLMAP's order for `model`.
    pub params: Vec<f64>,
}

/// A reference image: its pose and where its observations are.
#[derive(Debug, Clone, PartialEq, Archive, Serialize)]
#[rkyv(derive(Debug))]
pub struct MapImage {
    pub name: String,
    /// Index into [`MapData::cameras`].
    pub camera: u32,
    /// World-to-camera rotation quaternion, `w x y z`.
    pub qvec: [f64; 4],
    /// World-to-camera translation.
    pub tvec: [f64; 3],
    /// First observation of this image; images' ranges tile `0..n_obs` in image order.
    pub obs_start: u32,
    /// One past the last observation of this image.
    pub obs_end: u32,
}

/// Local descriptors of all observations, row-major `n_obs × D`, rows in observation order.
#[derive(Debug, Clone, PartialEq, Archive, Serialize)]
#[rkyv(derive(Debug))]
pub enum ObsDescriptors {
    F16(#[rkyv(with = AsF16Bits)] Vec<f16>),
    /// Component value = `data[j] as f32 * scale`.
    I8 {
        data: Vec<i8>,
        scale: f32,
    },
}

impl ObsDescriptors {
    pub fn encoding(&self) -> DescriptorEncoding {
        match self {
            ObsDescriptors::F16(_) => DescriptorEncoding::F16,
            ObsDescriptors::I8 { .. } => DescriptorEncoding::I8,
        }
    }

    /// Number of components (not rows).
    pub fn len(&self) -> usize {
        match self {
            ObsDescriptors::F16(data) => data.len(),
            ObsDescriptors::I8 { data, .. } => data.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Everything a map file holds, in the owned form the host compiler fills and [`super::write_map`]
/// serialises. Indices are `u32` throughout: the format caps a payload at 2 GiB anyway.
///
/// Invariants (checked by [`MapData::validate`] before writing and again on every open):
/// - `images[i].camera < cameras.len()`;
/// - images' `obs_start..obs_end` ranges tile `0..obs_point.len()` contiguously, in image order;
/// - `obs_xy.len() == obs_point.len()`, descriptors hold `n_obs × local_desc_dim` components;
/// - `obs_point[j] < points_xyz.len()`;
/// - `obs_stand_in` is empty or has one entry per observation, each [`NO_STAND_IN`] or another
///   image's index, ordered within each image (`NO_STAND_IN` first, then ascending);
/// - `point_image_offsets` is a CSR index (`n_points + 1` entries, starting at 0, non-decreasing,
///   ending at `point_image_indices.len()`), each point's images strictly ascending and
///   `< images.len()`;
/// - `pca_mean` has `G` entries, `pca_basis` `k × G` (row-major, one row per output
///   dimension), `global_descriptors` `n_images × k`.
#[derive(Debug, Clone, PartialEq, Archive, Serialize)]
#[rkyv(derive(Debug))]
pub struct MapData {
    pub params: BuildParams,
    pub cameras: Vec<MapCamera>,
    pub images: Vec<MapImage>,
    pub pca_mean: Vec<f32>,
    pub pca_basis: Vec<f32>,
    /// PCA-reduced global descriptors of the reference images, `n_images × k`.
    #[rkyv(with = AsF16Bits)]
    pub global_descriptors: Vec<f16>,
    pub points_xyz: Vec<[f32; 3]>,
    pub point_image_offsets: Vec<u32>,
    pub point_image_indices: Vec<u32>,
    /// 3D point of each observation.
    pub obs_point: Vec<u32>,
    /// For each observation, the image whose observation of the same point stands in for it
    /// in matching (their descriptors are near-duplicates), or [`NO_STAND_IN`]; empty when
    /// the map was built without stand-ins. The matcher skips a row whose stand-in image is
    /// in the place it searches, so each point is searched about once per place, not once per
    /// image. Within an image, rows without a stand-in come first, then the others by stand-in
    /// image, so every searched subset is a few contiguous runs.
    pub obs_stand_in: Vec<u32>,
    /// Keypoint position of each observation, in pixels of the image's camera.
    pub obs_xy: Vec<[f32; 2]>,
    pub obs_desc: ObsDescriptors,
}

/// [`MapData::obs_stand_in`] of a row that is always searched.
pub const NO_STAND_IN: u32 = u32::MAX;

/// Largest payload the format can address: rkyv's relative pointers are 32-bit signed here
/// (`pointer_width_32`, chosen so 32-bit ARM boards read the same files).
pub const MAX_PAYLOAD_LEN: u64 = i32::MAX as u64;

impl MapData {
    /// The shape the open-time checks see, built from the owned data.
    fn shape(&self) -> MapShape<'_> {
        MapShape {
            local_desc_dim: self.params.local_desc_dim,
            global_desc_dim: self.params.global_desc_dim,
            reduced_global_dim: self.params.reduced_global_dim,
            n_cameras: self.cameras.len(),
            n_images: self.images.len(),
            pca_mean_len: self.pca_mean.len(),
            pca_basis_len: self.pca_basis.len(),
            global_descriptors_len: self.global_descriptors.len(),
            n_points: self.points_xyz.len(),
            point_image_offsets: &self.point_image_offsets,
            point_image_indices: &self.point_image_indices,
            obs_point: &self.obs_point,
            obs_stand_in: &self.obs_stand_in,
            obs_xy_len: self.obs_xy.len(),
            obs_desc_len: self.obs_desc.len(),
            i8_scale: match &self.obs_desc {
                ObsDescriptors::F16(_) => None,
                ObsDescriptors::I8 { scale, .. } => Some(*scale),
            },
        }
    }

    /// Checks every invariant a reader relies on, plus what only the writer can afford to
    /// check: known camera models with the right parameter count, finite numbers, every
    /// observation listed in its point's image list, and a payload small enough for the format.
    pub fn validate(&self) -> Result<(), MapError> {
        let estimated = self.estimated_payload_len();
        if estimated > MAX_PAYLOAD_LEN {
            return Err(MapError::TooLarge {
                estimated,
                max: MAX_PAYLOAD_LEN,
            });
        }
        check_shape(
            &self.shape(),
            self.images
                .iter()
                .map(|image| (image.camera, image.obs_start, image.obs_end)),
        )?;
        for (index, camera) in self.cameras.iter().enumerate() {
            let Some(info) = camera_model_by_name(&camera.model) else {
                return Err(MapError::InvalidData {
                    what: format!("camera {index} has unknown COLMAP model {:?}", camera.model),
                });
            };
            if camera.params.len() != info.num_params {
                return Err(MapError::InvalidData {
                    what: format!(
                        "camera {index} ({}) has {} parameters, expected {} ({})",
                        info.name,
                        camera.params.len(),
                        info.num_params,
                        info.param_names
                    ),
                });
            }
            check_finite_f64(&camera.params, "camera params")?;
        }
        for image in &self.images {
            check_finite_f64(&image.qvec, "image qvec")?;
            check_finite_f64(&image.tvec, "image tvec")?;
            if image.qvec.iter().all(|&q| q == 0.0) {
                return Err(MapError::InvalidData {
                    what: format!("image {:?} has a zero quaternion", image.name),
                });
            }
        }
        check_finite_f32(&[self.params.detector.threshold], "detector threshold")?;
        check_finite_f32(&self.pca_mean, "pca_mean")?;
        check_finite_f32(&self.pca_basis, "pca_basis")?;
        check_finite_f16(&self.global_descriptors, "global_descriptors")?;
        check_finite_f32(self.points_xyz.as_flattened(), "points_xyz")?;
        check_finite_f32(self.obs_xy.as_flattened(), "obs_xy")?;
        if let ObsDescriptors::F16(data) = &self.obs_desc {
            check_finite_f16(data, "obs_desc")?;
        }
        self.check_observations_in_point_images()
    }

    /// Each observation (image `i`, point `p`) must appear as `i` in `p`'s image list, so the
    /// covisibility graph built from the CSR agrees with the per-image observations, and so
    /// must its stand-in image (which observes the same point).
    fn check_observations_in_point_images(&self) -> Result<(), MapError> {
        for (image_index, image) in self.images.iter().enumerate() {
            let range = image.obs_start as usize..image.obs_end as usize;
            for (offset, &point) in self.obs_point[range].iter().enumerate() {
                let p = point as usize;
                let list = &self.point_image_indices[self.point_image_offsets[p] as usize
                    ..self.point_image_offsets[p + 1] as usize];
                let row = image.obs_start as usize + offset;
                if list.binary_search(&(image_index as u32)).is_err() {
                    return Err(MapError::InvalidData {
                        what: format!(
                            "observation {row} (image {image_index}) sees point {point}, but point {point}'s image list does not contain image {image_index}",
                        ),
                    });
                }
                if let Some(&stand_in) = self.obs_stand_in.get(row)
                    && stand_in != NO_STAND_IN
                    && list.binary_search(&stand_in).is_err()
                {
                    return Err(MapError::InvalidData {
                        what: format!(
                            "observation {row} (image {image_index}) has image {stand_in} as stand-in, which does not see its point {point}"
                        ),
                    });
                }
            }
        }
        Ok(())
    }

    /// An upper bound on the serialised payload size: every array's bytes plus generous
    /// per-record and alignment overhead.
    pub fn estimated_payload_len(&self) -> u64 {
        let bytes = |n: usize, size: usize| (n as u64).saturating_mul(size as u64);
        let strings = self.params.model_name.len() + self.params.tool_version.len() + 16;
        let cameras: u64 = self
            .cameras
            .iter()
            .map(|c| 64 + c.model.len() as u64 + bytes(c.params.len(), 8))
            .sum();
        let images: u64 = self.images.iter().map(|i| 96 + i.name.len() as u64).sum();
        [
            strings as u64 + 256,
            cameras,
            images,
            bytes(self.pca_mean.len(), 4),
            bytes(self.pca_basis.len(), 4),
            bytes(self.global_descriptors.len(), 2),
            bytes(self.points_xyz.len(), 12),
            bytes(self.point_image_offsets.len(), 4),
            bytes(self.point_image_indices.len(), 4),
            bytes(self.obs_point.len(), 4),
            bytes(self.obs_xy.len(), 8),
            bytes(
                self.obs_desc.len(),
                self.obs_desc.encoding().bytes_per_component(),
            ),
            16 * 16,
        ]
        .iter()
        .fold(0u64, |total, &b| total.saturating_add(b))
    }
}

fn not_finite(array: &'static str, position: usize) -> MapError {
    MapError::InvalidData {
        what: format!("{array}[{position}] is not finite"),
    }
}

fn check_finite_f64(values: &[f64], array: &'static str) -> Result<(), MapError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(position) => Err(not_finite(array, position)),
        None => Ok(()),
    }
}

fn check_finite_f32(values: &[f32], array: &'static str) -> Result<(), MapError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(position) => Err(not_finite(array, position)),
        None => Ok(()),
    }
}

fn check_finite_f16(values: &[f16], array: &'static str) -> Result<(), MapError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(position) => Err(not_finite(array, position)),
        None => Ok(()),
    }
}
