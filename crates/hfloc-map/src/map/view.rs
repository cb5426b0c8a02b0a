//! Opening a map file in place: memory map, validate, then hand out plain slices.

use std::fs::File;
use std::ops::Range;
use std::path::Path;

use half::f16;
use memmap2::Mmap;
use std::io::{Read, Seek, SeekFrom};
use xxhash_rust::xxh3::{Xxh3Default, xxh3_64};

use super::MapError;
use super::check::{MapShape, check_shape};
use super::data::{
    ArchivedBuildParams, ArchivedMapCamera, ArchivedMapData, ArchivedMapImage,
    ArchivedObsDescriptors, DescriptorEncoding, DetectorParams,
};
use super::header::{HEADER_LEN, Header, PAYLOAD_ALIGN};

/// Native views of archived little-endian slices. The crate only builds for little-endian
/// targets (see `lib.rs`), and rkyv's `aligned` feature gives `u32_le` & co. the alignment of
/// their native types, so these casts are layout-exact and cannot fail.
mod native {
    use half::f16;
    use rkyv::Archived;

    pub fn u32s(s: &[Archived<u32>]) -> &[u32] {
        bytemuck::cast_slice(s)
    }
    pub fn f32s(s: &[Archived<f32>]) -> &[f32] {
        bytemuck::cast_slice(s)
    }
    pub fn f64s(s: &[Archived<f64>]) -> &[f64] {
        bytemuck::cast_slice(s)
    }
    pub fn f16s(s: &[Archived<u16>]) -> &[f16] {
        bytemuck::cast_slice(s)
    }
    pub fn f32x2s(s: &[[Archived<f32>; 2]]) -> &[[f32; 2]] {
        bytemuck::cast_slice(s)
    }
    pub fn f32x3s(s: &[[Archived<f32>; 3]]) -> &[[f32; 3]] {
        bytemuck::cast_slice(s)
    }

    const _: () = {
        assert!(size_of::<Archived<u32>>() == 4 && align_of::<Archived<u32>>() == 4);
        assert!(size_of::<Archived<f32>>() == 4 && align_of::<Archived<f32>>() == 4);
        assert!(size_of::<Archived<f64>>() == 8 && align_of::<Archived<f64>>() == 8);
        assert!(size_of::<Archived<u16>>() == 2 && align_of::<Archived<u16>>() == 2);
    };
}

/// How much to verify when opening.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OpenOptions {
    /// Hash the whole payload and compare with the header's xxh3.
    ///
    /// Trade-off: hashing reads every page of the file, so opening costs a full sequential
    /// read (seconds for a multi-GB map on SD cards or eMMC) and briefly brings the whole file
    /// into the page cache and the process's resident set. Without it, the header, the file
    /// length, the archive structure (bytecheck) and every index are still validated, so a
    /// damaged file can never cause out-of-bounds access or undefined behaviour; what goes
    /// unnoticed is corruption *inside* values (a flipped bit in a descriptor or a
    /// coordinate), which degrades matching instead of crashing. Verify on the host after
    /// building and on the device once after copying; skip it on every boot.
    pub verify_checksum: bool,
}

impl Default for OpenOptions {
    fn default() -> Self {
        OpenOptions {
            verify_checksum: true,
        }
    }
}

/// Where the payload hash for validation comes from.
#[derive(Debug, Clone, Copy)]
enum Checksum {
    Skip,
    Compute,
    Precomputed(u64),
}

/// xxh3 of the `payload_len` bytes after the header, read in 1 MiB chunks.
fn hash_payload(mut file: &File, payload_len: u64) -> std::io::Result<u64> {
    file.seek(SeekFrom::Start(HEADER_LEN as u64))?;
    let mut hasher = Xxh3Default::new();
    let mut buffer = vec![0u8; 1 << 20];
    let mut left = payload_len;
    while left > 0 {
        let want = buffer
            .len()
            .min(usize::try_from(left).unwrap_or(usize::MAX));
        let n = file.read(&mut buffer[..want])?;
        if n == 0 {
            return Err(std::io::Error::new(
                std::io::ErrorKind::UnexpectedEof,
                "map file shrank while being hashed",
            ));
        }
        hasher.update(&buffer[..n]);
        left -= n as u64;
    }
    Ok(hasher.digest())
}

/// An open, validated map file. Pages are loaded on first touch, so resident memory is what
/// the localizer actually reads, not the file size.
#[derive(Debug)]
pub struct Map {
    mmap: Mmap,
    header: Header,
}

impl Map {
    /// Opens and fully validates (including the checksum) the map at `path`.
    pub fn open(path: impl AsRef<Path>) -> Result<Map, MapError> {
        Map::open_with(path, OpenOptions::default())
    }

