//! Writing a map and reading it back in place gives exactly what was written.
#![allow(clippy::unwrap_used, clippy::panic)]

mod common;

use half::f16;
use hfloc_map::map::header::{FORMAT_VERSION, HEADER_LEN, MAGIC};
use hfloc_map::map::{
    DescriptorEncoding, DescriptorRows, Map, MapData, MapError, MapView, ObsDescriptors,
    OpenOptions, write_map,
};
use hfloc_map::synthetic::{SyntheticSpec, synthetic_map};

fn assert_view_matches(view: &MapView<'_>, data: &MapData) {
    assert_eq!(view.n_images(), data.images.len());
    assert_eq!(view.n_points(), data.points_xyz.len());
    assert_eq!(view.n_observations(), data.obs_point.len());

    let params = view.params();
    assert_eq!(params.model_name(), data.params.model_name);
    assert_eq!(params.model_xxh3(), data.params.model_xxh3);
    assert_eq!(params.input_width(), data.params.input_width);
    assert_eq!(params.input_height(), data.params.input_height);
    assert_eq!(params.global_model_xxh3(), data.params.global_model_xxh3);
    assert_eq!(
        (params.global_input_width(), params.global_input_height()),
        (
            data.params.global_input_width,
            data.params.global_input_height
        )
    );
    assert_eq!(params.detector(), data.params.detector);
    assert_eq!(params.local_desc_dim(), data.params.local_desc_dim);
    assert_eq!(params.global_desc_dim(), data.params.global_desc_dim);
    assert_eq!(params.reduced_global_dim(), data.params.reduced_global_dim);
    assert_eq!(params.tool_version(), data.params.tool_version);

    assert_eq!(view.cameras().len(), data.cameras.len());
    for (archived, camera) in view.cameras().iter().zip(&data.cameras) {
        assert_eq!(archived.model(), camera.model);
        assert_eq!(
            (archived.width(), archived.height()),
            (camera.width, camera.height)
        );
        assert_eq!(archived.params(), camera.params.as_slice());
    }
    for (i, (archived, image)) in view.images().iter().zip(&data.images).enumerate() {
        assert_eq!(archived.name(), image.name);
        assert_eq!(archived.camera(), image.camera);
        assert_eq!(archived.qvec(), image.qvec);
        assert_eq!(archived.tvec(), image.tvec);
        let range = image.obs_start as usize..image.obs_end as usize;
        assert_eq!(archived.obs_range(), range);
        assert_eq!(view.image_index(&image.name), Some(i));

        let obs = view.image_observations(i).unwrap();
        assert_eq!(obs.first as usize, range.start);
        assert_eq!(obs.points, &data.obs_point[range.clone()]);
        assert_eq!(obs.xy, &data.obs_xy[range.clone()]);
        assert_eq!(obs.dim, data.params.local_desc_dim as usize);
        let d = obs.dim;
        match (obs.desc, &data.obs_desc) {
            (DescriptorRows::F16(rows), ObsDescriptors::F16(all)) => {
                assert_eq!(rows, &all[range.start * d..range.end * d]);
            }
            (
                DescriptorRows::I8 { data: rows, scale },
                ObsDescriptors::I8 {
                    data: all,
                    scale: s,
                },
            ) => {
                assert_eq!(rows, &all[range.start * d..range.end * d]);
                assert_eq!(scale, *s);
            }
            (got, _) => panic!("descriptor encoding changed: {:?}", got.encoding()),
        }
        assert_eq!(view.image_points(i), Some(&data.obs_point[range]));
        let k = data.params.reduced_global_dim as usize;
        assert_eq!(
            view.global_descriptor(i),
            Some(&data.global_descriptors[i * k..(i + 1) * k])
        );
    }
    assert_eq!(view.pca_mean(), data.pca_mean.as_slice());
    assert_eq!(view.pca_basis(), data.pca_basis.as_slice());
    assert_eq!(
        view.global_descriptors(),
        data.global_descriptors.as_slice()
    );
    assert_eq!(view.points_xyz(), data.points_xyz.as_slice());
    assert_eq!(
        view.point_image_offsets(),
        data.point_image_offsets.as_slice()
    );
    assert_eq!(
        view.point_image_indices(),
        data.point_image_indices.as_slice()
    );
    for p in 0..data.points_xyz.len() {
        let range = data.point_image_offsets[p] as usize..data.point_image_offsets[p + 1] as usize;
        assert_eq!(view.point_images(p), Some(&data.point_image_indices[range]));
    }
    assert_eq!(view.descriptor_encoding(), data.obs_desc.encoding());
}

#[test]
fn f16_map_reads_back_exactly_what_was_written() {
    let (_dir, path, data) = common::small_map_file();
    let map = Map::open(&path).unwrap();
    assert_view_matches(&map.view(), &data);
}

#[test]
fn int8_map_reads_back_exactly_what_was_written() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("i8.hfmap");
    let data = synthetic_map(&SyntheticSpec {
        encoding: DescriptorEncoding::I8,
        ..SyntheticSpec::small()
    });
    write_map(&path, &data).unwrap();
    let map = Map::open(&path).unwrap();
    assert_eq!(map.view().descriptor_encoding(), DescriptorEncoding::I8);
    assert_view_matches(&map.view(), &data);
}

