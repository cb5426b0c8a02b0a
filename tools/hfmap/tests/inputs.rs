//! Reading scenes: dataset folders, reference lists, binary models, joint maps, and the
//! errors that name what is wrong.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::fs;

use hfloc_map::colmap::write_model_binary;
use hfloc_map::read_model;
use hfmap::BuildError;
use hfmap::input::{SceneSource, load_references};

#[test]
fn a_dataset_folder_yields_its_references_in_list_order() {
    let Some(dir) = common::dataset("strecha/fountain-P11") else {
        return;
    };
    let set = load_references(&[SceneSource::dataset(&dir).unwrap()]).unwrap();
    let list = hfloc_map::read_name_list(dir.join("references.txt")).unwrap();
    assert_eq!(
        set.images
            .iter()
            .map(|i| i.name.as_str())
            .collect::<Vec<_>>(),
        list
    );
    assert_eq!(set.cameras.len(), 1);
    assert!(set.images.iter().all(|i| i.path.is_file() && i.camera == 0));
}

#[test]
fn joint_datasets_prefix_names_and_keep_cameras_per_scene() {
    let (Some(a), Some(b)) = (
        common::dataset("strecha/fountain-P11"),
        common::dataset("strecha/Herz-Jesus-P8"),
    ) else {
        return;
    };
    let set = load_references(&[
        SceneSource::dataset(&a).unwrap(),
        SceneSource::dataset(&b).unwrap(),
    ])
    .unwrap();
    assert_eq!(set.scenes, vec!["fountain-P11", "Herz-Jesus-P8"]);
    assert_eq!(set.cameras.len(), 2, "both scenes' camera 1 stay distinct");
    assert!(
        set.images
            .iter()
            .any(|i| i.name == "fountain-P11/0000.jpg" && i.camera == 0 && i.view.scene == 0)
    );
    assert!(
        set.images
            .iter()
            .any(|i| i.name == "Herz-Jesus-P8/0000.jpg" && i.camera == 1 && i.view.scene == 1)
    );
}

#[test]
fn the_same_dataset_twice_is_refused() {
    let Some(a) = common::dataset("strecha/fountain-P11") else {
        return;
    };
    let s = SceneSource::dataset(&a).unwrap();
    let e = load_references(&[s.clone(), s]).unwrap_err();
    assert!(matches!(e, BuildError::DuplicateSceneName { .. }), "{e}");
}

#[test]
fn binary_models_read_like_text_ones() {
    let Some(dir) = common::dataset("strecha/fountain-P11") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    write_model_binary(tmp.path(), &read_model(&dir).unwrap()).unwrap();
    let text = load_references(&[SceneSource::dataset(&dir).unwrap()]).unwrap();
    let binary = load_references(&[SceneSource {
        name: "bin".into(),
        colmap_dir: tmp.path().to_path_buf(),
        images_dir: dir.join("images"),
        references: Some(dir.join("references.txt")),
    }])
    .unwrap();
    assert_eq!(text.cameras, binary.cameras);
    for (t, b) in text.images.iter().zip(&binary.images) {
        assert_eq!((t.qvec, t.tvec, &t.name), (b.qvec, b.tvec, &b.name));
    }
}

/// A copy of fountain-P11's model with `references` as its list and no images.
fn scene_without_images(references: &str) -> Option<(tempfile::TempDir, SceneSource)> {
    let dir = common::dataset("strecha/fountain-P11")?;
    let tmp = tempfile::tempdir().unwrap();
    for file in ["cameras.txt", "images.txt", "points3D.txt"] {
        fs::copy(dir.join(file), tmp.path().join(file)).unwrap();
    }
    fs::write(tmp.path().join("references.txt"), references).unwrap();
    fs::create_dir(tmp.path().join("images")).unwrap();
    let source = SceneSource::dataset(tmp.path()).unwrap();
    Some((tmp, source))
}

#[test]
fn a_missing_image_file_is_named() {
    let Some((_tmp, source)) = scene_without_images("0000.jpg\n") else {
        return;
    };
    let e = load_references(&[source]).unwrap_err().to_string();
    assert!(
        e.contains("0000.jpg") && e.contains("does not exist"),
        "{e}"
    );
}

#[test]
fn a_reference_missing_from_the_model_is_named() {
    let Some((_tmp, source)) = scene_without_images("0000.jpg\nnot-in-model.jpg\n") else {
        return;
    };
    fs::write(source.images_dir.join("0000.jpg"), b"").unwrap();
    let e = load_references(&[source]).unwrap_err().to_string();
    assert!(
        e.contains("not-in-model.jpg") && e.contains("references.txt"),
        "{e}"
    );
}

#[test]
fn an_unreadable_reference_list_is_named() {
    let Some((_tmp, mut source)) = scene_without_images("") else {
        return;
    };
    source.references = Some(source.colmap_dir.join("no-such-list.txt"));
    let e = load_references(&[source]).unwrap_err().to_string();
    assert!(e.contains("no-such-list.txt"), "{e}");
}

#[test]
fn an_image_with_an_undefined_camera_is_named() {
    let Some((tmp, source)) = scene_without_images("0000.jpg\n") else {
        return;
    };
    fs::write(
        tmp.path().join("cameras.txt"),
        "7 PINHOLE 1024 683 900 900 512 341\n",
    )
    .unwrap();
    let e = load_references(&[source]).unwrap_err().to_string();
    assert!(e.contains("camera") && e.contains("images.txt"), "{e}");
}
