//! Damaged map files are refused on open, each kind of damage with its own error variant.
#![allow(clippy::unwrap_used, clippy::panic)]

mod common;

use hfloc_map::map::header::{FORMAT_VERSION, HEADER_LEN};
use hfloc_map::map::{Map, MapError, MapView, NO_STAND_IN, ObsDescriptors, OpenOptions};
use hfloc_map::synthetic::{SyntheticSpec, synthetic_map};

const NO_CHECKSUM: OpenOptions = OpenOptions {
    verify_checksum: false,
};

fn small_file_bytes() -> (tempfile::TempDir, Vec<u8>) {
    let (dir, path, _) = common::small_map_file();
    let bytes = std::fs::read(path).unwrap();
    (dir, bytes)
}

fn open_damaged(dir: &tempfile::TempDir, bytes: &[u8], options: OpenOptions) -> MapError {
    let path = common::write_bytes(dir.path(), "damaged.hfmap", bytes);
    Map::open_with(&path, options).unwrap_err()
}

#[test]
fn file_cut_anywhere_is_refused_as_truncated() {
    let (dir, bytes) = small_file_bytes();
    let len = bytes.len();
    for cut in [0, 1, 7, 8, 40, 63, 64, 65, 200, len / 2, len - 16, len - 1] {
        let err = open_damaged(&dir, &bytes[..cut], OpenOptions::default());
        match err {
            MapError::Truncated { expected, actual } => {
                assert_eq!(actual, cut as u64);
                let want = if cut < HEADER_LEN { HEADER_LEN } else { len };
                assert_eq!(expected, want as u64, "cut at {cut}");
            }
            other => panic!("cut at {cut}: expected Truncated, got {other}"),
        }
    }
}

#[test]
fn wrong_magic_is_refused() {
    let (dir, mut bytes) = small_file_bytes();
    bytes[0..8].copy_from_slice(b"GGUF\0\0\0\0");
    let err = open_damaged(&dir, &bytes, OpenOptions::default());
    assert!(
        matches!(&err, MapError::WrongMagic { found } if found.as_slice() == b"GGUF\0\0\0\0"),
        "{err}"
    );
    assert!(err.to_string().contains("HFLOCMAP"), "{err}");
}

#[test]
fn flipped_magic_byte_is_refused_as_wrong_magic() {
    let (dir, mut bytes) = small_file_bytes();
    bytes[3] ^= 0x20;
    let err = open_damaged(&dir, &bytes, OpenOptions::default());
    assert!(matches!(err, MapError::WrongMagic { .. }), "{err}");
}

#[test]
fn unknown_version_is_refused_naming_found_and_supported() {
    let (dir, mut bytes) = small_file_bytes();
    bytes[8..12].copy_from_slice(&7u32.to_le_bytes());
    let err = open_damaged(&dir, &bytes, OpenOptions::default());
    assert!(
        matches!(
            err,
            MapError::UnsupportedVersion {
                found: 7,
                supported: FORMAT_VERSION
            }
        ),
        "{err}"
    );
    let message = err.to_string();
    assert!(
        message.contains('7') && message.contains(&FORMAT_VERSION.to_string()),
        "{message}"
    );
}

#[test]
fn version_1_map_is_refused_with_a_rebuild_hint() {
    let (dir, mut bytes) = small_file_bytes();
    bytes[8..12].copy_from_slice(&1u32.to_le_bytes());
    let message = open_damaged(&dir, &bytes, OpenOptions::default()).to_string();
    assert!(
        message.contains("version 1") && message.contains("hfmap build"),
        "{message}"
    );
}

#[test]
fn edited_payload_length_larger_than_file_is_refused_as_truncated() {
    let (dir, mut bytes) = small_file_bytes();
    let len = bytes.len() as u64;
    let payload_len = len - HEADER_LEN as u64;
    bytes[24..32].copy_from_slice(&(payload_len + 4096).to_le_bytes());
    let err = open_damaged(&dir, &bytes, OpenOptions::default());
    assert!(
        matches!(err, MapError::Truncated { expected, actual } if expected == len + 4096 && actual == len),
        "{err}"
    );
}

