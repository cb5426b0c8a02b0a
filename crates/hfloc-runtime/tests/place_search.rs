//! Which places the localizer tries, and what it reports about them: the temporal prior (a
//! hit keeps its place index, a miss is not reported as used) and the frame budget (past the
//! deadline no further place is tried; without one nothing changes); and what the second
//! matching, by projection from the place's first pose, adds.
//!
//! The map is built from the CI test model's own features of two frames, with the global
//! descriptors swapped: retrieval ranks the wrong image's place first, so the right place is
//! always the second one tried. Each image sees its own points (two places), and every point
//! lies on its keypoint's ray from an identity pose, so the right place localizes exactly.
#![allow(clippy::unwrap_used)]

use std::path::PathBuf;
use std::time::{Duration, Instant};

use half::f16;
use hfloc_camera::{FrameContext, FrameFormat, FrameProcessor, GrayFrame};
use hfloc_core::camera::Camera;
use hfloc_map::map::{BuildParams, MapCamera, MapData, MapImage, ObsDescriptors};
use hfloc_map::{Map, write_map};
use hfloc_net::{
    DetectorConfig, FeatureExtractor, Features, GrayImage, ModelConfig, ModelSet,
    declared_input_size, load_gray,
};
use hfloc_runtime::localizer::{Localization, LocalizeStatus, Localizer, LocalizerConfig};
use hfloc_runtime::processor::LocalizingProcessor;

/// The fountain-P11 camera; both frames are its 1024x683 images.
const INTRINSICS: [f64; 4] = [919.83, 921.84, 506.56, 335.43];
/// PCA output dimension of the test map: the first `K` global components.
const K: usize = 64;
/// Keypoints of each frame that become map points.
const POINTS_PER_IMAGE: usize = 400;

fn root() -> PathBuf {
    hfloc_testkit::manifest_dir!().join("../..")
}

fn extractor() -> FeatureExtractor {
    let model = root().join("build/models/test/hfnet-test-fp32.onnx");
    assert!(
        model.is_file(),
        "{} is missing: run `bash tools/setup.sh` first",
        model.display()
    );
    let (height, width) = declared_input_size(&model).unwrap().unwrap();
    let config = ModelConfig {
        height,
        width,
        threads: 1,
        ..ModelConfig::default()
    };
    let models = ModelSet::load(&model, &config, None).unwrap();
    FeatureExtractor::new(models, DetectorConfig::default()).unwrap()
}

fn camera() -> Camera {
    Camera::from_colmap("PINHOLE", 1024, 683, &INTRINSICS).unwrap()
}

/// The first `K` components of a global descriptor, normalised: what the map's PCA (the
/// first `K` axes) makes of it.
fn reduced(global: &[f32]) -> Vec<f16> {
    let head = &global[..K];
    let norm = head.iter().map(|v| v * v).sum::<f32>().sqrt();
    head.iter().map(|v| f16::from_f32(v / norm)).collect()
}

