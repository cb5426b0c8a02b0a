//! Models that break the contract fail at load with a message naming what is wrong.
#![allow(clippy::unwrap_used, clippy::panic)]

use std::path::{Path, PathBuf};
use std::process::Command;

use hfloc_net::{Model, ModelConfig, NetError};

fn root() -> PathBuf {
    hfloc_testkit::manifest_dir!().join("../..")
}

fn python() -> PathBuf {
    std::env::var_os("HFLOC_PYTHON").map_or_else(|| root().join(".venv/bin/python"), PathBuf::from)
}

fn fixtures() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let status = Command::new(python())
        .arg(root().join("tools/model/make_contract_fixtures.py"))
        .arg("--out")
        .arg(dir.path())
        .status()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", python().display()));
    assert!(status.success());
    dir
}

fn load_error(dir: &Path, name: &str) -> String {
    let config = ModelConfig {
        height: 64,
        width: 96,
        threads: 1,
        ..ModelConfig::default()
    };
    let path = dir.join(format!("{name}.onnx"));
    let err = Model::load(&path, &config).unwrap_err();
    assert!(matches!(err, NetError::Contract { .. }), "{name}: {err}");
    let message = err.to_string();
    assert!(
        message.contains(&*path.to_string_lossy()),
        "error does not name the file: {message}"
    );
    message
}

#[test]
fn contract_violations_are_refused_with_the_output_named() {
    let dir = fixtures();
    assert!(load_error(dir.path(), "unknown-output").contains("unexpected output `logits`"));
    assert!(
        load_error(dir.path(), "missing-descriptors").contains("`local_descriptors` is missing")
    );
    let rank = load_error(dir.path(), "global-wrong-rank");
    assert!(
        rank.contains("global_descriptor") && rank.contains("expected [1, G]"),
        "{rank}"
    );
    assert!(load_error(dir.path(), "wrong-input-name").contains("input is named `data`"));
}

#[test]
fn a_file_that_is_not_onnx_is_a_load_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("garbage.onnx");
    std::fs::write(&path, b"this is not a protobuf").unwrap();
    let err = Model::load(&path, &ModelConfig::default()).unwrap_err();
    assert!(matches!(err, NetError::Load { .. }));
    assert!(err.to_string().contains("garbage.onnx"));
}

#[test]
fn a_missing_model_file_is_a_load_error_naming_it() {
    let err = Model::load(
        Path::new("/nonexistent/model.onnx"),
        &ModelConfig::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("/nonexistent/model.onnx"), "{err}");
}

#[test]
fn input_sizes_not_divisible_by_eight_are_refused() {
    let err = Model::load(
        Path::new("any.onnx"),
        &ModelConfig {
            height: 100,
            width: 64,
            threads: 1,
            ..ModelConfig::default()
        },
    )
    .unwrap_err();
    assert!(matches!(err, NetError::Config(_)));
}