#[test]
fn edited_payload_length_smaller_than_file_is_refused_as_trailing_bytes() {
    let (dir, mut bytes) = small_file_bytes();
    let len = bytes.len() as u64;
    bytes[24..32].copy_from_slice(&(len - HEADER_LEN as u64 - 16).to_le_bytes());
    let err = open_damaged(&dir, &bytes, OpenOptions::default());
    assert!(
        matches!(err, MapError::TrailingBytes { expected, actual } if expected == len - 16 && actual == len),
        "{err}"
    );
}

#[test]
fn appended_garbage_is_refused_as_trailing_bytes() {
    let (dir, mut bytes) = small_file_bytes();
    bytes.extend_from_slice(b"garbage");
    let err = open_damaged(&dir, &bytes, OpenOptions::default());
    assert!(matches!(err, MapError::TrailingBytes { .. }), "{err}");
}

#[test]
fn edited_payload_offset_is_refused() {
    let (dir, mut bytes) = small_file_bytes();
    bytes[16..24].copy_from_slice(&128u64.to_le_bytes());
    let err = open_damaged(&dir, &bytes, OpenOptions::default());
    assert!(
        matches!(
            err,
            MapError::BadPayloadOffset {
                found: 128,
                expected: 64
            }
        ),
        "{err}"
    );
}