    /// Opens the map at `path`, verifying as `options` says (see [`OpenOptions`]).
    pub fn open_with(path: impl AsRef<Path>, options: OpenOptions) -> Result<Map, MapError> {
        let path = path.as_ref();
        let io = |source| MapError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = File::open(path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        if len == 0 {
            // mmap of an empty file fails with EINVAL; report what is actually wrong.
            return Err(MapError::Truncated {
                expected: HEADER_LEN as u64,
                actual: 0,
            });
        }
        // SAFETY: the mapping is read-only and private to this process. Undefined behaviour
        // would follow only if another process truncated or rewrote the file while it is
        // mapped; `write_map` never does that (it writes a new file and renames it over the
        // old one, which leaves existing mappings intact), and map files are not edited in
        // place by any hfloc tool.
        let mmap = unsafe { Mmap::map(&file) }.map_err(io)?;
        let header = Header::decode(&mmap)?;
        let checksum = if options.verify_checksum {
            // Hash with read(2), not through the mapping: the page cache fills either way,
            // but pages hashed through the mapping would stay in this process's resident set.
            let computed = hash_payload(&file, header.payload_len).map_err(io)?;
            Checksum::Precomputed(computed)
        } else {
            Checksum::Skip
        };
        MapView::validate(&mmap, checksum)?;
        Ok(Map { mmap, header })
    }

    /// A view of the validated contents.
    pub fn view(&self) -> MapView<'_> {
        let payload = &self.mmap[HEADER_LEN..];
        // SAFETY: `open_with` validated exactly these bytes (bytecheck plus our index checks)
        // and the mapping is immutable for `self`'s lifetime (see the SAFETY note there).
        let data = unsafe { rkyv::access_unchecked::<ArchivedMapData>(payload) };
        MapView {
            data,
            header: self.header,
        }
    }

    pub fn header(&self) -> &Header {
        &self.header
    }

    /// Size of the file in bytes.
    pub fn file_len(&self) -> u64 {
        self.mmap.len() as u64
    }
}

/// The descriptors of a run of observations, in their stored encoding. Row `j` is
/// `data[j * dim..(j + 1) * dim]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DescriptorRows<'a> {
    F16(&'a [f16]),
    /// Component value = `data[i] as f32 * scale`.
    I8 {
        data: &'a [i8],
        scale: f32,
    },
}

impl DescriptorRows<'_> {
    /// Number of components (rows × dim).
    pub fn len(&self) -> usize {
        match self {
            DescriptorRows::F16(data) => data.len(),
            DescriptorRows::I8 { data, .. } => data.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn encoding(&self) -> DescriptorEncoding {
        match self {
            DescriptorRows::F16(_) => DescriptorEncoding::F16,
            DescriptorRows::I8 { .. } => DescriptorEncoding::I8,
        }
    }
}

/// One image's observations: parallel slices, one entry (or descriptor row) per observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObservationsView<'a> {
    /// Index of the first observation in the map-wide observation arrays.
    pub first: u32,
    pub points: &'a [u32],
    /// Each row's stand-in image ([`crate::map::MapData::obs_stand_in`]); empty when the map
    /// has none, so every row is searched.
    pub stand_ins: &'a [u32],
    pub xy: &'a [[f32; 2]],
    pub desc: DescriptorRows<'a>,
    /// Components per descriptor row (`D`).
    pub dim: usize,
}

impl ObservationsView<'_> {
    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

impl ArchivedBuildParams {
    pub fn model_name(&self) -> &str {
        self.model_name.as_str()
    }
    pub fn model_xxh3(&self) -> u64 {
        self.model_xxh3.to_native()
    }
    pub fn input_width(&self) -> u32 {
        self.input_width.to_native()
    }
    pub fn input_height(&self) -> u32 {
        self.input_height.to_native()
    }
    pub fn global_model_xxh3(&self) -> u64 {
        self.global_model_xxh3.to_native()
    }
    pub fn global_input_width(&self) -> u32 {
        self.global_input_width.to_native()
    }
    pub fn global_input_height(&self) -> u32 {
        self.global_input_height.to_native()
    }
    /// The detector settings, native.
    pub fn detector(&self) -> DetectorParams {
        DetectorParams {
            nms_radius: self.detector.nms_radius.to_native(),
            max_keypoints: self.detector.max_keypoints.to_native(),
            threshold: self.detector.threshold.to_native(),
            border: self.detector.border.to_native(),
            subpixel: self.detector.subpixel,
            exposure_target: self.detector.exposure_target.to_native(),
        }
    }
    pub fn local_desc_dim(&self) -> u32 {
        self.local_desc_dim.to_native()
    }
    pub fn global_desc_dim(&self) -> u32 {
        self.global_desc_dim.to_native()
    }
    pub fn reduced_global_dim(&self) -> u32 {
        self.reduced_global_dim.to_native()
    }
    pub fn tool_version(&self) -> &str {
        self.tool_version.as_str()
    }
}

