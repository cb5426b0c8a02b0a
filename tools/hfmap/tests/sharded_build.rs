//! `hfmap stage` (plan → extract → pairs → match → reduce, each parallel stage in shards)
//! against the one-process `hfmap build`, on the bundled fountain-P11 scene with the committed
//! student model at 320x240: the same map bytes for 1, 3 and 4 shards, and every bad input a
//! cluster run meets (another run's shard, a truncated or missing one, a rerun, a bad image).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The repository root.
fn root() -> PathBuf {
    hfloc_testkit::manifest_dir!().join("../..")
}

fn scene() -> PathBuf {
    root().join("maps/fountain-P11")
}

/// The build options of every map here; `keypoints` varies to make another run.
fn options(dataset: &Path, keypoints: &str) -> Vec<String> {
    [
        "--dataset",
        dataset.to_str().unwrap(),
        "--model",
        root().join("models/hfnet-fp32.onnx").to_str().unwrap(),
        "--width",
        "320",
        "--height",
        "240",
        "--max-keypoints",
        keypoints,
        "--no-progress",
    ]
    .map(str::to_owned)
    .to_vec()
}

fn hfmap(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut command = Command::new(env!("CARGO_BIN_EXE_hfmap"));
    command.args(args).env("RUST_LOG", "info");
    for var in [
        "SLURM_ARRAY_TASK_ID",
        "SLURM_ARRAY_TASK_MIN",
        "SLURM_ARRAY_TASK_STEP",
        "SLURM_ARRAY_TASK_COUNT",
        "SLURM_CPUS_PER_TASK",
    ] {
        command.env_remove(var);
    }
    command.envs(env.iter().copied());
    command.output().unwrap()
}

fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

/// Runs `hfmap stage <args>` and fails the test with its log unless it succeeds.
fn stage_ok(args: &[&str], env: &[(&str, &str)]) -> String {
    let mut full = vec!["stage"];
    full.extend_from_slice(args);
    let output = hfmap(&full, env);
    assert!(
        output.status.success(),
        "hfmap {full:?} failed:\n{}",
        stderr(&output)
    );
    stderr(&output)
}

/// Runs `hfmap stage <args>`, expects it to fail, and returns its log.
fn stage_fails(args: &[&str]) -> String {
    let mut full = vec!["stage"];
    full.extend_from_slice(args);
    let output = hfmap(&full, &[]);
    assert!(
        !output.status.success(),
        "hfmap {full:?} succeeded:\n{}",
        stderr(&output)
    );
    stderr(&output)
}

fn plan(dataset: &Path, keypoints: &str, run: &Path, out: &Path, extract: u32, matches: u32) {
    let mut args: Vec<String> = vec!["plan".into()];
    args.extend(options(dataset, keypoints));
    args.extend([
        "--out".into(),
        out.to_str().unwrap().into(),
        "--run".into(),
        run.to_str().unwrap().into(),
        "--extract-shards".into(),
        extract.to_string(),
        "--match-shards".into(),
        matches.to_string(),
    ]);
    stage_ok(&args.iter().map(String::as_str).collect::<Vec<_>>(), &[]);
}

fn features_file(run: &Path, index: u32, count: u32) -> PathBuf {
    run.join(format!("features/features-{index:04}-of-{count:04}.bin"))
}

