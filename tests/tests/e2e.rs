//! The two binaries end to end on the bundled scene: `hfmap build` → `hfloc localize` →
//! scoring against the ground truth, `hfloc run` on a replay with its JSON stream checked
//! against the documented schema, and every bad input a user can give them.
#![allow(clippy::unwrap_used, clippy::panic)]

use std::ffi::{OsStr, OsString};
use std::path::{Path, PathBuf};

use hfloc_e2e::{
    HEIGHT, MAX_KEYPOINTS, Outcome, WIDTH, ground_truth, model, queries, read_poses, root, run,
    scene, scene_map,
};

/// Largest position (m) and rotation (degrees) error of a query localized correctly: the
/// paper's (0.5 m, 5°) bin for building-scale scenes.
const MAX_POSITION_M: f64 = 0.5;
const MAX_ROTATION_DEG: f64 = 5.0;

/// The scene's camera line.
fn scene_camera_line() -> String {
    let text = std::fs::read_to_string(scene().join("cameras.txt")).unwrap();
    text.lines()
        .find(|l| !l.trim().is_empty() && !l.starts_with('#'))
        .unwrap()
        .to_owned()
}

fn os<S: AsRef<OsStr>>(s: S) -> OsString {
    s.as_ref().to_os_string()
}

/// `hfloc localize` against the scene map with `extra` options.
fn localize(
    images: &Path,
    list: Option<&Path>,
    camera: &Path,
    out: &Path,
    extra: &[&str],
) -> Outcome {
    localize_against(&scene_map().path, images, list, camera, out, extra)
}

/// `hfloc localize` against `map` with `extra` options (the shipped model unless they name one).
fn localize_against(
    map: &Path,
    images: &Path,
    list: Option<&Path>,
    camera: &Path,
    out: &Path,
    extra: &[&str],
) -> Outcome {
    let mut args = vec![
        os("localize"),
        os("--map"),
        os(map),
        os("--images"),
        os(images),
        os("--camera"),
        os(camera),
        os("--out"),
        os(out),
    ];
    if !extra.contains(&"--model") {
        args.extend([os("--model"), os(model())]);
    }
    if let Some(list) = list {
        args.extend([os("--list"), os(list)]);
    }
    args.extend(extra.iter().map(os));
    run("hfloc", args)
}

fn assert_near_ground_truth(poses: &[(String, hfloc_core::pose::Pose)]) {
    for (name, pose) in poses {
        let truth = ground_truth(name);
        let (position, rotation) = (pose.position_error(&truth), pose.rotation_error_deg(&truth));
        assert!(
            position <= MAX_POSITION_M && rotation <= MAX_ROTATION_DEG,
            "{name}: {position:.3} m, {rotation:.2} deg off the ground truth"
        );
    }
}

fn write_list(path: &Path, names: &[&str]) {
    std::fs::write(path, names.join("\n") + "\n").unwrap();
}

fn copy_image(name: &str, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    std::fs::copy(scene().join("images").join(name), to.join(name)).unwrap();
}

/// Localizes the scene's queries against `map` and checks that each one is near its ground
/// truth.
fn assert_every_query_localizes_against(map: &Path) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("poses.txt");
    localize_against(
        map,
        &scene().join("images"),
        Some(&scene().join("queries.txt")),
        &scene().join("cameras.txt"),
        &out,
        &[],
    )
    .expect_code(0);
    let poses = read_poses(&out);
    let names: Vec<&str> = poses.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, queries());
    assert_near_ground_truth(&poses);
}

#[test]
fn map_built_from_the_references_localizes_every_query_near_its_ground_truth() {
    assert_every_query_localizes_against(&scene_map().path);
}

