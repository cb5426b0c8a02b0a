//! `hfloc run`'s preparation: overrides, refusing to start without model or map, the replay
//! source over a real scene with the scene's own intrinsics, and a short run to a file sink.
#![allow(clippy::unwrap_used)]

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use hfloc_board::{BoardConfig, ConfigError, PlanError, RunOverrides, RunPlan, SourceSpec};
use hfloc_camera::{
    FrameContext, FrameFormat, FrameOutcome, FrameProcessor, GrayFrame, LoopEnd, SinkTarget,
    run_loop,
};

/// The Strecha fountain-P11 images (11 JPEGs, 1024x683), from `../shared/datasets`.
fn fountain_images() -> PathBuf {
    let path =
        hfloc_testkit::manifest_dir!().join("../../../shared/datasets/strecha/fountain-P11/images");
    assert!(
        path.is_dir(),
        "dataset missing: {} (shared/ must sit beside the repository)",
        path.display()
    );
    path
}

/// Localizes nothing: the plan's source and sink are under test, not a localizer.
struct NoPose;

impl FrameProcessor for NoPose {
    fn process(&mut self, _: &GrayFrame, _: &FrameContext) -> FrameOutcome {
        FrameOutcome::failed()
    }
}

fn board(name: &str) -> BoardConfig {
    let path = hfloc_testkit::manifest_dir!()
        .join("../../firmware-config")
        .join(name);
    BoardConfig::load(&path).unwrap()
}

struct Files {
    _dir: tempfile::TempDir,
    model: PathBuf,
    map: PathBuf,
    poses: PathBuf,
}

fn files() -> Files {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model.onnx");
    let map = dir.path().join("scene.hfmap");
    std::fs::write(&model, b"onnx").unwrap();
    std::fs::write(&map, b"map").unwrap();
    let poses = dir.path().join("poses.jsonl");
    Files {
        _dir: dir,
        model,
        map,
        poses,
    }
}

fn overrides(files: &Files) -> RunOverrides {
    RunOverrides {
        source: Some(SourceSpec::Replay(fountain_images())),
        map: Some(files.map.clone()),
        model: Some(files.model.clone()),
        global_model: None,
        sink: Some(SinkTarget::File(files.poses.clone())),
        frames: Some(15),
    }
}

#[test]
fn missing_map_refuses_to_start_naming_the_key_and_path() {
    let files = files();
    let error = RunPlan::prepare(
        board("raspberry-pi-5.toml"),
        RunOverrides {
            map: None,
            ..overrides(&files)
        },
    )
    .unwrap_err();
    assert!(
        matches!(
            error,
            PlanError::Config(ConfigError::MissingFile {
                key: "map.path",
                ..
            })
        ),
        "{error}"
    );
    assert!(
        error.to_string().contains("build/maps/fountain-P11.hfmap"),
        "{error}"
    );
}

#[test]
fn missing_model_refuses_to_start_naming_the_key() {
    let files = files();
    let error = RunPlan::prepare(
        board("rk3588.toml"),
        RunOverrides {
            model: Some(PathBuf::from("models/absent.onnx")),
            ..overrides(&files)
        },
    )
    .unwrap_err();
    assert!(
        matches!(
            error,
            PlanError::Config(ConfigError::MissingFile {
                key: "model.path",
                ..
            })
        ),
        "{error}"
    );
    let error = RunPlan::prepare(
        board("rk3588.toml"),
        RunOverrides {
            global_model: Some(PathBuf::from("models/absent-global.onnx")),
            ..overrides(&files)
        },
    )
    .unwrap_err();
    assert!(error.to_string().contains("model.global_path"), "{error}");
}

#[test]
fn replaying_a_scene_uses_its_intrinsics_and_streams_to_the_file_sink() {
    let files = files();
    let mut plan = RunPlan::prepare(board("raspberry-pi-5.toml"), overrides(&files)).unwrap();
    assert_eq!(
        plan.frame_format,
        FrameFormat {
            width: 1024,
            height: 683
        }
    );
    // fountain-P11/cameras.txt, not the board's 640x480 webcam.
    assert_eq!(plan.intrinsics.model, "PINHOLE");
    assert_eq!((plan.intrinsics.width, plan.intrinsics.height), (1024, 683));
    assert_eq!(plan.loop_config.frame_budget, Duration::from_millis(100));

    let mut processor = NoPose;
    let stop = AtomicBool::new(false);
    let report = run_loop(
        &plan.loop_config,
        &mut plan.source,
        &mut processor,
        &mut plan.sink,
        &stop,
        plan.max_frames,
    )
    .unwrap();
    assert_eq!(report.end, LoopEnd::FrameLimit);
    drop(plan);
    let text = std::fs::read_to_string(&files.poses).unwrap();
    assert_eq!(text.lines().count(), 15);
    assert!(
        text.lines()
            .all(|l| l.starts_with("{\"sequence\":") && l.ends_with('}'))
    );
}

#[test]
fn camera_source_without_a_camera_reports_the_device() {
    let files = files();
    let error = RunPlan::prepare(
        board("jetson-orin-nano.toml"),
        RunOverrides {
            source: Some(SourceSpec::V4l2(PathBuf::from("/dev/hfloc-absent"))),
            ..overrides(&files)
        },
    )
    .unwrap_err();
    assert!(error.to_string().contains("/dev/hfloc-absent"), "{error}");
}
