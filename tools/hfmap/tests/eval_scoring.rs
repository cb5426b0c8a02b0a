//! `hfmap eval`: scoring maths on hand-made poses, the results.csv format, the night
//! degradation, and the whole command on fountain-P11 with the random-weight test model.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

use hfloc_core::pose::Pose;
use hfmap::eval::dark::{DarkParams, degrade_dark};
use hfmap::eval::figures::{ErrorCurve, cumulative_steps};
use hfmap::eval::night::{NightParams, degrade_night};
use hfmap::eval::results::{CSV_HEADER, QueryRecord, Timings, parse_csv, read_csv, render_csv};
use hfmap::eval::scoring::{
    OUTDOOR_THRESHOLDS, Threshold, median, object_thresholds, pose_errors, recall, summarize,
    within,
};
use hfmap::eval::{error_curves, find_scenes};
use nalgebra::{Point3, UnitQuaternion, Vector3};

fn record(status: &str, position: Option<f64>, rotation: Option<f64>) -> QueryRecord {
    QueryRecord {
        method: "hfloc".into(),
        scene: "scene".into(),
        condition: "day".into(),
        query: "q.jpg".into(),
        status: status.into(),
        inliers: 40,
        position_error_m: position,
        rotation_error_deg: rotation,
        timings: Timings {
            features_ms: 10.0,
            global_ms: 1.0,
            covis_ms: 0.5,
            local_ms: 3.0,
            pnp_ms: 2.0,
            total_ms: 16.5,
        },
    }
}

#[test]
fn known_offsets_give_the_expected_position_and_rotation_errors() {
    let rotation = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1);
    let center = Point3::new(1.0, 2.0, -3.0);
    let truth = Pose::from_rotation_and_center(rotation, &center);
    let tilt = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 3f64.to_radians());
    let estimate =
        Pose::from_rotation_and_center(tilt * rotation, &(center + Vector3::new(0.3, 0.0, 0.4)));
    let (position, angle) = pose_errors(&estimate, &truth);
    assert!((position - 0.5).abs() < 1e-12, "{position}");
    assert!((angle - 3.0).abs() < 1e-9, "{angle}");

    // A pure translation of the camera (same orientation) has no rotation error, and the
    // error is measured between centres, not between translation vectors.
    let moved = Pose::from_rotation_and_center(rotation, &(center + Vector3::new(0.0, 2.0, 0.0)));
    let (position, angle) = pose_errors(&moved, &truth);
    assert!((position - 2.0).abs() < 1e-12);
    assert!(angle < 1e-9);
    assert!((moved.translation - truth.translation).norm() > 1.9);
}

#[test]
fn recall_thresholds_are_inclusive_and_count_only_localized_queries() {
    let t = Threshold {
        position_m: 0.25,
        rotation_deg: 2.0,
    };
    assert!(
        within(&record("localized", Some(0.25), Some(2.0)), &t),
        "equal to the threshold counts"
    );
    assert!(!within(
        &record("localized", Some(0.250_000_1), Some(1.0)),
        &t
    ));
    assert!(!within(
        &record("localized", Some(0.1), Some(2.000_001)),
        &t
    ));
    assert!(
        !within(&record("coarse", Some(0.01), Some(0.1)), &t),
        "a retrieval-only pose never counts"
    );
    assert!(!within(&record("failed", None, None), &t));

    let records = [
        record("localized", Some(0.01), Some(0.1)),
        record("localized", Some(0.4), Some(4.0)),
        record("failed", None, None),
        record("coarse", Some(0.3), Some(3.0)),
    ];
    let refs: Vec<&QueryRecord> = records.iter().collect();
    let recalls = OUTDOOR_THRESHOLDS.map(|t| recall(&refs, &t));
    assert_eq!(
        recalls,
        [0.25, 0.25, 0.5, 0.5],
        "failures stay in the denominator"
    );
    assert_eq!(recall(&[], &t), 0.0);
}

#[test]
fn object_thresholds_are_the_building_ones_fifty_times_smaller() {
    let object = object_thresholds();
    let expected_mm = [1.0, 5.0, 10.0, 100.0];
    for ((o, b), mm) in object.iter().zip(&OUTDOOR_THRESHOLDS).zip(expected_mm) {
        assert!((o.position_m * 1e3 - mm).abs() < 1e-9);
        assert_eq!(o.rotation_deg, b.rotation_deg);
    }
}

#[test]
fn medians_take_the_middle_value_or_the_mean_of_the_two_middle_ones() {
    assert_eq!(median([3.0, 1.0, 2.0]), Some(2.0));
    assert_eq!(median([4.0, 1.0, 3.0, 2.0]), Some(2.5));
    assert_eq!(
        median([f64::NAN, 5.0, f64::INFINITY]),
        Some(5.0),
        "non-finite values are ignored"
    );
    assert_eq!(median(std::iter::empty()), None);
}