#[test]
fn map_with_stand_ins_searches_fewer_rows_and_still_localizes_every_query() {
    let dir = tempfile::tempdir().unwrap();
    let map = dir.path().join("stand-ins.hfmap");
    run(
        "hfmap",
        [
            os("build"),
            os("--dataset"),
            os(scene()),
            os("--model"),
            os(model()),
            os("--width"),
            os(WIDTH),
            os("--height"),
            os(HEIGHT),
            os("--max-keypoints"),
            os(MAX_KEYPOINTS),
            os("--stand-in-cos"),
            os("0.9"),
            os("--no-progress"),
            os("--out"),
            os(&map),
        ],
    )
    .expect_code(0);
    let info = run("hfmap", [os("info"), os(&map)]);
    info.expect_code(0);
    assert!(
        info.stdout.contains("stand-ins                yes"),
        "{}",
        info.stdout
    );
    assert_every_query_localizes_against(&map);
}

#[test]
fn map_records_the_extractor_settings_it_was_built_with() {
    let info = run("hfmap", [os("info"), os(&scene_map().path)]);
    info.expect_code(0);
    assert!(info.stdout.contains("hfnet-fp32.onnx:"), "{}", info.stdout);
    assert!(
        info.stdout.contains(&format!("input {WIDTH}x{HEIGHT}")),
        "{}",
        info.stdout
    );
    assert!(
        info.stdout
            .contains(&format!("max {MAX_KEYPOINTS} keypoints")),
        "{}",
        info.stdout
    );
}

#[test]
fn localize_writes_every_readable_pose_names_each_unreadable_image_and_exits_3() {
    let dir = tempfile::tempdir().unwrap();
    let images = dir.path().join("images");
    copy_image("0002.jpg", &images);
    copy_image("0006.jpg", &images);
    std::fs::write(images.join("empty.jpg"), b"").unwrap();
    std::fs::write(images.join("garbage.jpg"), b"\xff\xd8 not a jpeg").unwrap();
    let list = dir.path().join("list.txt");
    write_list(
        &list,
        &[
            "0002.jpg",
            "empty.jpg",
            "missing.jpg",
            "garbage.jpg",
            "0006.jpg",
        ],
    );
    let out_dir = dir.path().join("out");
    std::fs::create_dir(&out_dir).unwrap();
    let out = out_dir.join("poses.txt");
    let outcome = localize(
        &images,
        Some(&list),
        &scene().join("cameras.txt"),
        &out,
        &[],
    );
    outcome.expect_code(3);
    let poses = read_poses(&out);
    let names: Vec<&str> = poses.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["0002.jpg", "0006.jpg"]);
    assert_near_ground_truth(&poses);
    for bad in ["empty.jpg", "missing.jpg", "garbage.jpg"] {
        assert!(outcome.stderr.contains(bad), "{bad}: {}", outcome.stderr);
    }
    assert!(outcome.stderr.contains("3 failed"), "{}", outcome.stderr);
    // Written atomically: the poses file and nothing else.
    let left: Vec<_> = std::fs::read_dir(&out_dir).unwrap().collect();
    assert_eq!(left.len(), 1, "{left:?}");
}

#[test]
fn intrinsics_of_the_same_aspect_are_scaled_and_of_another_refused() {
    let dir = tempfile::tempdir().unwrap();
    let list = dir.path().join("list.txt");
    write_list(&list, &["0006.jpg"]);
    let out = dir.path().join("poses.txt");

    // The scene's calibration at twice the size: the same camera, scaled back.
    let fields: Vec<String> = scene_camera_line()
        .split_whitespace()
        .map(str::to_owned)
        .collect();
    let doubled: Vec<String> = fields
        .iter()
        .enumerate()
        .map(|(i, f)| {
            if i >= 2 {
                (f.parse::<f64>().unwrap() * 2.0).to_string()
            } else {
                f.clone()
            }
        })
        .collect();
    let camera = dir.path().join("cameras.txt");
    std::fs::write(&camera, doubled.join(" ") + "\n").unwrap();
    localize(&scene().join("images"), Some(&list), &camera, &out, &[]).expect_code(0);
    let poses = read_poses(&out);
    assert_eq!(poses.len(), 1);
    assert_near_ground_truth(&poses);

    // 640x480 for 1024x683 frames: no scaling fixes that.
    std::fs::write(&camera, "1 PINHOLE 640 480 554.26 554.26 320 240\n").unwrap();
    let outcome = localize(&scene().join("images"), Some(&list), &camera, &out, &[]);
    outcome.expect_code(3);
    assert!(outcome.stderr.contains("aspect"), "{}", outcome.stderr);
    assert!(read_poses(&out).is_empty());
}

