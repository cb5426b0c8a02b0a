//! The structural checks shared by the writer (on [`super::MapData`]) and the reader (on the
//! archive, in place). After they pass, every index the accessors follow is in range, so the
//! accessors can slice without further checks and never panic.
//!
//! Only index arrays are read here (`obs_point`, the point CSR, the image records); descriptor
//! and coordinate arrays are checked by length alone, so opening touches a small fraction of
//! the file's pages.

use super::MapError;

/// Lengths and index arrays of a map, borrowed from either representation.
#[derive(Debug)]
pub(crate) struct MapShape<'a> {
    pub local_desc_dim: u32,
    pub global_desc_dim: u32,
    pub reduced_global_dim: u32,
    pub n_cameras: usize,
    pub n_images: usize,
    pub pca_mean_len: usize,
    pub pca_basis_len: usize,
    pub global_descriptors_len: usize,
    pub n_points: usize,
    pub point_image_offsets: &'a [u32],
    pub point_image_indices: &'a [u32],
    pub obs_point: &'a [u32],
    pub obs_stand_in: &'a [u32],
    pub obs_xy_len: usize,
    pub obs_desc_len: usize,
    /// `Some(scale)` for int8 descriptors.
    pub i8_scale: Option<f32>,
}

fn lengths(
    what: &'static str,
    expected: u64,
    actual: usize,
    why: &'static str,
) -> Result<(), MapError> {
    if expected == actual as u64 {
        Ok(())
    } else {
        Err(MapError::InconsistentLengths {
            what,
            expected,
            actual: actual as u64,
            why,
        })
    }
}

fn product(a: usize, b: u32) -> u64 {
    (a as u64).saturating_mul(u64::from(b))
}

/// Runs every structural check; `images` yields `(camera, obs_start, obs_end)` per image.
pub(crate) fn check_shape(
    shape: &MapShape<'_>,
    images: impl Iterator<Item = (u32, u32, u32)>,
) -> Result<(), MapError> {
    if shape.local_desc_dim == 0 {
        return Err(MapError::InvalidParameter {
            name: "local_desc_dim",
            value: "0".into(),
            why: "descriptors need at least one component",
        });
    }
    if shape.reduced_global_dim == 0 || shape.reduced_global_dim > shape.global_desc_dim {
        return Err(MapError::InvalidParameter {
            name: "reduced_global_dim",
            value: shape.reduced_global_dim.to_string(),
            why: "must be between 1 and global_desc_dim",
        });
    }
    if let Some(scale) = shape.i8_scale
        && !(scale.is_finite() && scale > 0.0)
    {
        return Err(MapError::InvalidParameter {
            name: "obs_desc scale",
            value: scale.to_string(),
            why: "int8 descriptor scale must be finite and positive",
        });
    }
    lengths(
        "pca_mean",
        u64::from(shape.global_desc_dim),
        shape.pca_mean_len,
        "G = global_desc_dim",
    )?;
    lengths(
        "pca_basis",
        u64::from(shape.reduced_global_dim) * u64::from(shape.global_desc_dim),
        shape.pca_basis_len,
        "k × G",
    )?;
    lengths(
        "global_descriptors",
        product(shape.n_images, shape.reduced_global_dim),
        shape.global_descriptors_len,
        "n_images × k",
    )?;
    let n_obs = shape.obs_point.len();
    lengths(
        "obs_xy",
        n_obs as u64,
        shape.obs_xy_len,
        "one keypoint per observation",
    )?;
    lengths(
        "obs_desc",
        product(n_obs, shape.local_desc_dim),
        shape.obs_desc_len,
        "n_obs × D",
    )?;
    if !shape.obs_stand_in.is_empty() {
        lengths(
            "obs_stand_in",
            n_obs as u64,
            shape.obs_stand_in.len(),
            "empty, or one entry per observation",
        )?;
    }
    lengths(
        "point_image_offsets",
        shape.n_points as u64 + 1,
        shape.point_image_offsets.len(),
        "n_points + 1 CSR offsets",
    )?;
    // u32 indices must be able to address every array they index.
    for (what, len) in [
        ("images", shape.n_images),
        ("points_xyz", shape.n_points),
        ("obs_point", n_obs),
        ("point_image_indices", shape.point_image_indices.len()),
    ] {
        if len > u32::MAX as usize {
            return Err(MapError::InconsistentLengths {
                what,
                expected: u64::from(u32::MAX),
                actual: len as u64,
                why: "u32 indices address at most 2^32 - 1 entries",
            });
        }
    }

    let mut expected_start = 0u64;
    let mut image_count = 0usize;
    for (image, (camera, start, end)) in images.enumerate() {
        image_count += 1;
        if camera as usize >= shape.n_cameras {
            return Err(MapError::IndexOutOfRange {
                array: "images.camera",
                position: image as u64,
                index: u64::from(camera),
                target: "cameras",
                len: shape.n_cameras as u64,
            });
        }
        if u64::from(start) != expected_start {
            return Err(MapError::ObservationsNotGrouped {
                image: image as u64,
                start: u64::from(start),
                expected: expected_start,
            });
        }
        if end < start || end as usize > n_obs {
            return Err(MapError::IndexOutOfRange {
                array: "images.obs_end",
                position: image as u64,
                index: u64::from(end),
                target: "observations",
                len: n_obs as u64,
            });
        }
        if let Some(stand_ins) = shape.obs_stand_in.get(start as usize..end as usize) {
            check_stand_ins(stand_ins, image, start, shape.n_images)?;
        }
        expected_start = u64::from(end);
    }
    lengths(
        "images",
        shape.n_images as u64,
        image_count,
        "image records",
    )?;
    if expected_start != n_obs as u64 {
        return Err(MapError::InconsistentLengths {
            what: "observations covered by images",
            expected: n_obs as u64,
            actual: expected_start,
            why: "images' observation ranges must cover every observation",
        });
    }

    if let Some((position, &index)) = shape
        .obs_point
        .iter()
        .enumerate()
        .find(|&(_, &p)| p as usize >= shape.n_points)
    {
        return Err(MapError::IndexOutOfRange {
            array: "obs_point",
            position: position as u64,
            index: u64::from(index),
            target: "points_xyz",
            len: shape.n_points as u64,
        });
    }

    check_point_images(shape)
}

