//! COLMAP readers on complete hand-written models and on one kind of damage per test; every
//! error names the file, the line or byte offset, and what is wrong.
#![allow(clippy::unwrap_used, clippy::panic)]

use std::path::Path;

use hfloc_map::colmap::{
    ColmapError, Location, Problem, read_cameras_bin, read_images_bin, write_model_binary,
};
use hfloc_map::{read_model, read_name_list};

const CAMERAS: &str = "\
# Camera list with one line of data per camera:
#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]
1 PINHOLE 640 480 500 501 320 240
2 OPENCV 1024 683 900 901 512 341 0.1 -0.01 0.001 0.002
";

const IMAGES: &str = "\
# Image list with two lines of data per image:
#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME
#   POINTS2D[] as (X, Y, POINT3D_ID)
1 1 0 0 0 0 0 0 1 a.png
10.5 20.25 100 30 40 -1
2 0.9238795 0 0.3826834 0 1 0 0 2 dir/b c.png
50 60 100 70 80 101

3 1 0 0 0 0 0 1 1 last.png";

const POINTS: &str = "\
# 3D point list with one line of data per point:
100 1 2 3 255 128 0 0.5 1 0 2 0
101 -1 -2 -3 0 0 0 1.25 2 1
";

fn model_dir(cameras: &str, images: &str, points: &str) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("cameras.txt"), cameras).unwrap();
    std::fs::write(dir.path().join("images.txt"), images).unwrap();
    std::fs::write(dir.path().join("points3D.txt"), points).unwrap();
    dir
}

/// Reads the model in `dir`, expecting an error about `file` at `at`.
fn expect_invalid(dir: &Path, file: &str, at: Location) -> Problem {
    let err = read_model(dir).unwrap_err();
    let message = err.to_string();
    match err {
        ColmapError::Invalid {
            file: got_file,
            at: got_at,
            problem,
        } => {
            assert_eq!(got_file, dir.join(file), "{message}");
            assert_eq!(got_at, at, "{message}");
            assert!(message.contains(file), "{message}");
            problem
        }
        other => panic!("expected an Invalid error, got {other}"),
    }
}

#[test]
fn complete_text_model_reads_keypoints_tracks_and_names_with_spaces() {
    let dir = model_dir(CAMERAS, IMAGES, POINTS);
    let model = read_model(dir.path()).unwrap();
    assert_eq!(model.cameras.len(), 2);
    assert_eq!(model.cameras[&2].model, "OPENCV");
    assert_eq!(
        model.cameras[&2].params,
        [900.0, 901.0, 512.0, 341.0, 0.1, -0.01, 0.001, 0.002]
    );
    assert_eq!(model.images.len(), 3);
    let a = &model.images[0];
    assert_eq!(
        a.points2d,
        [([10.5, 20.25], Some(100)), ([30.0, 40.0], None)]
    );
    let b = model.image_by_name("dir/b c.png").unwrap();
    assert_eq!(b.camera_id, 2);
    assert_eq!(b.qvec, [0.9238795, 0.0, 0.3826834, 0.0]);
    assert_eq!(b.points2d.len(), 2);
    let last = model.image_by_name("last.png").unwrap();
    assert!(
        last.points2d.is_empty(),
        "file ends without the last points line"
    );
    assert_eq!(model.points3d.len(), 2);
    assert_eq!(model.points3d[0].rgb, [255, 128, 0]);
    assert_eq!(model.points3d[0].track, [(1, 0), (2, 0)]);
    assert_eq!(model.point_id_index()[&101], 1);
}

#[test]
fn crlf_text_model_reads_like_lf() {
    let crlf = |s: &str| s.replace('\n', "\r\n");
    let dir = model_dir(&crlf(CAMERAS), &crlf(IMAGES), &crlf(POINTS));
    let lf = model_dir(CAMERAS, IMAGES, POINTS);
    assert_eq!(
        read_model(dir.path()).unwrap(),
        read_model(lf.path()).unwrap()
    );
}