/// Image `i` observes the first keypoints of `observed[i]` (each its own point, on the
/// keypoint's ray from an identity pose) and carries the global descriptor of `global[i]`.
/// With `look_alikes`, image 0 also observes, for every even keypoint, a point behind the
/// camera with that keypoint's descriptor: a row no ratio test can tell from the true one.
fn map_data(
    extractor: &FeatureExtractor,
    observed: [&Features; 2],
    global: [&Features; 2],
    look_alikes: bool,
) -> MapData {
    let dim = extractor.dim();
    let global_dim = extractor.global_dim();
    let layout = extractor.local_layout();
    let [fx, fy, cx, cy] = INTRINSICS;
    let mut data = MapData {
        params: BuildParams {
            model_name: "place-search".into(),
            model_xxh3: 0,
            global_model_xxh3: 0,
            input_width: layout.width as u32,
            input_height: layout.height as u32,
            global_input_width: layout.width as u32,
            global_input_height: layout.height as u32,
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
            reduced_global_dim: K as u32,
            tool_version: "test".into(),
        },
        cameras: vec![MapCamera {
            model: "PINHOLE".into(),
            width: 1024,
            height: 683,
            params: INTRINSICS.to_vec(),
        }],
        images: Vec::new(),
        pca_mean: vec![0.0; global_dim],
        pca_basis: (0..K * global_dim)
            .map(|i| {
                if i % global_dim == i / global_dim {
                    1.0
                } else {
                    0.0
                }
            })
            .collect(),
        global_descriptors: global.iter().flat_map(|f| reduced(&f.global)).collect(),
        points_xyz: Vec::new(),
        point_image_offsets: vec![0],
        point_image_indices: Vec::new(),
        obs_point: Vec::new(),
        obs_xy: Vec::new(),
        obs_stand_in: Vec::new(),
        obs_desc: ObsDescriptors::F16(Vec::new()),
    };
    let mut descriptors = Vec::new();
    for (image, features) in observed.iter().enumerate() {
        let n = features.len().min(POINTS_PER_IMAGE);
        assert!(n >= 100, "frame {image} has only {n} keypoints");
        let start = data.obs_point.len() as u32;
        for (j, &[u, v]) in features.keypoints.iter().take(n).enumerate() {
            let depth = 4.0 + (j % 5) as f64;
            let point = data.points_xyz.len() as u32;
            data.points_xyz.push([
                ((f64::from(u) - cx) / fx * depth) as f32,
                ((f64::from(v) - cy) / fy * depth) as f32,
                depth as f32,
            ]);
            data.point_image_indices.push(image as u32);
            data.point_image_offsets
                .push(data.point_image_indices.len() as u32);
            data.obs_point.push(point);
            data.obs_xy.push([u, v]);
            descriptors.extend(
                features.descriptors[j * dim..(j + 1) * dim]
                    .iter()
                    .map(|&x| f16::from_f32(x)),
            );
        }
        if look_alikes && image == 0 {
            for j in (0..n).step_by(2) {
                let point = data.points_xyz.len() as u32;
                data.points_xyz.push([0.0, 0.0, -1.0 - j as f32]);
                data.point_image_indices.push(0);
                data.point_image_offsets
                    .push(data.point_image_indices.len() as u32);
                data.obs_point.push(point);
                data.obs_xy.push(features.keypoints[j]);
                descriptors
                    .extend_from_within((start as usize + j) * dim..(start as usize + j + 1) * dim);
            }
        }
        data.images.push(MapImage {
            name: format!("frame{image}.jpg"),
            camera: 0,
            qvec: [1.0, 0.0, 0.0, 0.0],
            tvec: [0.0; 3],
            obs_start: start,
            obs_end: data.obs_point.len() as u32,
        });
    }
    data.obs_desc = ObsDescriptors::F16(descriptors);
    data
}

struct Scene {
    _dir: tempfile::TempDir,
    map: Map,
    /// Observed by image 0, retrieved as image 1.
    first: GrayImage,
    /// Observed by image 1, retrieved as image 0.
    second: GrayImage,
    /// Keypoints of `first` that image 0 observes.
    observed: usize,
}

fn scene() -> Scene {
    scene_with(false)
}

/// [`scene`], with `map_data`'s look-alike rows when asked.
fn scene_with(look_alikes: bool) -> Scene {
    let images = root().join("maps/fountain-P11/images");
    let first = load_gray(&images.join("0000.jpg")).unwrap();
    let mut second = load_gray(&images.join("0005.jpg")).unwrap();
    // Upside down, so no descriptor of the second frame resembles one of the first.
    second.pixels.reverse();
    let mut extractor = extractor();
    let mut features = [extractor.new_features(), extractor.new_features()];
    for (image, out) in [&first, &second].into_iter().zip(&mut features) {
        extractor
            .extract(&image.pixels, image.width, image.height, image.width, out)
            .unwrap();
    }
    let [a, b] = &features;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("place-search.hfmap");
    write_map(&path, &map_data(&extractor, [a, b], [b, a], look_alikes)).unwrap();
    Scene {
        map: Map::open(&path).unwrap(),
        _dir: dir,
        first,
        second,
        observed: a.len().min(POINTS_PER_IMAGE),
    }
}