#[test]
fn summary_counts_failures_and_takes_error_medians_over_localized_queries() {
    let records = [
        record("localized", Some(0.1), Some(1.0)),
        record("localized", Some(0.3), Some(3.0)),
        record("coarse", Some(9.0), Some(40.0)),
        record("failed", None, None),
    ];
    let refs: Vec<&QueryRecord> = records.iter().collect();
    let s = summarize(&refs);
    assert_eq!((s.queries, s.localized, s.failures), (4, 2, 2));
    assert!((s.median_position_m.unwrap() - 0.2).abs() < 1e-12);
    assert!((s.median_rotation_deg.unwrap() - 2.0).abs() < 1e-12);
    assert_eq!(s.recall_outdoor, [0.0, 0.25, 0.5, 0.5]);
    assert_eq!(s.median_timings.total_ms, 16.5);
}

#[test]
fn results_csv_round_trips_exactly() {
    let mut odd = record("localized", Some(1.234_567_890_123e-5), Some(0.1 + 0.2));
    odd.query = "night, \"shot\" 3.jpg".into();
    odd.timings.pnp_ms = 1.0 / 3.0;
    let records = vec![
        odd,
        record("failed", None, None),
        record("coarse", Some(2.5), Some(12.0)),
    ];
    let text = render_csv(&records);
    assert!(text.starts_with(&(CSV_HEADER.join(",") + "\n")));
    assert_eq!(text.lines().count(), 4);
    let back = parse_csv(Path::new("results.csv"), &text).unwrap();
    assert_eq!(back, records);

    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("results.csv");
    std::fs::write(&path, &text).unwrap();
    assert_eq!(read_csv(&path).unwrap(), records);
}

#[test]
fn results_csv_errors_name_the_line_and_the_problem() {
    let path = Path::new("other.csv");
    let err = parse_csv(path, "method,scene\nx,y\n")
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("other.csv: line 1") && err.contains("header"),
        "{err}"
    );
    let bad = format!(
        "{}\nm,s,day,q,localized,ten,0.1,1,1,1,1,1,1,5\n",
        CSV_HEADER.join(",")
    );
    let err = parse_csv(path, &bad).unwrap_err().to_string();
    assert!(err.contains("line 2") && err.contains("inliers"), "{err}");
    let short = format!("{}\nm,s,day\n", CSV_HEADER.join(","));
    assert!(
        parse_csv(path, &short)
            .unwrap_err()
            .to_string()
            .contains("3 fields")
    );
}

fn gradient(width: usize, height: usize) -> Vec<u8> {
    (0..width * height)
        .map(|i| ((i % width) * 255 / (width - 1)) as u8 / 2 + ((i / width) * 100 / height) as u8)
        .collect()
}

#[test]
fn night_degradation_is_deterministic_per_name_and_darker() {
    let (w, h) = (64, 48);
    let day = gradient(w, h);
    let params = NightParams::default();
    let a = degrade_night(&day, w, h, "0002.jpg", &params);
    let b = degrade_night(&day, w, h, "0002.jpg", &params);
    assert_eq!(a, b, "same seed and name, same pixels");
    assert_ne!(
        a,
        degrade_night(&day, w, h, "0006.jpg", &params),
        "the noise differs per query"
    );
    assert_ne!(
        a,
        degrade_night(&day, w, h, "0002.jpg", &NightParams { seed: 7, ..params })
    );
    assert!(
        mean(&a) < 0.6 * mean(&day),
        "night {} vs day {}",
        mean(&a),
        mean(&day)
    );

    // Without noise and blur, it is exactly the gamma curve.
    let clean = degrade_night(
        &day,
        w,
        h,
        "x",
        &NightParams {
            noise_sigma: 0.0,
            blur_sigma: 0.0,
            ..params
        },
    );
    for (&n, &d) in clean.iter().zip(&day) {
        let expected = (255.0 * (f64::from(d) / 255.0).powf(params.gamma)).round() as u8;
        assert_eq!(n, expected);
    }
}

fn mean(p: &[u8]) -> f64 {
    p.iter().map(|&v| f64::from(v)).sum::<f64>() / p.len() as f64
}