#[test]
fn sharded_build_writes_the_same_map_bytes_as_the_one_process_build_for_1_3_and_4_shards() {
    let tmp = tempfile::tempdir().unwrap();
    let reference = tmp.path().join("one-process.hfmap");
    let mut args = vec!["build".to_owned()];
    args.extend(options(&scene(), "1000"));
    args.extend(["--threads".into(), "2".into(), "--out".into()]);
    args.push(reference.to_str().unwrap().into());
    let output = hfmap(&args.iter().map(String::as_str).collect::<Vec<_>>(), &[]);
    assert!(output.status.success(), "{}", stderr(&output));
    let expected = std::fs::read(&reference).unwrap();
    let expected_report =
        hfmap::report::read_report(&hfmap::report::report_path(&reference)).unwrap();
    assert!(expected_report.points > 100, "a map worth comparing");

    for n in [1u32, 3, 4] {
        let run = tmp.path().join(format!("run-{n}"));
        let out = tmp.path().join(format!("sharded-{n}.hfmap"));
        // Extraction in n shards and matching in n + 1, so the two splits differ.
        plan(&scene(), "1000", &run, &out, n, n + 1);
        let run_arg = run.to_str().unwrap();
        for i in 0..n {
            let shard = format!("{i}/{n}");
            stage_ok(
                &[
                    "extract",
                    "--run",
                    run_arg,
                    "--shard",
                    &shard,
                    "--threads",
                    "1",
                ],
                &[],
            );
        }
        stage_ok(&["pairs", "--run", run_arg], &[]);
        // The match array as Slurm numbers it with --array=1-<n+1>: positions, not ids.
        let count = (n + 1).to_string();
        for id in 1..=n + 1 {
            let id = id.to_string();
            stage_ok(
                &["match", "--run", run_arg],
                &[
                    ("SLURM_ARRAY_TASK_ID", &id),
                    ("SLURM_ARRAY_TASK_MIN", "1"),
                    ("SLURM_ARRAY_TASK_COUNT", &count),
                    ("SLURM_CPUS_PER_TASK", "1"),
                ],
            );
        }
        stage_ok(&["reduce", "--run", run_arg], &[]);
        let got = std::fs::read(&out).unwrap();
        assert!(
            got == expected,
            "the {n}-shard map differs from the one-process map"
        );
        let report = hfmap::report::read_report(&hfmap::report::report_path(&out)).unwrap();
        assert_eq!(
            (
                report.pairs,
                report.verified_matches,
                report.tracks,
                report.points
            ),
            (
                expected_report.pairs,
                expected_report.verified_matches,
                expected_report.tracks,
                expected_report.points
            )
        );
    }
}

#[test]
fn stage_refuses_a_shard_of_another_run_naming_the_file_and_what_differs() {
    let tmp = tempfile::tempdir().unwrap();
    let (run, other) = (tmp.path().join("run"), tmp.path().join("other"));
    plan(&scene(), "300", &run, &tmp.path().join("a.hfmap"), 2, 1);
    plan(&scene(), "200", &other, &tmp.path().join("b.hfmap"), 2, 1);
    let run_arg = run.to_str().unwrap();
    stage_ok(&["extract", "--run", run_arg], &[]);
    stage_ok(
        &[
            "extract",
            "--run",
            other.to_str().unwrap(),
            "--shard",
            "1/2",
        ],
        &[],
    );

    // Another run's shard (other detector settings) in this run's place.
    std::fs::copy(features_file(&other, 1, 2), features_file(&run, 1, 2)).unwrap();
    let log = stage_fails(&["pairs", "--run", run_arg]);
    assert!(
        log.contains("features-0001-of-0002.bin") && log.contains("the settings hash"),
        "{log}"
    );
    // This run's shard 0 renamed as shard 1: another image list.
    std::fs::copy(features_file(&run, 0, 2), features_file(&run, 1, 2)).unwrap();
    let log = stage_fails(&["pairs", "--run", run_arg]);
    assert!(
        log.contains("features-0001-of-0002.bin") && log.contains("the image list hash"),
        "{log}"
    );
    // A rerun of the stage refuses to overwrite it silently too.
    let log = stage_fails(&["extract", "--run", run_arg, "--shard", "1/2"]);
    assert!(
        log.contains("extract shard 1/2") && log.contains("another run"),
        "{log}"
    );

    // A shard index of another array size, and a second plan in the same folder.
    let log = stage_fails(&["extract", "--run", run_arg, "--shard", "0/3"]);
    assert!(
        log.contains("0/3") && log.contains("planned with 2 extract shards"),
        "{log}"
    );
    let mut args: Vec<String> = vec!["plan".into()];
    args.extend(options(&scene(), "400"));
    args.extend(["--out", "c.hfmap", "--run", run_arg].map(str::to_owned));
    let log = stage_fails(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(
        log.contains("another run's plan") && log.contains("extractor"),
        "{log}"
    );
}

#[test]
fn truncated_shard_is_refused_missing_one_named_and_a_rerun_redoes_only_what_is_incomplete() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let out = tmp.path().join("map.hfmap");
    plan(&scene(), "300", &run, &out, 3, 2);
    let run_arg = run.to_str().unwrap();
    stage_ok(&["extract", "--run", run_arg, "--shard", "0/3"], &[]);
    stage_ok(&["extract", "--run", run_arg, "--shard", "2/3"], &[]);

    let log = stage_fails(&["pairs", "--run", run_arg]);
    assert!(
        log.contains("features-0001-of-0003.bin is missing")
            && log.contains("hfmap stage extract` for shard 1/3"),
        "{log}"
    );

    // A file cut short (a copy that did not finish) is refused by name; the rerun redoes it
    // and the missing shard, and leaves the complete one alone.
    let file = features_file(&run, 0, 3);
    let bytes = std::fs::read(&file).unwrap();
    std::fs::write(&file, &bytes[..bytes.len() / 2]).unwrap();
    let log = stage_fails(&["pairs", "--run", run_arg]);
    assert!(
        log.contains("features-0000-of-0003.bin") && log.contains("truncated"),
        "{log}"
    );
    let modified = |i| {
        std::fs::metadata(features_file(&run, i, 3))
            .unwrap()
            .modified()
            .unwrap()
    };
    let complete = modified(2);
    let log = stage_ok(&["extract", "--run", run_arg], &[]);
    assert!(
        log.contains("extract shard 2/3") && log.contains("complete, skipped"),
        "{log}"
    );
    assert_eq!(log.matches("complete, skipped").count(), 1, "{log}");
    assert!(log.contains("redoing it"), "{log}");
    assert_eq!(modified(2), complete, "a complete shard is not rewritten");
    // The redone shard holds the same features (only its recorded extraction time differs).
    let features = |bytes: &[u8]| {
        hfmap::shard::decode_features(&file, &bytes[hfmap::shard::HEADER_LEN..])
            .unwrap()
            .features
    };
    assert!(features(&std::fs::read(&file).unwrap()) == features(&bytes));

    stage_ok(&["pairs", "--run", run_arg], &[]);
    stage_ok(&["match", "--run", run_arg], &[]);
    let log = stage_ok(&["match", "--run", run_arg], &[]);
    assert_eq!(log.matches("complete, skipped").count(), 2, "{log}");
    stage_ok(&["reduce", "--run", run_arg], &[]);
    hfloc_map::Map::open(&out).expect("the reduce writes a valid map");
}