#[test]
fn model_other_than_the_maps_is_refused_naming_both_unless_allowed() {
    let dir = tempfile::tempdir().unwrap();
    let list = dir.path().join("list.txt");
    write_list(&list, &["0002.jpg"]);
    let out = dir.path().join("poses.txt");
    let other = root().join("models/hfnet-int8.onnx");
    let other = other.to_str().unwrap();
    let images = scene().join("images");
    let camera = scene().join("cameras.txt");
    let outcome = localize(&images, Some(&list), &camera, &out, &["--model", other]);
    outcome.expect_code(1);
    for needle in [
        "hfnet-int8.onnx",
        "hfnet-fp32.onnx",
        "--allow-model-mismatch",
    ] {
        assert!(
            outcome.stderr.contains(needle),
            "{needle}: {}",
            outcome.stderr
        );
    }
    assert!(!out.exists(), "a refused run must not write poses");
    localize(
        &images,
        Some(&list),
        &camera,
        &out,
        &["--model", other, "--allow-model-mismatch"],
    )
    .expect_code(0);
}

#[test]
fn damaged_or_old_map_is_refused_saying_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(&scene_map().path).unwrap();
    let list = dir.path().join("list.txt");
    write_list(&list, &["0002.jpg"]);
    let out = dir.path().join("poses.txt");
    let cases: [(&str, Vec<u8>, &[&str]); 2] = [
        (
            "truncated",
            bytes[..bytes.len() / 2].to_vec(),
            &["truncated"],
        ),
        (
            "version 1",
            {
                let mut old = bytes.clone();
                old[8..12].copy_from_slice(&1u32.to_le_bytes());
                old
            },
            &["version 1", "hfmap build"],
        ),
    ];
    for (case, damaged, needles) in cases {
        let map = dir.path().join("damaged.hfmap");
        std::fs::write(&map, damaged).unwrap();
        let outcome = localize_against(
            &map,
            &scene().join("images"),
            Some(&list),
            &scene().join("cameras.txt"),
            &out,
            &[],
        );
        outcome.expect_code(1);
        for needle in needles {
            assert!(
                outcome.stderr.contains(needle),
                "{case}: {}",
                outcome.stderr
            );
        }
    }
}

/// A board config for `hfloc run` on the scene map, streaming to `sink`.
fn board_config(dir: &Path, intrinsics_line: &str, sink: &Path) -> PathBuf {
    let text = format!(
        r#"board = "e2e"

[camera]
device = "/dev/null"
format = "GREY"
width = 1024
height = 683
fps = 30

[intrinsics]
cameras_txt_line = "{intrinsics_line}"

[model]
path = "{model}"
input_width = {WIDTH}
input_height = {HEIGHT}

[map]
path = "{map}"

[runtime]
threads = 1
frame_budget_ms = 600000

[sink]
target = "file:{sink}"

[replay]
rate_hz = 1.0
looping = false
"#,
        model = model().display(),
        map = scene_map().path.display(),
        sink = sink.display(),
    );
    let path = dir.join("board.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn run_replay(config: &Path, replay: &Path) -> Outcome {
    let mut source = OsString::from("replay:");
    source.push(replay);
    run(
        "hfloc",
        [
            os("run"),
            os("--config"),
            os(config),
            os("--source"),
            source,
        ],
    )
}

/// The documented line: `sequence`, `timestamp_ns`, `status`, `qvec`, `tvec`, `inliers`,
/// `place`, `prior`, `latency_us`, nothing else, each of its type.
fn check_schema(line: &str) -> serde_json::Map<String, serde_json::Value> {
    use serde_json::Value;
    let value: Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("{line}: {e}"));
    let Value::Object(object) = value else {
        panic!("{line}: not an object");
    };
    let mut keys: Vec<&str> = object.keys().map(String::as_str).collect();
    keys.sort_unstable();
    assert_eq!(
        keys,
        [
            "inliers",
            "latency_us",
            "place",
            "prior",
            "qvec",
            "sequence",
            "status",
            "timestamp_ns",
            "tvec"
        ],
        "{line}"
    );
    let status = object["status"].as_str().unwrap_or_default();
    assert!(
        ["localized", "coarse_only", "failed", "skipped"].contains(&status),
        "{line}"
    );
    for key in ["sequence", "timestamp_ns", "inliers", "latency_us"] {
        assert!(object[key].is_u64(), "{key}: {line}");
    }
    assert!(object["prior"].is_boolean(), "{line}");
    assert!(
        object["place"].is_u64() || object["place"].is_null(),
        "{line}"
    );
    for (key, len) in [("qvec", 4), ("tvec", 3)] {
        match &object[key] {
            Value::Array(items) => {
                assert_eq!(status, "localized", "{line}");
                assert_eq!(items.len(), len, "{line}");
                assert!(items.iter().all(Value::is_f64), "{line}");
            }
            Value::Null => assert_ne!(status, "localized", "{line}"),
            _ => panic!("{key}: {line}"),
        }
    }
    object
}

