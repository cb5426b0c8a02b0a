//! `hfmap build` end to end on fountain-P11 with the random-weight test model (real shapes,
//! meaningless features), then `hfmap info` on the result.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::process::Command;

use hfloc_map::Map;
use hfmap::report::{read_report, report_path};

#[test]
fn build_writes_a_valid_map_and_info_describes_it() {
    let (Some(dataset), Some(model)) = (
        common::dataset("strecha/fountain-P11"),
        common::build_file("models/test/hfnet-test-fp32.onnx"),
    ) else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("maps/fountain.hfmap");
    let status = Command::new(env!("CARGO_BIN_EXE_hfmap"))
        .args(["build", "--no-progress", "--dataset"])
        .arg(&dataset)
        .arg("--model")
        .arg(&model)
        .args(["--max-keypoints", "500", "--threads", "2", "--out"])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());

    let map = Map::open(&out).expect("the built map validates");
    let view = map.view();
    let list = hfloc_map::read_name_list(dataset.join("references.txt")).unwrap();
    assert_eq!(view.n_images(), list.len());
    for (image, name) in view.images().iter().zip(&list) {
        assert_eq!(image.name(), name);
    }
    assert_eq!(view.params().input_width(), 320);
    assert_eq!(view.params().input_height(), 240);
    assert_eq!(view.local_desc_dim(), 128);
    assert_eq!(view.params().global_desc_dim(), 1024);
    assert_eq!(view.reduced_global_dim(), list.len() - 1);
    assert!(
        view.params()
            .model_name()
            .starts_with("hfnet-test-fp32.onnx:")
    );

    let report = read_report(&report_path(&out)).unwrap();
    assert_eq!(report.images.len(), list.len());
    assert!(
        report
            .images
            .iter()
            .all(|i| i.keypoints > 0 && i.keypoints <= 500 && i.observations <= i.keypoints)
    );
    assert_eq!(report.points, view.n_points());

    let info = Command::new(env!("CARGO_BIN_EXE_hfmap"))
        .arg("info")
        .arg(&out)
        .output()
        .unwrap();
    assert!(info.status.success());
    let text = String::from_utf8(info.stdout).unwrap();
    for expected in [
        format!("3D points                {}", view.n_points()),
        format!("reference images         {}", list.len()),
        "keypoints per image".to_string(),
        "mean track length".to_string(),
        "ratio of matched kpts    ".to_string(),
        "obs_desc".to_string(),
        "pca_basis".to_string(),
    ] {
        assert!(text.contains(&expected), "missing {expected:?} in:\n{text}");
    }
    assert!(!text.contains("n/a"), "the build report was found:\n{text}");

    // Without the report, info says what it cannot know.
    std::fs::remove_file(report_path(&out)).unwrap();
    let info = Command::new(env!("CARGO_BIN_EXE_hfmap"))
        .arg("info")
        .arg(&out)
        .output()
        .unwrap();
    let text = String::from_utf8(info.stdout).unwrap();
    assert!(text.contains("no build report"), "{text}");
}

#[test]
fn build_names_a_missing_model_file() {
    let Some(dataset) = common::dataset("strecha/fountain-P11") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_hfmap"))
        .args([
            "build",
            "--no-progress",
            "--width",
            "320",
            "--height",
            "240",
            "--dataset",
        ])
        .arg(&dataset)
        .args(["--model", "/nonexistent/model.onnx", "--out"])
        .arg(tmp.path().join("x.hfmap"))
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("/nonexistent/model.onnx"), "{stderr}");
    assert!(!tmp.path().join("x.hfmap").exists());
}