impl ArchivedMapCamera {
    pub fn model(&self) -> &str {
        self.model.as_str()
    }
    pub fn width(&self) -> u32 {
        self.width.to_native()
    }
    pub fn height(&self) -> u32 {
        self.height.to_native()
    }
    pub fn params(&self) -> &[f64] {
        native::f64s(self.params.as_slice())
    }
}

impl ArchivedMapImage {
    pub fn name(&self) -> &str {
        self.name.as_str()
    }
    /// Index into [`MapView::cameras`].
    pub fn camera(&self) -> u32 {
        self.camera.to_native()
    }
    /// World-to-camera rotation, `w x y z`.
    pub fn qvec(&self) -> [f64; 4] {
        self.qvec.map(|v| v.to_native())
    }
    /// World-to-camera translation.
    pub fn tvec(&self) -> [f64; 3] {
        self.tvec.map(|v| v.to_native())
    }
    /// This image's observations, as indices into the map-wide observation arrays.
    pub fn obs_range(&self) -> Range<usize> {
        self.obs_start.to_native() as usize..self.obs_end.to_native() as usize
    }
}

/// Summary numbers for `hfmap info` and logs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapStats {
    pub n_cameras: usize,
    pub n_images: usize,
    pub n_points: usize,
    pub n_observations: usize,
    /// Observations per 3D point.
    pub mean_track_length: f64,
    pub mean_obs_per_image: f64,
    pub min_obs_per_image: usize,
    pub max_obs_per_image: usize,
    pub file_len: u64,
}

/// A validated map, read in place. Cheap to copy; every accessor returns borrowed slices and
/// allocates nothing, and index-taking accessors return `None` for out-of-range indices.
#[derive(Clone, Copy)]
pub struct MapView<'a> {
    data: &'a ArchivedMapData,
    header: Header,
}

impl std::fmt::Debug for MapView<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MapView")
            .field("header", &self.header)
            .field("n_images", &self.n_images())
            .field("n_points", &self.n_points())
            .field("n_observations", &self.n_observations())
            .field("encoding", &self.descriptor_encoding())
            .finish()
    }
}

impl<'a> MapView<'a> {
    /// Validates a whole map file held in memory and returns a view into it; used for fuzzing,
    /// tests and embedded maps. The payload (at offset 64) must be 16-byte aligned, which holds
    /// for any buffer aligned to 16, e.g. `rkyv::util::AlignedVec<16>`.
    pub fn from_bytes(bytes: &'a [u8], options: OpenOptions) -> Result<MapView<'a>, MapError> {
        let checksum = if options.verify_checksum {
            Checksum::Compute
        } else {
            Checksum::Skip
        };
        MapView::validate(bytes, checksum)
    }

    fn validate(bytes: &'a [u8], checksum: Checksum) -> Result<MapView<'a>, MapError> {
        let header = Header::decode(bytes)?;
        let payload = &bytes[HEADER_LEN..];
        let address = payload.as_ptr() as usize;
        if !address.is_multiple_of(PAYLOAD_ALIGN) {
            return Err(MapError::Misaligned {
                address,
                required: PAYLOAD_ALIGN,
            });
        }
        let computed = match checksum {
            Checksum::Skip => None,
            Checksum::Compute => Some(xxh3_64(payload)),
            Checksum::Precomputed(hash) => Some(hash),
        };
        if let Some(computed) = computed
            && computed != header.payload_xxh3
        {
            return Err(MapError::ChecksumMismatch {
                stored: header.payload_xxh3,
                computed,
            });
        }
        let data =
            rkyv::access::<ArchivedMapData, rkyv::rancor::BoxedError>(payload).map_err(|e| {
                MapError::ArchiveInvalid {
                    message: e.to_string(),
                }
            })?;
        let view = MapView { data, header };
        check_shape(
            &view.shape(),
            view.images()
                .iter()
                .map(|i| (i.camera(), i.obs_start.to_native(), i.obs_end.to_native())),
        )?;
        Ok(view)
    }

    fn shape(&self) -> MapShape<'a> {
        let d = self.data;
        MapShape {
            local_desc_dim: d.params.local_desc_dim(),
            global_desc_dim: d.params.global_desc_dim(),
            reduced_global_dim: d.params.reduced_global_dim(),
            n_cameras: d.cameras.len(),
            n_images: d.images.len(),
            pca_mean_len: d.pca_mean.len(),
            pca_basis_len: d.pca_basis.len(),
            global_descriptors_len: d.global_descriptors.len(),
            n_points: d.points_xyz.len(),
            point_image_offsets: self.point_image_offsets(),
            point_image_indices: self.point_image_indices(),
            obs_point: self.obs_points(),
            obs_stand_in: self.obs_stand_ins(),
            obs_xy_len: d.obs_xy.len(),
            obs_desc_len: self.obs_descriptors().len(),
            i8_scale: match &d.obs_desc {
                ArchivedObsDescriptors::F16(_) => None,
                ArchivedObsDescriptors::I8 { scale, .. } => Some(scale.to_native()),
            },
        }
    }

    pub fn header(&self) -> &Header {
        &self.header
    }

    /// The raw archived root, for anything the accessors do not cover.
    pub fn archived(&self) -> &'a ArchivedMapData {
        self.data
    }

