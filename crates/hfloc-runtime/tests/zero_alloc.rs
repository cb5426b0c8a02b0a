//! After warm-up, a `localize` call — inference included — never reaches the system allocator.
//!
//! The test binary installs the frame arena as its global allocator, as the device binary
//! does, localizes 20 real frames against a map shaped for the CI test model, and counts
//! this thread's calls to the system allocator.

use std::path::PathBuf;

use half::f16;
use hfloc_core::camera::Camera;
use hfloc_map::map::{BuildParams, MapCamera, MapData, MapImage, ObsDescriptors};
use hfloc_map::{Map, write_map};
use hfloc_net::arena::{self, FrameArena};
use hfloc_net::{
    DetectorConfig, FeatureExtractor, GrayImage, ModelConfig, ModelSet, declared_input_size,
    load_gray,
};
use hfloc_runtime::localizer::{Localizer, LocalizerConfig};

#[global_allocator]
static ALLOCATOR: FrameArena = FrameArena::new();

fn root() -> PathBuf {
    hfloc_testkit::manifest_dir!().join("../..")
}

/// A deterministic map with the test model's dimensions: 12 images, 300 observations each.
fn synthetic_map(width: u32, height: u32, dim: usize, global_dim: usize) -> MapData {
    let (n_images, per_image, n_points, k) = (12usize, 300usize, 1200usize, 8usize);
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f32 / (1u64 << 53) as f32 - 0.5
    };
    let mut images = Vec::new();
    let mut obs_point = Vec::new();
    let mut point_images = vec![Vec::new(); n_points];
    for i in 0..n_images {
        let start = obs_point.len() as u32;
        for j in 0..per_image {
            let p = (i * 97 + j) % n_points;
            obs_point.push(p as u32);
            point_images[p].push(i as u32);
        }
        images.push(MapImage {
            name: format!("ref{i:02}.jpg"),
            camera: 0,
            qvec: [1.0, 0.0, 0.0, 0.0],
            tvec: [i as f64 * 0.5, 0.0, 0.0],
            obs_start: start,
            obs_end: obs_point.len() as u32,
        });
    }
    let mut offsets = vec![0u32];
    let mut indices = Vec::new();
    for list in &mut point_images {
        list.sort_unstable();
        list.dedup();
        indices.extend_from_slice(list);
        offsets.push(indices.len() as u32);
    }
    let mut unit_rows = |rows: usize, d: usize| -> Vec<f32> {
        let mut v: Vec<f32> = (0..rows * d).map(|_| next()).collect();
        for row in v.chunks_mut(d) {
            let n = row.iter().map(|x| x * x).sum::<f32>().sqrt();
            row.iter_mut().for_each(|x| *x /= n);
        }
        v
    };
    let desc = unit_rows(obs_point.len(), dim);
    let basis = unit_rows(k, global_dim);
    let globals = unit_rows(n_images, k);
    MapData {
        params: BuildParams {
            model_name: "synthetic".into(),
            model_xxh3: 0,
            global_model_xxh3: 0,
            input_width: width,
            input_height: height,
            global_input_width: width,
            global_input_height: height,
            detector: hfloc_map::map::DetectorParams {
                nms_radius: 4,
                max_keypoints: 2000,
                threshold: 0.005,
                border: 4,
                subpixel: false,
                exposure_target: 0.0,
            },
            local_desc_dim: dim as u32,
            global_desc_dim: global_dim as u32,
            reduced_global_dim: k as u32,
            tool_version: "test".into(),
        },
        cameras: vec![MapCamera {
            model: "PINHOLE".into(),
            width: 1024,
            height: 683,
            params: vec![920.0, 920.0, 512.0, 341.5],
        }],
        images,
        pca_mean: vec![0.0; global_dim],
        pca_basis: basis,
        global_descriptors: globals.into_iter().map(f16::from_f32).collect(),
        points_xyz: (0..n_points)
            .map(|p| [p as f32 * 0.01, (p % 7) as f32, 10.0])
            .collect(),
        point_image_offsets: offsets,
        point_image_indices: indices,
        obs_xy: (0..obs_point.len())
            .map(|j| [(j % 1000) as f32, (j % 600) as f32])
            .collect(),
        obs_point,
        obs_stand_in: Vec::new(),
        obs_desc: ObsDescriptors::F16(desc.into_iter().map(f16::from_f32).collect()),
    }
}

/// Both networks' paths: the fp32 test model, and the shipped int8 student, whose convolutions
/// and casts run on hfloc's own int8 operators where the CPU has their kernels (x86). One test,
/// the models in turn: the arena is one per process.
#[test]
fn localize_after_warm_up_makes_no_system_allocations() {
    assert!(arena::reserve(512 << 20), "cannot reserve the frame arena");
    for model in [
        "build/models/test/hfnet-test-fp32.onnx",
        "models/hfnet-int8.onnx",
    ] {
        let model_path = &root().join(model);
        assert!(
            model_path.is_file(),
            "{} is missing: run `bash tools/setup.sh` first",
            model_path.display()
        );
        let (height, width) = declared_input_size(model_path)
            .unwrap()
            .unwrap_or((480, 640));
        let models = ModelSet::load(
            model_path,
            &ModelConfig {
                height,
                width,
                threads: 1,
                ..ModelConfig::default()
            },
            None,
        )
        .unwrap();
        let extractor = FeatureExtractor::new(models, DetectorConfig::default()).unwrap();
        let (dim, global_dim) = (extractor.dim(), extractor.global_dim());

        let dir = tempfile::tempdir().unwrap();
        let map_path = dir.path().join("synthetic.hfmap");
        write_map(
            &map_path,
            &synthetic_map(width as u32, height as u32, dim, global_dim),
        )
        .unwrap();
        let map = Map::open(&map_path).unwrap();
        let mut localizer =
            Localizer::new(map.view(), extractor, LocalizerConfig::default()).unwrap();

        let images_dir = root().join("maps/fountain-P11/images");
        let frames: Vec<GrayImage> = (0..11)
            .map(|i| load_gray(&images_dir.join(format!("{i:04}.jpg"))).unwrap())
            .collect();
        let camera =
            Camera::from_colmap("PINHOLE", 1024, 683, &[919.83, 921.84, 506.56, 335.43]).unwrap();

        let mut localize = |frame: &GrayImage| {
            let result = localizer
                .localize(
                    &frame.pixels,
                    frame.width,
                    frame.height,
                    frame.width,
                    &camera,
                )
                .unwrap();
            assert!(result.keypoints > 0 && result.places_tried > 0);
        };
        frames.iter().take(2).for_each(&mut localize);
        let before = arena::thread_stats();
        frames.iter().cycle().take(20).for_each(&mut localize);
        let after = arena::thread_stats();
        eprintln!(
            "{}, 20 frames: {} system allocator calls, {} arena allocations, {} overflows, region touched {} MiB",
            model_path.display(),
            after.system_calls - before.system_calls,
            after.arena_allocations - before.arena_allocations,
            after.overflows - before.overflows,
            arena::region_stats().touched >> 20
        );
        assert_eq!(
            after.system_calls,
            before.system_calls,
            "{}: the hot path reached the system allocator",
            model_path.display()
        );
        assert_eq!(after.overflows, before.overflows);
        assert!(
            after.arena_allocations > before.arena_allocations,
            "inference did not run through the arena"
        );
    }
}