#[test]
fn text_model_with_points_round_trips_through_binary() {
    let text = read_model(model_dir(CAMERAS, IMAGES, POINTS).path()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    write_model_binary(dir.path(), &text).unwrap();
    assert_eq!(read_model(dir.path()).unwrap(), text);
}

#[test]
fn bad_number_names_file_line_and_field() {
    let images = IMAGES.replace("2 0.9238795 0 0.3826834", "2 0.9238795 0 0.38x26834");
    let dir = model_dir(CAMERAS, &images, POINTS);
    let problem = expect_invalid(dir.path(), "images.txt", Location::Line(6));
    assert_eq!(
        problem,
        Problem::BadNumber {
            field: "QY",
            text: "0.38x26834".into(),
            expected: "finite real number"
        }
    );
    assert!(
        read_model(dir.path())
            .unwrap_err()
            .to_string()
            .contains("line 6")
    );
}

#[test]
fn non_finite_number_is_a_bad_number() {
    let cameras = CAMERAS.replace("500 501 320 240", "500 NaN 320 240");
    let dir = model_dir(&cameras, IMAGES, POINTS);
    let problem = expect_invalid(dir.path(), "cameras.txt", Location::Line(3));
    assert!(
        matches!(
            problem,
            Problem::BadNumber {
                field: "PARAMS",
                ..
            }
        ),
        "{problem}"
    );
}

#[test]
fn image_line_missing_fields_is_wrong_field_count() {
    let images = IMAGES.replace("3 1 0 0 0 0 0 1 1 last.png", "3 1 0 0 0 0 0 1 1");
    let dir = model_dir(CAMERAS, &images, POINTS);
    let problem = expect_invalid(dir.path(), "images.txt", Location::Line(9));
    assert!(
        matches!(
            problem,
            Problem::WrongFieldCount {
                what: "image",
                found: 9,
                ..
            }
        ),
        "{problem}"
    );
}

#[test]
fn camera_with_wrong_parameter_count_is_wrong_field_count() {
    let cameras = CAMERAS.replace("500 501 320 240", "500 501 320");
    let dir = model_dir(&cameras, IMAGES, POINTS);
    let problem = expect_invalid(dir.path(), "cameras.txt", Location::Line(3));
    assert!(
        matches!(
            problem,
            Problem::WrongFieldCount {
                what: "camera parameters",
                found: 3,
                ..
            }
        ),
        "{problem}"
    );
}

#[test]
fn keypoints_not_in_triples_are_wrong_field_count() {
    let images = IMAGES.replace("50 60 100 70 80 101", "50 60 100 70 80");
    let dir = model_dir(CAMERAS, &images, POINTS);
    let problem = expect_invalid(dir.path(), "images.txt", Location::Line(7));
    assert!(
        matches!(
            problem,
            Problem::WrongFieldCount {
                what: "keypoints",
                found: 5,
                ..
            }
        ),
        "{problem}"
    );
}

#[test]
fn point_line_with_half_a_track_element_is_wrong_field_count() {
    let points = POINTS.replace("1.25 2 1", "1.25 2 1 3");
    let dir = model_dir(CAMERAS, IMAGES, &points);
    let problem = expect_invalid(dir.path(), "points3D.txt", Location::Line(3));
    assert!(
        matches!(
            problem,
            Problem::WrongFieldCount {
                what: "3D point",
                found: 11,
                ..
            }
        ),
        "{problem}"
    );
}

#[test]
fn unknown_camera_model_is_refused() {
    let cameras = CAMERAS.replace("PINHOLE", "FISHEYE_9000");
    let dir = model_dir(&cameras, IMAGES, POINTS);
    let problem = expect_invalid(dir.path(), "cameras.txt", Location::Line(3));
    assert_eq!(
        problem,
        Problem::UnknownModel {
            model: "FISHEYE_9000".into()
        }
    );
}

#[test]
fn image_referring_to_a_missing_camera_is_unknown_camera() {
    let images = IMAGES.replace("0 1 1 last.png", "0 1 7 last.png");
    let dir = model_dir(CAMERAS, &images, POINTS);
    let problem = expect_invalid(dir.path(), "images.txt", Location::Line(9));
    assert_eq!(problem, Problem::UnknownCamera { camera_id: 7 });
}

#[test]
fn track_referring_to_a_missing_image_is_unknown_image() {
    let points = POINTS.replace("1.25 2 1", "1.25 9 1");
    let dir = model_dir(CAMERAS, IMAGES, &points);
    let problem = expect_invalid(dir.path(), "points3D.txt", Location::Line(3));
    assert_eq!(problem, Problem::UnknownImage { image_id: 9 });
}

#[test]
fn track_referring_to_a_missing_keypoint_is_unknown_keypoint() {
    let points = POINTS.replace("1.25 2 1", "1.25 2 5");
    let dir = model_dir(CAMERAS, IMAGES, &points);
    let problem = expect_invalid(dir.path(), "points3D.txt", Location::Line(3));
    assert_eq!(
        problem,
        Problem::UnknownKeypoint {
            image_id: 2,
            point2d_index: 5,
            num_points2d: 2
        }
    );
}

#[test]
fn keypoint_referring_to_a_missing_point_is_unknown_point() {
    let images = IMAGES.replace("70 80 101", "70 80 555");
    let dir = model_dir(CAMERAS, &images, POINTS);
    let problem = expect_invalid(dir.path(), "images.txt", Location::Line(6));
    assert_eq!(problem, Problem::UnknownPoint { point3d_id: 555 });
}

#[test]
fn duplicate_camera_id_is_refused() {
    let cameras = format!("{CAMERAS}1 SIMPLE_PINHOLE 10 10 1 5 5\n");
    let dir = model_dir(&cameras, IMAGES, POINTS);
    let problem = expect_invalid(dir.path(), "cameras.txt", Location::Line(5));
    assert_eq!(
        problem,
        Problem::DuplicateId {
            what: "camera",
            id: 1
        }
    );
}

#[test]
fn folder_without_a_model_lists_the_missing_files() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("cameras.txt"), CAMERAS).unwrap();
    let err = read_model(dir.path()).unwrap_err();
    assert!(matches!(err, ColmapError::MissingModel { .. }), "{err}");
    let message = err.to_string();
    assert!(
        message.contains("images.txt") && message.contains("points3D.txt"),
        "{message}"
    );
}