    pub fn params(&self) -> &'a ArchivedBuildParams {
        &self.data.params
    }

    pub fn cameras(&self) -> &'a [ArchivedMapCamera] {
        self.data.cameras.as_slice()
    }

    pub fn images(&self) -> &'a [ArchivedMapImage] {
        self.data.images.as_slice()
    }

    pub fn image(&self, index: usize) -> Option<&'a ArchivedMapImage> {
        self.images().get(index)
    }

    /// Index of the image named `name` (linear scan; for tools, not the per-frame path).
    pub fn image_index(&self, name: &str) -> Option<usize> {
        self.images().iter().position(|image| image.name() == name)
    }

    pub fn n_images(&self) -> usize {
        self.data.images.len()
    }

    pub fn n_points(&self) -> usize {
        self.data.points_xyz.len()
    }

    pub fn n_observations(&self) -> usize {
        self.data.obs_point.len()
    }

    /// Local descriptor dimension `D`.
    pub fn local_desc_dim(&self) -> usize {
        self.data.params.local_desc_dim() as usize
    }

    /// Global descriptor dimension after PCA (`k`).
    pub fn reduced_global_dim(&self) -> usize {
        self.data.params.reduced_global_dim() as usize
    }

    pub fn descriptor_encoding(&self) -> DescriptorEncoding {
        match &self.data.obs_desc {
            ArchivedObsDescriptors::F16(_) => DescriptorEncoding::F16,
            ArchivedObsDescriptors::I8 { .. } => DescriptorEncoding::I8,
        }
    }

    pub fn pca_mean(&self) -> &'a [f32] {
        native::f32s(self.data.pca_mean.as_slice())
    }

    /// `k × G`, row-major: row `r` projects onto reduced dimension `r`.
    pub fn pca_basis(&self) -> &'a [f32] {
        native::f32s(self.data.pca_basis.as_slice())
    }

    /// All reference images' reduced global descriptors, `n_images × k`.
    pub fn global_descriptors(&self) -> &'a [f16] {
        native::f16s(self.data.global_descriptors.as_slice())
    }

    /// Reduced global descriptor of image `index` (`k` components).
    pub fn global_descriptor(&self, index: usize) -> Option<&'a [f16]> {
        let k = self.reduced_global_dim();
        self.global_descriptors()
            .get(index.checked_mul(k)?..index.checked_add(1)?.checked_mul(k)?)
    }

    pub fn points_xyz(&self) -> &'a [[f32; 3]] {
        native::f32x3s(self.data.points_xyz.as_slice())
    }

    /// CSR offsets of the point → images lists (`n_points + 1`).
    pub fn point_image_offsets(&self) -> &'a [u32] {
        native::u32s(self.data.point_image_offsets.as_slice())
    }

    /// Concatenated point → images lists.
    pub fn point_image_indices(&self) -> &'a [u32] {
        native::u32s(self.data.point_image_indices.as_slice())
    }

    /// Images observing point `point`, strictly ascending.
    pub fn point_images(&self, point: usize) -> Option<&'a [u32]> {
        let offsets = self.point_image_offsets();
        let start = *offsets.get(point)? as usize;
        let end = *offsets.get(point.checked_add(1)?)? as usize;
        self.point_image_indices().get(start..end)
    }

    /// 3D point of every observation.
    pub fn obs_points(&self) -> &'a [u32] {
        native::u32s(self.data.obs_point.as_slice())
    }

    /// Stand-in image of every observation ([`crate::map::MapData::obs_stand_in`]); empty
    /// when the map has none.
    pub fn obs_stand_ins(&self) -> &'a [u32] {
        native::u32s(self.data.obs_stand_in.as_slice())
    }

    /// Keypoint of every observation.
    pub fn obs_xy(&self) -> &'a [[f32; 2]] {
        native::f32x2s(self.data.obs_xy.as_slice())
    }

    /// Descriptors of every observation.
    pub fn obs_descriptors(&self) -> DescriptorRows<'a> {
        match &self.data.obs_desc {
            ArchivedObsDescriptors::F16(data) => DescriptorRows::F16(native::f16s(data.as_slice())),
            ArchivedObsDescriptors::I8 { data, scale } => DescriptorRows::I8 {
                data: data.as_slice(),
                scale: scale.to_native(),
            },
        }
    }

    /// Points observed by image `image`, one per observation, in observation order.
    pub fn image_points(&self, image: usize) -> Option<&'a [u32]> {
        let range = self.image(image)?.obs_range();
        self.obs_points().get(range)
    }

    /// Everything about image `image`'s observations: three contiguous runs of the map's
    /// observation arrays, so reading a place's images touches only their own pages.
    pub fn image_observations(&self, image: usize) -> Option<ObservationsView<'a>> {
        let range = self.image(image)?.obs_range();
        let dim = self.local_desc_dim();
        let desc_range = range.start * dim..range.end * dim;
        let desc = match self.obs_descriptors() {
            DescriptorRows::F16(data) => DescriptorRows::F16(data.get(desc_range)?),
            DescriptorRows::I8 { data, scale } => DescriptorRows::I8 {
                data: data.get(desc_range)?,
                scale,
            },
        };
        let stand_ins = self.obs_stand_ins();
        Some(ObservationsView {
            first: u32::try_from(range.start).ok()?,
            stand_ins: if stand_ins.is_empty() {
                stand_ins
            } else {
                stand_ins.get(range.clone())?
            },
            points: self.obs_points().get(range.clone())?,
            xy: self.obs_xy().get(range)?,
            desc,
            dim,
        })
    }

    /// Bytes taken by each component of the file, in file order, summing to the file length
    /// ("archive overhead" is rkyv's records, padding and the root).
    pub fn component_sizes(&self) -> Vec<(&'static str, u64)> {
        let d = self.data;
        let bytes = |n: usize, size: usize| (n * size) as u64;
        let params = (size_of::<ArchivedBuildParams>()
            + d.params.model_name.len()
            + d.params.tool_version.len()) as u64;
        let cameras: u64 = d
            .cameras
            .iter()
            .map(|c| (size_of::<ArchivedMapCamera>() + c.model.len() + c.params.len() * 8) as u64)
            .sum();
        let images: u64 = d
            .images
            .iter()
            .map(|i| (size_of::<ArchivedMapImage>() + i.name.len()) as u64)
            .sum();
        let obs_desc = {
            let desc = self.obs_descriptors();
            bytes(desc.len(), desc.encoding().bytes_per_component())
        };
        let mut sizes = vec![
            ("header", HEADER_LEN as u64),
            ("params", params),
            ("cameras", cameras),
            ("images", images),
            ("pca_mean", bytes(d.pca_mean.len(), 4)),
            ("pca_basis", bytes(d.pca_basis.len(), 4)),
            ("global_descriptors", bytes(d.global_descriptors.len(), 2)),
            ("points_xyz", bytes(d.points_xyz.len(), 12)),
            ("point_image_offsets", bytes(d.point_image_offsets.len(), 4)),
            ("point_image_indices", bytes(d.point_image_indices.len(), 4)),
            ("obs_point", bytes(d.obs_point.len(), 4)),
            ("obs_xy", bytes(d.obs_xy.len(), 8)),
            ("obs_desc", obs_desc),
        ];
        let accounted: u64 = sizes.iter().map(|(_, size)| size).sum();
        sizes.push((
            "archive overhead",
            self.header.file_len().saturating_sub(accounted),
        ));
        sizes
    }

    /// Counts and per-image / per-point averages.
    pub fn stats(&self) -> MapStats {
        let n_images = self.n_images();
        let n_points = self.n_points();
        let n_observations = self.n_observations();
        let per_image = self.images().iter().map(|image| image.obs_range().len());
        let ratio = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
        MapStats {
            n_cameras: self.cameras().len(),
            n_images,
            n_points,
            n_observations,
            mean_track_length: ratio(n_observations, n_points),
            mean_obs_per_image: ratio(n_observations, n_images),
            min_obs_per_image: per_image.clone().min().unwrap_or(0),
            max_obs_per_image: per_image.max().unwrap_or(0),
            file_len: self.header.file_len(),
        }
    }
}