#[test]
fn dark_degradation_is_deterministic_per_name_and_far_darker() {
    let (w, h) = (64, 48);
    let day = gradient(w, h);
    let params = DarkParams::default();
    let a = degrade_dark(&day, w, h, "0002.jpg", &params).unwrap();
    assert_eq!(a.len(), day.len());
    assert_eq!(
        a,
        degrade_dark(&day, w, h, "0002.jpg", &params).unwrap(),
        "same seed and name, same pixels (JPEG included)"
    );
    assert_ne!(
        a,
        degrade_dark(&day, w, h, "0006.jpg", &params).unwrap(),
        "the noise differs per query"
    );
    assert_ne!(
        a,
        degrade_dark(&day, w, h, "0002.jpg", &DarkParams { seed: 7, ..params }).unwrap()
    );
    // x0.06 in linear light is 0.06^(1/2.2) = 0.28 of the display level.
    assert!(
        mean(&a) < 0.4 * mean(&day),
        "dark {} vs day {}",
        mean(&a),
        mean(&day)
    );
    let night = degrade_night(&day, w, h, "0002.jpg", &NightParams::default());
    assert!(
        a.iter().max() < night.iter().max(),
        "dark clips the highlights night keeps"
    );
}

/// Variance of the linearised pixels of a flat image at `level`, shot noise only.
fn linear_variance(level: u8, params: &DarkParams) -> f64 {
    let (w, h) = (128, 128);
    let out = degrade_dark(&vec![level; w * h], w, h, "flat", params).unwrap();
    let linear: Vec<f64> = out
        .iter()
        .map(|&p| (f64::from(p) / 255.0).powf(params.gamma))
        .collect();
    let m = linear.iter().sum::<f64>() / linear.len() as f64;
    linear.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / linear.len() as f64
}

#[test]
fn dark_shot_noise_variance_grows_with_the_signal() {
    let shot_only = DarkParams {
        read_noise_e: 0.0,
        blur_sigma: 0.0,
        jpeg_quality: None,
        ..DarkParams::default()
    };
    // Linear 0.22 and 1.0: 79 and 360 electrons, so the variance in linear light should be
    // about 4.6 times larger at white (Poisson: variance = mean).
    let (dim, bright) = (
        linear_variance(128, &shot_only),
        linear_variance(255, &shot_only),
    );
    assert!(
        bright > 3.0 * dim,
        "variance {bright} at white vs {dim} at 128"
    );
    // Read noise alone (σ = 0.02 in linear light; shot noise 1e-4) does not depend on it.
    let read_only = DarkParams {
        exposure: 1.0,
        full_well_e: 1e8,
        read_noise_e: 2e6,
        ..shot_only
    };
    let (dim, bright) = (
        linear_variance(64, &read_only),
        linear_variance(200, &read_only),
    );
    assert!(
        bright < 1.5 * dim && dim < 1.5 * bright,
        "read-noise variance {bright} vs {dim}"
    );
}

#[test]
fn degrade_subcommand_writes_the_pixels_eval_sees() {
    let tmp = tempfile::tempdir().unwrap();
    let (w, h) = (64, 48);
    let day = gradient(w, h);
    let input = tmp.path().join("0002.png");
    image::GrayImage::from_raw(w as u32, h as u32, day.clone())
        .unwrap()
        .save(&input)
        .unwrap();
    for (condition, expected) in [
        (
            "dark",
            degrade_dark(&day, w, h, "sub/0002.jpg", &DarkParams::default()).unwrap(),
        ),
        (
            "night",
            degrade_night(&day, w, h, "sub/0002.jpg", &NightParams::default()),
        ),
    ] {
        let out = tmp.path().join(format!("{condition}.png"));
        let output = Command::new(env!("CARGO_BIN_EXE_hfmap"))
            .args([
                "degrade",
                "--condition",
                condition,
                "--name",
                "sub/0002.jpg",
                "--in",
            ])
            .arg(&input)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            output.status.success(),
            "{}",
            String::from_utf8_lossy(&output.stderr)
        );
        let written = image::open(&out).unwrap().into_luma8();
        assert_eq!(written.dimensions(), (w as u32, h as u32));
        assert_eq!(written.into_raw(), expected, "{condition}");
    }
}

#[test]
fn cumulative_curve_rises_to_the_localized_fraction() {
    let curve = ErrorCurve {
        label: "m".into(),
        errors_m: vec![0.5, 0.01, 2.0],
        queries: 4,
    };
    let steps = cumulative_steps(&curve, 20.0);
    assert!(
        steps
            .windows(2)
            .all(|w| w[1].0 >= w[0].0 && w[1].1 >= w[0].1),
        "{steps:?}"
    );
    assert_eq!(steps.last().unwrap(), &(20.0, 75.0));
    assert_eq!(steps[1], (0.01, 0.0));
    assert_eq!(steps[2], (0.01, 25.0));

    let records = [
        record("localized", Some(0.1), Some(1.0)),
        record("failed", None, None),
    ];
    let curves = error_curves(&records);
    assert_eq!(curves.len(), 1);
    assert_eq!(
        (curves[0].errors_m.clone(), curves[0].queries),
        (vec![0.1], 2)
    );
}