fn localizer(map: &Map, temporal_prior: bool) -> Localizer<'_> {
    let config = LocalizerConfig {
        temporal_prior,
        ..LocalizerConfig::default()
    };
    Localizer::new(map.view(), extractor(), config).unwrap()
}

fn run(
    localizer: &mut Localizer<'_>,
    image: &GrayImage,
    deadline: Option<Instant>,
) -> Localization {
    localizer
        .localize_within(
            &image.pixels,
            image.width,
            image.height,
            image.width,
            &camera(),
            deadline,
        )
        .unwrap()
}

/// The result without its wall-clock timings, for comparing runs.
fn untimed(mut result: Localization) -> Localization {
    result.timings = Default::default();
    result
}

#[test]
fn temporal_prior_is_used_only_when_its_place_gives_the_pose_and_skips_the_global_head() {
    let scene = scene();
    let mut localizer = localizer(&scene.map, true);

    // No prior yet: the wrongly retrieved place 0 fails, place 1 localizes.
    let found = run(&mut localizer, &scene.first, None);
    assert_eq!(found.status, LocalizeStatus::Localized, "{found:?}");
    assert_eq!((found.place, found.places_tried), (1, 2), "{found:?}");
    assert!(!found.tried_temporal_prior && !found.used_temporal_prior);
    assert!(!localizer.features().global.is_empty(), "retrieval ran");

    // Same view: the prior's place gives the pose; it is the place retrieval ranked second.
    let hit = run(&mut localizer, &scene.first, None);
    assert_eq!(hit.status, LocalizeStatus::Localized, "{hit:?}");
    assert!(
        hit.tried_temporal_prior && hit.used_temporal_prior,
        "{hit:?}"
    );
    assert_eq!((hit.place, hit.places_tried), (1, 1), "{hit:?}");
    // No retrieval, so the global head never ran.
    assert!(localizer.features().global.is_empty(), "{hit:?}");

    // Another view: the prior's place fails, retrieval's second place localizes.
    let miss = run(&mut localizer, &scene.second, None);
    assert_eq!(miss.status, LocalizeStatus::Localized, "{miss:?}");
    assert!(miss.tried_temporal_prior, "{miss:?}");
    assert!(!miss.used_temporal_prior, "{miss:?}");
    assert_eq!((miss.place, miss.places_tried), (1, 3), "{miss:?}");
    assert!(!localizer.features().global.is_empty(), "retrieval ran");
}

#[test]
fn past_deadline_stops_after_the_first_place_and_no_deadline_changes_nothing() {
    let scene = scene();
    let mut localizer = localizer(&scene.map, false);

    let unlimited = untimed(
        localizer
            .localize(
                &scene.first.pixels,
                scene.first.width,
                scene.first.height,
                scene.first.width,
                &camera(),
            )
            .unwrap(),
    );
    assert_eq!(unlimited.status, LocalizeStatus::Localized, "{unlimited:?}");
    assert_eq!(unlimited.places_tried, 2);
    assert!(!unlimited.deadline_hit);
    assert_eq!(untimed(run(&mut localizer, &scene.first, None)), unlimited);
    let far = Instant::now() + Duration::from_secs(3600);
    assert_eq!(
        untimed(run(&mut localizer, &scene.first, Some(far))),
        unlimited
    );

    let past = run(&mut localizer, &scene.first, Some(Instant::now()));
    assert_eq!(past.places_tried, 1, "{past:?}");
    assert!(past.deadline_hit, "{past:?}");
    assert_eq!(past.place, 0);
    assert_eq!(past.status, LocalizeStatus::CoarseOnly, "{past:?}");
}