#[test]
fn set_flag_bit_is_refused_as_unsupported_flags() {
    let (dir, mut bytes) = small_file_bytes();
    bytes[14] ^= 0x01;
    let err = open_damaged(&dir, &bytes, OpenOptions::default());
    assert!(
        matches!(
            err,
            MapError::UnsupportedFlags {
                found: 0x0001_0000,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn flipped_reserved_header_byte_is_refused() {
    let (dir, mut bytes) = small_file_bytes();
    bytes[63] ^= 0xFF;
    let err = open_damaged(&dir, &bytes, OpenOptions::default());
    assert!(
        matches!(
            err,
            MapError::ReservedNotZero {
                offset: 63,
                value: 0xFF
            }
        ),
        "{err}"
    );
}

#[test]
fn flipped_checksum_field_is_refused_as_checksum_mismatch() {
    let (dir, mut bytes) = small_file_bytes();
    bytes[35] ^= 0x10;
    let err = open_damaged(&dir, &bytes, OpenOptions::default());
    assert!(matches!(err, MapError::ChecksumMismatch { .. }), "{err}");
}

#[test]
fn flipped_payload_bytes_are_refused_as_checksum_mismatch() {
    let (dir, bytes) = small_file_bytes();
    let len = bytes.len();
    for position in [
        HEADER_LEN,
        HEADER_LEN + 1,
        len / 3,
        len / 2,
        len - 40,
        len - 1,
    ] {
        let mut damaged = bytes.clone();
        damaged[position] ^= 0x01;
        let err = open_damaged(&dir, &damaged, OpenOptions::default());
        assert!(
            matches!(err, MapError::ChecksumMismatch { stored, computed } if stored != computed),
            "flip at {position}: {err}"
        );
    }
}

#[test]
fn damaged_archive_structure_is_refused_by_bytecheck_without_checksum() {
    let (dir, bytes) = small_file_bytes();
    // The root record sits at the very end of the payload; its relative pointers and lengths
    // are what bytecheck validates. Flipping high bits there must be caught structurally.
    let root_len = size_of::<hfloc_map::map::ArchivedMapData>();
    let mut refused_by_bytecheck = 0;
    for position in bytes.len() - root_len..bytes.len() {
        let mut damaged = bytes.clone();
        damaged[position] ^= 0x80;
        let buffer = common::aligned(&damaged);
        // A flip can also land in a plain number (a length that the index checks then
        // refuse, a float, padding): those must simply not panic.
        if let Err(MapError::ArchiveInvalid { message }) = MapView::from_bytes(&buffer, NO_CHECKSUM)
        {
            assert!(!message.is_empty());
            refused_by_bytecheck += 1;
        }
    }
    assert!(
        refused_by_bytecheck > 4,
        "only {refused_by_bytecheck} flips were caught by bytecheck"
    );
    // Archived records are repr(C) and an ArchivedVec is (i32 relative pointer, u32 length):
    // a length grown past the buffer must be refused before anything reads it.
    let root_start = bytes.len() - root_len;
    let len_msb = root_start + std::mem::offset_of!(hfloc_map::map::ArchivedMapData, obs_point) + 7;
    let mut damaged = bytes.clone();
    damaged[len_msb] ^= 0x40;
    let err = open_damaged(&dir, &damaged, NO_CHECKSUM);
    assert!(matches!(err, MapError::ArchiveInvalid { .. }), "{err}");
}

/// Finds where `slice` lives inside `file`.
fn offset_in(file: &[u8], slice: *const u8) -> usize {
    slice as usize - file.as_ptr() as usize
}

#[test]
fn observation_pointing_past_the_points_is_refused_as_index_out_of_range() {
    let (dir, bytes) = small_file_bytes();
    let buffer = common::aligned(&bytes);
    let view = MapView::from_bytes(&buffer, OpenOptions::default()).unwrap();
    let at = offset_in(&buffer, view.obs_points()[5..].as_ptr().cast());
    let mut damaged = bytes.clone();
    damaged[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    common::fix_checksum(&mut damaged);
    let err = open_damaged(&dir, &damaged, OpenOptions::default());
    assert!(
        matches!(
            err,
            MapError::IndexOutOfRange {
                array: "obs_point",
                position: 5,
                index: 0xFFFF_FFFF,
                len: 150,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn point_listing_a_missing_image_is_refused_as_index_out_of_range() {
    let (dir, bytes) = small_file_bytes();
    let buffer = common::aligned(&bytes);
    let view = MapView::from_bytes(&buffer, OpenOptions::default()).unwrap();
    let at = offset_in(&buffer, view.point_image_indices().as_ptr().cast());
    let mut damaged = bytes.clone();
    damaged[at..at + 4].copy_from_slice(&12u32.to_le_bytes());
    common::fix_checksum(&mut damaged);
    let err = open_damaged(&dir, &damaged, OpenOptions::default());
    assert!(
        matches!(
            err,
            MapError::IndexOutOfRange {
                array: "point_image_indices",
                index: 12,
                len: 12,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn decreasing_csr_offset_is_refused_as_not_sorted() {
    let (dir, bytes) = small_file_bytes();
    let buffer = common::aligned(&bytes);
    let view = MapView::from_bytes(&buffer, OpenOptions::default()).unwrap();
    let at = offset_in(&buffer, view.point_image_offsets()[3..].as_ptr().cast());
    let mut damaged = bytes.clone();
    damaged[at..at + 4].copy_from_slice(&0u32.to_le_bytes());
    common::fix_checksum(&mut damaged);
    let err = open_damaged(&dir, &damaged, OpenOptions::default());
    assert!(
        matches!(
            err,
            MapError::NotSorted {
                array: "point_image_offsets",
                position: 3,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn descriptor_array_not_n_obs_by_dim_is_refused_as_inconsistent_lengths() {
    let mut data = synthetic_map(&SyntheticSpec::small());
    if let ObsDescriptors::F16(values) = &mut data.obs_desc {
        values.truncate(values.len() - 32);
    }
    let file = common::aligned(&common::unchecked_file_bytes(&data));
    let err = MapView::from_bytes(&file, OpenOptions::default()).unwrap_err();
    assert!(
        matches!(err, MapError::InconsistentLengths { what: "obs_desc", expected, actual, .. }
            if expected == 480 * 32 && actual == 479 * 32),
        "{err}"
    );
    assert!(matches!(
        data.validate(),
        Err(MapError::InconsistentLengths {
            what: "obs_desc",
            ..
        })
    ));
}

#[test]
fn image_with_missing_camera_is_refused_as_index_out_of_range() {
    let mut data = synthetic_map(&SyntheticSpec::small());
    data.images[4].camera = 9;
    let file = common::aligned(&common::unchecked_file_bytes(&data));
    let err = MapView::from_bytes(&file, OpenOptions::default()).unwrap_err();
    assert!(
        matches!(
            err,
            MapError::IndexOutOfRange {
                array: "images.camera",
                position: 4,
                index: 9,
                len: 2,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn observations_not_grouped_by_image_are_refused() {
    let mut data = synthetic_map(&SyntheticSpec::small());
    data.images[2].obs_start += 1;
    let file = common::aligned(&common::unchecked_file_bytes(&data));
    let err = MapView::from_bytes(&file, OpenOptions::default()).unwrap_err();
    assert!(
        matches!(
            err,
            MapError::ObservationsNotGrouped {
                image: 2,
                start: 81,
                expected: 80
            }
        ),
        "{err}"
    );
}

#[test]
fn image_range_past_the_observations_is_refused_as_index_out_of_range() {
    let mut data = synthetic_map(&SyntheticSpec::small());
    let last = data.images.len() - 1;
    data.images[last].obs_end += 1;
    let file = common::aligned(&common::unchecked_file_bytes(&data));
    let err = MapView::from_bytes(&file, OpenOptions::default()).unwrap_err();
    assert!(
        matches!(
            err,
            MapError::IndexOutOfRange {
                array: "images.obs_end",
                ..
            }
        ),
        "{err}"
    );
}

/// The small synthetic map where each observation of image 1 has as stand-in the first other
/// image that sees its point, image 1's rows reordered as the map compiler orders them.
fn map_with_stand_ins() -> hfloc_map::MapData {
    let mut data = synthetic_map(&SyntheticSpec::small());
    let (start, end) = (
        data.images[1].obs_start as usize,
        data.images[1].obs_end as usize,
    );
    let stand_in_of = |row: usize| {
        let p = data.obs_point[row] as usize;
        let images = &data.point_image_indices
            [data.point_image_offsets[p] as usize..data.point_image_offsets[p + 1] as usize];
        images
            .iter()
            .copied()
            .find(|&i| i != 1)
            .unwrap_or(NO_STAND_IN)
    };
    let mut rows: Vec<(u32, usize)> = (start..end)
        .map(|row| (stand_in_of(row).wrapping_add(1), row))
        .collect();
    rows.sort_unstable();
    let dim = data.params.local_desc_dim as usize;
    let ObsDescriptors::F16(desc) = &data.obs_desc else {
        panic!("the small synthetic map stores f16 descriptors");
    };
    let mut reordered = desc.clone();
    let (points, xy) = (data.obs_point.clone(), data.obs_xy.clone());
    data.obs_stand_in = vec![NO_STAND_IN; data.obs_point.len()];
    for (offset, &(key, row)) in rows.iter().enumerate() {
        let to = start + offset;
        data.obs_point[to] = points[row];
        data.obs_xy[to] = xy[row];
        data.obs_stand_in[to] = key.wrapping_sub(1);
        reordered[to * dim..(to + 1) * dim].copy_from_slice(&desc[row * dim..(row + 1) * dim]);
    }
    data.obs_desc = ObsDescriptors::F16(reordered);
    data
}

#[test]
fn a_map_with_stand_ins_ordered_within_each_image_opens() {
    let data = map_with_stand_ins();
    data.validate().unwrap();
    let file = common::aligned(&common::unchecked_file_bytes(&data));
    let view = MapView::from_bytes(&file, OpenOptions::default()).unwrap();
    let obs = view.image_observations(1).unwrap();
    assert_eq!(obs.stand_ins.len(), obs.len());
    assert!(obs.stand_ins.iter().any(|&s| s != NO_STAND_IN));
}

#[test]
fn stand_ins_that_are_out_of_order_own_or_missing_images_or_short_are_refused() {
    let data = map_with_stand_ins();
    let image = &data.images[1];
    let (start, last) = (image.obs_start as usize, image.obs_end as usize - 1);
    assert_ne!(
        data.obs_stand_in[last], NO_STAND_IN,
        "the last row has a stand-in"
    );
    let refused = |edit: &dyn Fn(&mut hfloc_map::MapData)| {
        let mut data = map_with_stand_ins();
        edit(&mut data);
        let file = common::aligned(&common::unchecked_file_bytes(&data));
        MapView::from_bytes(&file, OpenOptions::default()).unwrap_err()
    };
    // A searched row after rows with a stand-in.
    let err = refused(&|d| d.obs_stand_in[last] = NO_STAND_IN);
    assert!(
        matches!(
            err,
            MapError::NotSorted {
                array: "obs_stand_in",
                ..
            }
        ),
        "{err}"
    );
    let err = refused(&|d| d.obs_stand_in[start] = 1);
    assert!(err.to_string().contains("its own image"), "{err}");
    let err = refused(&|d| d.obs_stand_in[start] = 9_999);
    assert!(
        matches!(
            err,
            MapError::IndexOutOfRange {
                array: "obs_stand_in",
                ..
            }
        ),
        "{err}"
    );
    let err = refused(&|d| {
        d.obs_stand_in.pop();
    });
    assert!(
        matches!(
            err,
            MapError::InconsistentLengths {
                what: "obs_stand_in",
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn pca_basis_of_the_wrong_size_is_refused_as_inconsistent_lengths() {
    let mut data = synthetic_map(&SyntheticSpec::small());
    data.pca_basis.pop();
    let file = common::aligned(&common::unchecked_file_bytes(&data));
    let err = MapView::from_bytes(&file, OpenOptions::default()).unwrap_err();
    assert!(
        matches!(
            err,
            MapError::InconsistentLengths {
                what: "pca_basis",
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn non_positive_int8_scale_is_refused_as_invalid_parameter() {
    let mut data = synthetic_map(&SyntheticSpec {
        encoding: hfloc_map::map::DescriptorEncoding::I8,
        ..SyntheticSpec::small()
    });
    if let ObsDescriptors::I8 { scale, .. } = &mut data.obs_desc {
        *scale = 0.0;
    }
    let file = common::aligned(&common::unchecked_file_bytes(&data));
    let err = MapView::from_bytes(&file, OpenOptions::default()).unwrap_err();
    assert!(
        matches!(
            err,
            MapError::InvalidParameter {
                name: "obs_desc scale",
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn random_garbage_after_a_valid_header_is_refused_without_panicking() {
    let (_dir, bytes) = small_file_bytes();
    let mut state = 0x1234_5678_u64;
    for _ in 0..200 {
        let mut damaged = bytes.clone();
        for _ in 0..8 {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let position = HEADER_LEN + (state >> 33) as usize % (bytes.len() - HEADER_LEN);
            damaged[position] = (state >> 17) as u8;
        }
        common::fix_checksum(&mut damaged);
        let buffer = common::aligned(&damaged);
        // Either refused with an error or, if only values changed, accepted: never a panic,
        // and every accessor stays in bounds.
        if let Ok(view) = MapView::from_bytes(&buffer, OpenOptions::default()) {
            for i in 0..view.n_images() {
                let obs = view.image_observations(i).unwrap();
                assert_eq!(obs.points.len(), obs.xy.len());
                assert_eq!(obs.desc.len(), obs.points.len() * obs.dim);
            }
        }
    }
}
