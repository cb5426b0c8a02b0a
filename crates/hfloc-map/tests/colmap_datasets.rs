//! Every scene in shared/datasets reads, resolves its reference/query lists, and survives a
//! binary round trip unchanged.
#![allow(clippy::unwrap_used, clippy::panic)]

use std::path::PathBuf;

use hfloc_map::colmap::{ModelEncoding, detect_encoding, write_model_binary};
use hfloc_map::{read_model, read_name_list};

/// `(scene, image count, query count, camera size)` as documented in the datasets README.
const SCENES: [(&str, usize, usize, (u32, u32)); 4] = [
    ("strecha/fountain-P11", 11, 3, (1024, 683)),
    ("strecha/Herz-Jesus-P8", 8, 2, (1024, 683)),
    ("middlebury/templeSparseRing", 16, 4, (640, 480)),
    ("middlebury/dinoSparseRing", 16, 4, (640, 480)),
];

fn datasets() -> PathBuf {
    hfloc_testkit::manifest_dir!().join("../../../shared/datasets")
}

#[test]
fn every_scene_reads_with_documented_counts() {
    for (scene, n_images, n_queries, (width, height)) in SCENES {
        let dir = datasets().join(scene);
        assert_eq!(
            detect_encoding(&dir).unwrap(),
            ModelEncoding::Text,
            "{scene}"
        );
        let model = read_model(&dir).unwrap();
        assert_eq!(model.images.len(), n_images, "{scene}");
        assert!(
            model.points3d.is_empty(),
            "{scene}: points3D.txt is documented empty"
        );
        assert_eq!(model.cameras.len(), 1, "{scene}");
        let camera = model.cameras.values().next().unwrap();
        assert_eq!(camera.model, "PINHOLE");
        assert_eq!((camera.width, camera.height), (width, height), "{scene}");
        assert_eq!(camera.params.len(), 4);
        for image in &model.images {
            assert!(model.camera_of(image).is_some());
            assert!(
                image.points2d.is_empty(),
                "{scene}: points lines are documented empty"
            );
            let norm: f64 = image.qvec.iter().map(|q| q * q).sum::<f64>().sqrt();
            assert!(
                (norm - 1.0).abs() < 1e-6,
                "{scene} {}: |q| = {norm}",
                image.name
            );
            assert!(
                dir.join("images").join(&image.name).is_file(),
                "{scene}: {}",
                image.name
            );
        }

        let references = read_name_list(dir.join("references.txt")).unwrap();
        let queries = read_name_list(dir.join("queries.txt")).unwrap();
        assert_eq!(queries.len(), n_queries, "{scene}");
        assert_eq!(references.len() + queries.len(), n_images, "{scene}");
        let index = model.image_name_index();
        for name in references.iter().chain(&queries) {
            assert!(
                index.contains_key(name.as_str()),
                "{scene}: {name} not in images.txt"
            );
            assert_eq!(model.image_by_name(name).map(|i| &i.name), Some(name));
        }
        assert!(
            references.iter().all(|r| !queries.contains(r)),
            "{scene}: split overlaps"
        );
    }
}

#[test]
fn fountain_first_image_has_the_pose_written_in_images_txt() {
    let model = read_model(datasets().join("strecha/fountain-P11")).unwrap();
    let image = model.image_by_name("0000.jpg").unwrap();
    assert_eq!(image.id, 1);
    assert_eq!(image.camera_id, 1);
    assert_eq!(
        image.qvec,
        [
            0.571883247000,
            -0.631199733673,
            0.390961366020,
            0.348834714860
        ]
    );
    assert_eq!(image.tvec, [-3.480467039, -1.196483231, -9.844835207]);
    assert_eq!(
        model.image_by_id(11).map(|i| i.name.as_str()),
        Some("0010.jpg")
    );
}

#[test]
fn every_scene_round_trips_through_the_binary_format() {
    for (scene, ..) in SCENES {
        let text = read_model(datasets().join(scene)).unwrap();
        let dir = tempfile::tempdir().unwrap();
        write_model_binary(dir.path(), &text).unwrap();
        assert_eq!(detect_encoding(dir.path()).unwrap(), ModelEncoding::Binary);
        let binary = read_model(dir.path()).unwrap();
        assert_eq!(binary, text, "{scene}");
    }
}