#[test]
fn the_camera_loop_deadline_reaches_the_localizer() {
    let scene = scene();
    let mut processor = LocalizingProcessor::new(localizer(&scene.map, true), camera());
    let mut frame = GrayFrame::new(FrameFormat {
        width: scene.first.width as u32,
        height: scene.first.height as u32,
    });
    frame.pixels_mut().copy_from_slice(&scene.first.pixels);
    let in_time = FrameContext {
        deadline: Instant::now() + Duration::from_secs(3600),
        prior: None,
    };
    processor.process(&frame, &in_time);
    assert_eq!(processor.deadline_hits(), 0);
    let late = FrameContext {
        deadline: Instant::now(),
        prior: None,
    };
    processor.process(&frame, &late);
    assert_eq!(processor.deadline_hits(), 1);
}

#[test]
fn matching_by_projection_recovers_the_keypoints_whose_look_alikes_failed_the_ratio_test() {
    let scene = scene_with(true);
    let first_only = LocalizerConfig {
        projection_search: None,
        ..LocalizerConfig::default()
    };
    let mut without = Localizer::new(scene.map.view(), extractor(), first_only).unwrap();
    let first = run(&mut without, &scene.first, None);
    let mut with = localizer(&scene.map, false);
    let second = run(&mut with, &scene.first, None);
    assert_eq!(first.status, LocalizeStatus::Localized, "{first:?}");
    assert_eq!(second.status, LocalizeStatus::Localized, "{second:?}");

    // The first matching loses every even keypoint of the map's to its look-alike: only the
    // odd ones can be inliers (the frame's other keypoints match nothing true).
    let n = scene.observed;
    let odd = n / 2;
    assert!(
        first.inliers <= odd && first.inliers >= odd * 9 / 10,
        "{first:?}"
    );
    // By projection the look-alikes lie behind the camera, and the even keypoints return.
    assert!(second.inliers >= n * 9 / 10, "{second:?} of {n}");
    assert!(second.pose.translation.norm() < 1e-3, "{:?}", second.pose);
    assert!(second.pose.rotation.angle() < 1e-4, "{:?}", second.pose);
    let recovered = with
        .correspondences()
        .filter(|c| c.inlier && c.point < n as u32 && c.point % 2 == 0)
        .count();
    assert!(
        recovered >= n / 2 * 9 / 10,
        "{recovered} even keypoints of {n}"
    );

    // A search it could not run is refused when the localizer is built, not on every frame.
    let bad = LocalizerConfig {
        projection_search: Some(hfloc_core::matching::ProjectionSearch {
            ratio: 1.5,
            ..hfloc_runtime::localizer::DEFAULT_PROJECTION_SEARCH
        }),
        ..LocalizerConfig::default()
    };
    let err = Localizer::new(scene.map.view(), extractor(), bad).unwrap_err();
    assert!(err.to_string().contains("ratio in (0, 1]"), "{err}");
}

/// The helper thread (the default) changes nothing a frame returns but its timings, and a
/// thread count the matcher cannot use is refused when the localizer is built.
#[test]
fn one_and_two_matching_threads_localize_identically() {
    let scene = scene_with(true);
    let config = |matching_threads| LocalizerConfig {
        matching_threads,
        ..LocalizerConfig::default()
    };
    let mut serial = Localizer::new(scene.map.view(), extractor(), config(1)).unwrap();
    let mut split = Localizer::new(scene.map.view(), extractor(), config(2)).unwrap();
    // Twice: the helper's second job runs on the engine its first one left.
    for _ in 0..2 {
        let one = untimed(run(&mut serial, &scene.first, None));
        let two = untimed(run(&mut split, &scene.first, None));
        // Enough keypoints for the matcher to split them (it does from 128 on).
        assert!(
            one.status == LocalizeStatus::Localized && one.keypoints >= 128,
            "{one:?}"
        );
        assert_eq!(one, two);
    }
    for bad in [0, 3] {
        let err = Localizer::new(scene.map.view(), extractor(), config(bad)).unwrap_err();
        assert!(
            err.to_string().contains("matching_threads must be 1 or 2"),
            "{err}"
        );
    }
}