#[test]
fn failing_extraction_names_the_shard_and_the_image() {
    let tmp = tempfile::tempdir().unwrap();
    let dataset = tmp.path().join("fountain-P11");
    std::fs::create_dir_all(dataset.join("images")).unwrap();
    for file in [
        "cameras.txt",
        "images.txt",
        "points3D.txt",
        "references.txt",
    ] {
        std::fs::copy(scene().join(file), dataset.join(file)).unwrap();
    }
    for entry in std::fs::read_dir(scene().join("images")).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), dataset.join("images").join(entry.file_name())).unwrap();
    }
    let run = tmp.path().join("run");
    plan(&dataset, "300", &run, &tmp.path().join("map.hfmap"), 2, 1);
    // The last reference (shard 1 of 2) is damaged after the plan.
    let list = hfloc_map::read_name_list(dataset.join("references.txt")).unwrap();
    let last = list.last().unwrap();
    std::fs::write(dataset.join("images").join(last), b"not a jpeg").unwrap();
    let log = stage_fails(&["extract", "--run", run.to_str().unwrap()]);
    assert!(
        log.contains("extract shard 1/2") && log.contains(&format!("image {last:?}")),
        "{log}"
    );
}

#[test]
fn a_run_of_an_older_format_is_refused_naming_its_format() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    plan(&scene(), "300", &run, &tmp.path().join("map.hfmap"), 1, 1);
    // A run planned before the epipolar search: format 2, no `search` in `[matching]`.
    let manifest = run.join(hfmap::run::MANIFEST);
    let text = std::fs::read_to_string(&manifest).unwrap();
    let format = format!("format = {}", hfmap::run::RUN_FORMAT);
    assert!(text.contains(&format), "{text}");
    let older: String = text
        .replace(&format, "format = 2")
        .lines()
        .filter(|line| !line.starts_with("search ="))
        .map(|line| format!("{line}\n"))
        .collect();
    std::fs::write(&manifest, older).unwrap();
    let log = stage_fails(&["extract", "--run", run.to_str().unwrap()]);
    assert!(
        log.contains("run format 2, this hfmap reads 3") && log.contains("run.toml"),
        "{log}"
    );
}