/// Checks one image's stand-in images: each [`NO_STAND_IN`](super::NO_STAND_IN) or another
/// existing image, rows without a stand-in first, then by ascending stand-in image (the order
/// the matcher's contiguous runs rely on).
fn check_stand_ins(
    stand_ins: &[u32],
    image: usize,
    start: u32,
    n_images: usize,
) -> Result<(), MapError> {
    // NO_STAND_IN (u32::MAX) sorts first: the key wraps it to 0 and shifts every image up by 1.
    let key = |v: u32| u64::from(v.wrapping_add(1));
    for (offset, &value) in stand_ins.iter().enumerate() {
        let position = u64::from(start) + offset as u64;
        if offset > 0 && key(stand_ins[offset - 1]) > key(value) {
            return Err(MapError::NotSorted {
                array: "obs_stand_in",
                order: "rows without a stand-in first, then ascending, within each image",
                position,
                previous: u64::from(stand_ins[offset - 1]),
                value: u64::from(value),
            });
        }
        if value == super::NO_STAND_IN {
            continue;
        }
        if value as usize >= n_images {
            return Err(MapError::IndexOutOfRange {
                array: "obs_stand_in",
                position,
                index: u64::from(value),
                target: "images",
                len: n_images as u64,
            });
        }
        if value as usize == image {
            return Err(MapError::InvalidData {
                what: format!(
                    "observation {position} of image {image} names its own image as its stand-in"
                ),
            });
        }
    }
    Ok(())
}

/// Checks the point → images CSR: offsets start at 0, never decrease, end at the index count;
/// each point's image list is strictly ascending (so it can be binary searched and has no
/// duplicates) and names existing images.
fn check_point_images(shape: &MapShape<'_>) -> Result<(), MapError> {
    let offsets = shape.point_image_offsets;
    let indices = shape.point_image_indices;
    if let Some(&first) = offsets.first()
        && first != 0
    {
        return Err(MapError::NotSorted {
            array: "point_image_offsets",
            order: "a CSR index starting at 0",
            position: 0,
            previous: 0,
            value: u64::from(first),
        });
    }
    for (position, pair) in offsets.windows(2).enumerate() {
        let (start, end) = (pair[0], pair[1]);
        if end < start {
            return Err(MapError::NotSorted {
                array: "point_image_offsets",
                order: "non-decreasing",
                position: position as u64 + 1,
                previous: u64::from(start),
                value: u64::from(end),
            });
        }
        if end as usize > indices.len() {
            return Err(MapError::IndexOutOfRange {
                array: "point_image_offsets",
                position: position as u64 + 1,
                index: u64::from(end),
                target: "point_image_indices",
                len: indices.len() as u64,
            });
        }
        let list = &indices[start as usize..end as usize];
        for (k, &image) in list.iter().enumerate() {
            if image as usize >= shape.n_images {
                return Err(MapError::IndexOutOfRange {
                    array: "point_image_indices",
                    position: u64::from(start) + k as u64,
                    index: u64::from(image),
                    target: "images",
                    len: shape.n_images as u64,
                });
            }
            if k > 0 && list[k - 1] >= image {
                return Err(MapError::NotSorted {
                    array: "point_image_indices",
                    order: "strictly ascending within each point",
                    position: u64::from(start) + k as u64,
                    previous: u64::from(list[k - 1]),
                    value: u64::from(image),
                });
            }
        }
    }
    let last = offsets.last().copied().unwrap_or(0);
    lengths(
        "point_image_indices",
        u64::from(last),
        indices.len(),
        "the last CSR offset",
    )
}