/// A replay folder inside a COLMAP scene layout (its `cameras.txt` beside `images/`).
fn replay_scene(dir: &Path, names: &[&str]) -> PathBuf {
    let images = dir.join("scene/images");
    for name in names {
        copy_image(name, &images);
    }
    std::fs::copy(scene().join("cameras.txt"), dir.join("scene/cameras.txt")).unwrap();
    images
}

#[test]
fn replay_streams_json_lines_of_the_documented_schema() {
    let dir = tempfile::tempdir().unwrap();
    let images = replay_scene(dir.path(), &["0002.jpg", "0006.jpg"]);
    let sink = dir.path().join("poses.jsonl");
    let config = board_config(dir.path(), &scene_camera_line(), &sink);
    run_replay(&config, &images).expect_code(0);
    let text = std::fs::read_to_string(&sink).unwrap();
    let lines: Vec<_> = text.lines().map(check_schema).collect();
    assert!(!lines.is_empty(), "no pose streamed");
    assert!(
        lines.iter().any(|l| l["status"] == "localized"),
        "no frame localized: {text}"
    );
}

#[test]
fn replay_skips_a_corrupt_file_counting_it_and_logging_it_once() {
    let dir = tempfile::tempdir().unwrap();
    let images = replay_scene(dir.path(), &["0002.jpg", "0006.jpg"]);
    std::fs::write(images.join("0004-corrupt.jpg"), b"\xff\xd8 cut short").unwrap();
    let sink = dir.path().join("poses.jsonl");
    let config = board_config(dir.path(), &scene_camera_line(), &sink);
    let outcome = run_replay(&config, &images);
    outcome.expect_code(0);
    assert_eq!(
        outcome.stderr.matches("0004-corrupt.jpg").count(),
        1,
        "{}",
        outcome.stderr
    );
    assert!(outcome.stderr.contains("1 corrupt"), "{}", outcome.stderr);
    let text = std::fs::read_to_string(&sink).unwrap();
    text.lines().for_each(|l| drop(check_schema(l)));
    assert!(!text.is_empty(), "the readable frames must still stream");
}

#[test]
fn board_intrinsics_of_another_aspect_refuse_to_start() {
    let dir = tempfile::tempdir().unwrap();
    // No cameras.txt beside the folder: the board's intrinsics apply.
    let images = dir.path().join("frames");
    copy_image("0002.jpg", &images);
    let sink = dir.path().join("poses.jsonl");
    let config = board_config(dir.path(), "1 PINHOLE 640 480 554.26 554.26 320 240", &sink);
    let outcome = run_replay(&config, &images);
    outcome.expect_code(1);
    assert!(
        outcome.stderr.contains("640x480") && outcome.stderr.contains("1024x683"),
        "{}",
        outcome.stderr
    );
}