#[test]
fn map_without_points_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("poses-only.hfmap");
    let data = synthetic_map(&SyntheticSpec {
        n_points: 0,
        ..SyntheticSpec::small()
    });
    write_map(&path, &data).unwrap();
    let map = Map::open(&path).unwrap();
    assert_view_matches(&map.view(), &data);
    assert!(map.view().image_observations(0).unwrap().is_empty());
}

#[test]
fn file_starts_with_the_documented_header() {
    let (_dir, path, _) = common::small_map_file();
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(bytes[..8], MAGIC);
    assert_eq!(
        u32::from_le_bytes(bytes[8..12].try_into().unwrap()),
        FORMAT_VERSION
    );
    assert_eq!(
        u64::from_le_bytes(bytes[16..24].try_into().unwrap()),
        HEADER_LEN as u64
    );
    let payload_len = u64::from_le_bytes(bytes[24..32].try_into().unwrap());
    assert_eq!(payload_len + HEADER_LEN as u64, bytes.len() as u64);
    let checksum = u64::from_le_bytes(bytes[32..40].try_into().unwrap());
    assert_eq!(checksum, xxhash_rust::xxh3::xxh3_64(&bytes[HEADER_LEN..]));
    assert!(bytes[40..64].iter().all(|&b| b == 0));
}

#[test]
fn out_of_range_indices_give_none_not_a_panic() {
    let (_dir, path, data) = common::small_map_file();
    let map = Map::open(&path).unwrap();
    let view = map.view();
    let n = data.images.len();
    assert!(view.image(n).is_none());
    assert!(view.image_observations(n).is_none());
    assert!(view.image_points(usize::MAX).is_none());
    assert!(view.point_images(data.points_xyz.len()).is_none());
    assert!(view.global_descriptor(usize::MAX).is_none());
    assert!(view.global_descriptor(n).is_none());
    assert!(view.point_images(usize::MAX).is_none());
    assert!(view.global_descriptor(n).is_none());
    assert!(view.point_images(usize::MAX).is_none());
    assert!(view.image_index("not-an-image.png").is_none());
}

#[test]
fn component_sizes_add_up_to_the_file_length() {
    let (_dir, path, data) = common::small_map_file();
    let map = Map::open(&path).unwrap();
    let sizes = map.view().component_sizes();
    let total: u64 = sizes.iter().map(|(_, size)| size).sum();
    assert_eq!(total, map.file_len());
    let get = |name: &str| {
        sizes
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, s)| *s)
            .unwrap()
    };
    assert_eq!(get("header"), 64);
    assert_eq!(get("obs_desc"), (data.obs_desc.len() * 2) as u64);
    assert_eq!(get("points_xyz"), (data.points_xyz.len() * 12) as u64);
    assert!(get("archive overhead") < 2048, "{sizes:?}");
}

#[test]
fn stats_count_tracks_and_observations_per_image() {
    let (_dir, path, data) = common::small_map_file();
    let map = Map::open(&path).unwrap();
    let stats = map.view().stats();
    assert_eq!(stats.n_cameras, 2);
    assert_eq!(stats.n_images, 12);
    assert_eq!(stats.n_points, 150);
    assert_eq!(stats.n_observations, 12 * 40);
    assert_eq!(stats.min_obs_per_image, 40);
    assert_eq!(stats.max_obs_per_image, 40);
    assert!((stats.mean_obs_per_image - 40.0).abs() < 1e-12);
    assert!((stats.mean_track_length - 480.0 / 150.0).abs() < 1e-12);
    assert_eq!(stats.file_len, std::fs::metadata(&path).unwrap().len());
    assert_eq!(data.obs_point.len(), stats.n_observations);
}

#[test]
fn validating_an_aligned_buffer_gives_the_same_view_as_opening_the_file() {
    let (_dir, path, data) = common::small_map_file();
    let bytes = common::aligned(&std::fs::read(&path).unwrap());
    let view = MapView::from_bytes(&bytes, OpenOptions::default()).unwrap();
    assert_view_matches(&view, &data);
}

#[test]
fn misaligned_buffer_is_refused_with_its_own_error() {
    let (_dir, path, _) = common::small_map_file();
    let file = std::fs::read(&path).unwrap();
    let mut shifted = common::aligned(&[0u8]);
    shifted.extend_from_slice(&file);
    let err = MapView::from_bytes(&shifted[1..], OpenOptions::default()).unwrap_err();
    assert!(
        matches!(err, MapError::Misaligned { required: 16, .. }),
        "{err}"
    );
}

#[test]
fn opening_without_checksum_reads_the_same_data() {
    let (_dir, path, data) = common::small_map_file();
    let map = Map::open_with(
        &path,
        OpenOptions {
            verify_checksum: false,
        },
    )
    .unwrap();
    assert_view_matches(&map.view(), &data);
}

#[test]
fn f16_values_keep_their_bits() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bits.hfmap");
    let mut data = synthetic_map(&SyntheticSpec::small());
    data.global_descriptors[0] = f16::from_f32(-0.0);
    data.global_descriptors[1] = f16::MIN_POSITIVE_SUBNORMAL;
    data.global_descriptors[2] = f16::MAX;
    write_map(&path, &data).unwrap();
    let map = Map::open(&path).unwrap();
    let got: Vec<u16> = map.view().global_descriptors()[..3]
        .iter()
        .map(|v| v.to_bits())
        .collect();
    let want: Vec<u16> = data.global_descriptors[..3]
        .iter()
        .map(|v| v.to_bits())
        .collect();
    assert_eq!(got, want);
}