#[test]
fn unreadable_file_is_an_io_error_naming_it() {
    let err = read_name_list("/nonexistent/references.txt").unwrap_err();
    assert!(matches!(err, ColmapError::Io { .. }));
    assert!(err.to_string().contains("/nonexistent/references.txt"));
}

#[test]
fn name_list_keeps_order_and_skips_comments_and_blank_lines() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("queries.txt");
    std::fs::write(&path, "# queries\nb.png\n\n  a.png  \r\n# end\n").unwrap();
    assert_eq!(read_name_list(&path).unwrap(), ["b.png", "a.png"]);
}

// Binary damage: build a good binary model, then damage one file.

fn binary_model_dir() -> tempfile::TempDir {
    let model = read_model(model_dir(CAMERAS, IMAGES, POINTS).path()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    write_model_binary(dir.path(), &model).unwrap();
    dir
}

fn edit(dir: &Path, file: &str, f: impl FnOnce(&mut Vec<u8>)) {
    let path = dir.join(file);
    let mut bytes = std::fs::read(&path).unwrap();
    f(&mut bytes);
    std::fs::write(&path, bytes).unwrap();
}

#[test]
fn truncated_binary_record_is_refused_with_its_byte_offset() {
    let dir = binary_model_dir();
    let full = std::fs::read(dir.path().join("images.bin")).unwrap();
    for cut in [0, 5, 8, 9, 40, 80, full.len() / 2, full.len() - 1] {
        let path = dir.path().join("images.bin");
        std::fs::write(&path, &full[..cut]).unwrap();
        let err = read_images_bin(&path).unwrap_err();
        assert!(
            matches!(&err, ColmapError::Invalid { problem: Problem::Truncated { .. }, at: Location::Byte(at), .. } if *at <= cut as u64),
            "cut at {cut}: {err}"
        );
        assert!(err.to_string().contains("images.bin"), "{err}");
    }
}

#[test]
fn unknown_binary_model_id_is_refused_at_its_offset() {
    let dir = binary_model_dir();
    // count (8) + camera_id (4), then model_id of the first camera.
    edit(dir.path(), "cameras.bin", |b| {
        b[12..16].copy_from_slice(&42i32.to_le_bytes())
    });
    let err = read_cameras_bin(dir.path().join("cameras.bin")).unwrap_err();
    assert!(
        matches!(&err, ColmapError::Invalid { problem: Problem::UnknownModel { model }, at: Location::Byte(12), .. } if model == "id 42"),
        "{err}"
    );
}

#[test]
fn non_pinhole_binary_models_pass_through_with_their_parameter_count() {
    let dir = binary_model_dir();
    // Camera 1 is PINHOLE (4 params); relabelling it SIMPLE_RADIAL_FISHEYE (id 8, also 4
    // params) keeps the record length, so the file stays well formed.
    edit(dir.path(), "cameras.bin", |b| {
        b[12..16].copy_from_slice(&8i32.to_le_bytes())
    });
    let cameras = read_cameras_bin(dir.path().join("cameras.bin")).unwrap();
    assert_eq!(cameras[&1].model, "SIMPLE_RADIAL_FISHEYE");
    assert!(!cameras[&1].model_info().unwrap().is_localizable());
}

#[test]
fn extra_bytes_after_the_last_binary_record_are_refused() {
    let dir = binary_model_dir();
    let len = std::fs::metadata(dir.path().join("points3D.bin"))
        .unwrap()
        .len();
    edit(dir.path(), "points3D.bin", |b| {
        b.extend_from_slice(&[0, 0, 0])
    });
    let problem = expect_invalid(dir.path(), "points3D.bin", Location::Byte(len));
    assert_eq!(problem, Problem::TrailingBytes { count: 3 });
}

#[test]
fn non_utf8_binary_image_name_is_refused() {
    let dir = binary_model_dir();
    // count (8) + id (4) + pose (56) + camera id (4): the first name starts at byte 72.
    edit(dir.path(), "images.bin", |b| b[72] = 0xFF);
    let problem = expect_invalid(dir.path(), "images.bin", Location::Byte(72));
    assert_eq!(problem, Problem::BadName("is not UTF-8"));
}

#[test]
fn nan_in_binary_pose_is_a_bad_number_at_its_offset() {
    let dir = binary_model_dir();
    edit(dir.path(), "images.bin", |b| {
        b[12..20].copy_from_slice(&f64::NAN.to_le_bytes())
    });
    let problem = expect_invalid(dir.path(), "images.bin", Location::Byte(12));
    assert!(
        matches!(problem, Problem::BadNumber { field: "qw", .. }),
        "{problem}"
    );
}

#[test]
fn binary_image_referring_to_a_missing_camera_is_unknown_camera() {
    let dir = binary_model_dir();
    edit(dir.path(), "images.bin", |b| {
        b[68..72].copy_from_slice(&77u32.to_le_bytes())
    });
    let problem = expect_invalid(dir.path(), "images.bin", Location::Byte(8));
    assert_eq!(problem, Problem::UnknownCamera { camera_id: 77 });
}

#[test]
fn absurd_binary_record_count_fails_as_truncated_without_allocating_it() {
    let dir = binary_model_dir();
    edit(dir.path(), "images.bin", |b| {
        b[0..8].copy_from_slice(&u64::MAX.to_le_bytes())
    });
    let problem = expect_invalid(
        dir.path(),
        "images.bin",
        Location::Byte(
            std::fs::metadata(dir.path().join("images.bin"))
                .unwrap()
                .len(),
        ),
    );
    assert!(matches!(problem, Problem::Truncated { .. }), "{problem}");
}
