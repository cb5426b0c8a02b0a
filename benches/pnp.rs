//! Pose estimation: Lambda Twist P3P alone (one minimal problem per call, cycling through
//! 1,024 different ones), P3P-RANSAC with local optimisation and the final refinement on
//! 1,000 correspondences at 30% and 70% outliers (paper settings: 12 px, 12 inliers; also
//! without the SPRT at 70%), and Levenberg-Marquardt refinement alone on 1,000 inliers
//! from a pose 1° / 10 cm off.

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use hfloc_benches as support;
use hfloc_core::p3p::lambda_twist;
use hfloc_core::pose::Pose;
use hfloc_core::ransac::{PnpRansac, PnpRansacConfig};
use hfloc_core::refine::{RefineConfig, refine_pose};
use nalgebra::{UnitQuaternion, Vector3};

const CORRESPONDENCES: usize = 1_000;

/// Three bearings and their three world points.
type MinimalProblem = ([Vector3<f64>; 3], [Vector3<f64>; 3]);

fn to_vector(p: &[f32; 3]) -> Vector3<f64> {
    Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
}

fn p3p(c: &mut Criterion) {
    let scene = match support::pnp_scene(3 * 1024, 0.0, 41) {
        Ok(s) => s,
        Err(e) => return support::skip("pnp/p3p", e),
    };
    let problems: Vec<MinimalProblem> = (0..1024)
        .map(|k| {
            let idx = [3 * k, 3 * k + 1, 3 * k + 2];
            let bearing = |i: usize| {
                let [x, y] = scene.keypoints[i];
                scene
                    .camera
                    .pixel_to_bearing(&nalgebra::Point2::new(f64::from(x), f64::from(y)))
            };
            (idx.map(bearing), idx.map(|i| to_vector(&scene.points[i])))
        })
        .collect();
    let mut out = heapless::Vec::new();
    let mut next = 0usize;
    let mut group = c.benchmark_group("pnp");
    group.bench_function("lambda_twist", |b| {
        b.iter(|| {
            next = (next + 1) % problems.len();
            let (bearings, points) = &problems[next];
            lambda_twist(bearings, points, &mut out);
            out.len()
        });
    });
    group.finish();
}

fn ransac(c: &mut Criterion) {
    let mut group = c.benchmark_group("pnp");
    let variants = [
        ("ransac", 0.3, true),
        ("ransac", 0.7, true),
        ("ransac_no_sprt", 0.7, false),
    ];
    for (name, outliers, sprt) in variants {
        let scene = match support::pnp_scene(CORRESPONDENCES, outliers, 42) {
            Ok(s) => s,
            Err(e) => return support::skip("pnp/ransac", e),
        };
        let config = PnpRansacConfig {
            early_rejection: sprt,
            ..PnpRansacConfig::default()
        };
        let mut solver = match PnpRansac::new(CORRESPONDENCES, config) {
            Ok(s) => s,
            Err(e) => return support::skip("pnp/ransac", e),
        };
        match solver.estimate(&scene.camera, &scene.keypoints, &scene.points) {
            Ok(estimate) if support::measuring() => eprintln!(
                "pnp/{name}/{:.0}%: {} inliers of {}, {} iterations, {:.3} m / {:.3}° from the truth",
                outliers * 100.0,
                estimate.num_inliers,
                estimate.num_correspondences,
                estimate.iterations,
                estimate.pose.position_error(&scene.truth),
                estimate.pose.rotation_error_deg(&scene.truth),
            ),
            Ok(_) => {}
            Err(e) => {
                support::skip(&format!("pnp/{name}"), e);
                continue;
            }
        }
        let id = BenchmarkId::new(
            format!("{name}_{CORRESPONDENCES}"),
            format!("{:.0}pct_outliers", outliers * 100.0),
        );
        group.bench_function(id, |b| {
            b.iter(|| solver.estimate(&scene.camera, &scene.keypoints, &scene.points))
        });
    }
    group.finish();
}

fn refine(c: &mut Criterion) {
    let scene = match support::pnp_scene(CORRESPONDENCES, 0.0, 43) {
        Ok(s) => s,
        Err(e) => return support::skip("pnp/refine", e),
    };
    let nudge = Pose::new(
        UnitQuaternion::from_euler_angles(0.0, 1f64.to_radians(), 0.0),
        Vector3::new(0.1, 0.0, 0.0),
    );
    let initial = nudge * scene.truth;
    let config = RefineConfig::default();
    let mut group = c.benchmark_group("pnp");
    group.bench_function(format!("refine_{CORRESPONDENCES}_inliers"), |b| {
        b.iter(|| {
            refine_pose(
                &scene.camera,
                &initial,
                &scene.keypoints,
                &scene.points,
                &scene.inlier,
                &config,
            )
        });
    });
    group.finish();
}

criterion_group! {
    name = benches;
    config = support::criterion();
    targets = p3p, ransac, refine
}
criterion_main!(benches);