fn repo_path(relative: &str) -> PathBuf {
    hfloc_testkit::manifest_dir!().join("../..").join(relative)
}

#[test]
fn scenes_are_found_in_a_parent_folder() {
    let root = repo_path("../shared/datasets");
    if !root.is_dir() {
        eprintln!("skipping: {} not found", root.display());
        return;
    }
    let scenes = find_scenes(std::slice::from_ref(&root)).unwrap();
    assert!(
        scenes.iter().any(|s| s.ends_with("strecha/fountain-P11")),
        "{scenes:?}"
    );
    assert!(
        scenes
            .iter()
            .any(|s| s.ends_with("middlebury/dinoSparseRing")),
        "{scenes:?}"
    );
    assert_eq!(
        find_scenes(&[root.join("strecha/fountain-P11")])
            .unwrap()
            .len(),
        1
    );
    let tmp = tempfile::tempdir().unwrap();
    let err = find_scenes(&[tmp.path().to_path_buf()])
        .unwrap_err()
        .to_string();
    assert!(err.contains("holds no scene"), "{err}");
}

#[test]
fn eval_on_fountain_writes_the_report_results_plot_and_match_figures() {
    let dataset = repo_path("../shared/datasets/strecha/fountain-P11");
    let model = repo_path("build/models/test/hfnet-test-fp32.onnx");
    if !dataset.is_dir() || !model.is_file() {
        eprintln!(
            "skipping: {} or {} not found",
            dataset.display(),
            model.display()
        );
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let baseline = tmp.path().join("baseline.csv");
    let mut rows = vec![
        record("localized", Some(0.02), Some(0.3)),
        record("failed", None, None),
    ];
    for r in &mut rows {
        r.method = "colmap-sift".into();
        r.scene = "fountain-P11".into();
    }
    std::fs::write(&baseline, render_csv(&rows)).unwrap();
    let out = tmp.path().join("report");
    let output = Command::new(env!("CARGO_BIN_EXE_hfmap"))
        .args(["eval", "--dataset"])
        .arg(&dataset)
        .arg("--model")
        .arg(&model)
        .args([
            "--max-keypoints",
            "400",
            "--threads",
            "2",
            "--conditions",
            "day,night,dark",
            "--baseline",
        ])
        .arg(&baseline)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );

    let queries = hfloc_map::read_name_list(dataset.join("queries.txt")).unwrap();
    let results = read_csv(&out.join("results.csv")).unwrap();
    assert_eq!(
        results.len(),
        3 * queries.len(),
        "one row per query and condition"
    );
    for (r, (condition, query)) in results.iter().zip(
        ["day", "night", "dark"]
            .iter()
            .flat_map(|c| queries.iter().map(move |q| (*c, q))),
    ) {
        assert_eq!(
            (r.method.as_str(), r.scene.as_str(), r.condition.as_str()),
            ("hfloc", "fountain-P11", condition)
        );
        assert_eq!(&r.query, query);
        assert!(
            ["localized", "coarse", "failed"].contains(&r.status.as_str()),
            "{}",
            r.status
        );
        assert!(r.timings.features_ms > 0.0 && r.timings.total_ms >= r.timings.features_ms);
        assert_eq!(r.position_error_m.is_some(), r.status != "failed");
    }

    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    for expected in [
        "Recall, building-scale thresholds",
        "object-scale",
        "| hfloc | day |",
        "| hfloc | night |",
        "| hfloc | dark |",
        "| colmap-sift | day |",
        "Timings",
        "fountain-P11",
        "night: intensities",
        "dark: intensities",
        "full well 6000 e⁻",
        "read noise of σ = 3 e⁻",
        "JPEG-encoded at quality 85",
    ] {
        assert!(
            report.contains(expected),
            "missing {expected:?} in:\n{report}"
        );
    }
    assert!(out.join("maps/fountain-P11.hfmap").is_file());
    let plot = image::open(out.join("cumulative_errors.png")).unwrap();
    assert!(plot.width() > 100 && plot.height() > 100);
    for query in &queries {
        let stem = Path::new(query).file_stem().unwrap().to_string_lossy();
        for suffix in ["", "_night", "_dark"] {
            let figure = out.join(format!("matches/fountain-P11_{stem}{suffix}.png"));
            let img = image::open(&figure).unwrap_or_else(|e| panic!("{}: {e}", figure.display()));
            assert_eq!(img.width(), 2 * 1024, "query beside reference");
        }
    }
}
