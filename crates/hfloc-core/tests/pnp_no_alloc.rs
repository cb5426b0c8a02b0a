//! Proves the per-frame geometry path does not allocate: a counting global allocator
//! records allocations made by the current thread while `PnpRansac::estimate`,
//! `refine_pose`, `lambda_twist` and camera unprojection run.
#![allow(clippy::unwrap_used)]

use hfloc_core::camera::Camera;
use hfloc_core::p3p::lambda_twist;
use hfloc_core::pose::Pose;
use hfloc_core::ransac::{PnpRansac, PnpRansacConfig};
use hfloc_core::refine::{RefineConfig, refine_pose};
use hfloc_core::rng::Rng;
use hfloc_testkit::{CountingAllocator, allocations_during};
use nalgebra::{Point2, Point3, UnitQuaternion, Vector3};

// Counts per thread, so the test harness's other threads cannot interfere.
#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

struct Scene {
    camera: Camera,
    keypoints: Vec<[f32; 2]>,
    points: Vec<[f32; 3]>,
}

fn scene(count: usize, outlier_ratio: f64) -> Scene {
    let camera = Camera::from_colmap(
        "OPENCV",
        1024,
        683,
        &[800.0, 805.0, 512.0, 341.5, -0.1, 0.02, 0.001, -0.001],
    )
    .unwrap();
    let truth = Pose::from_rotation_and_center(
        UnitQuaternion::from_euler_angles(0.1, 0.5, -0.3),
        &Point3::new(2.0, 0.0, -7.0),
    );
    let inverse = truth.inverse();
    let mut rng = Rng::new(4);
    let mut keypoints = Vec::with_capacity(count);
    let mut points = Vec::with_capacity(count);
    while keypoints.len() < count {
        let p_cam = Vector3::new(rng.uniform(-0.6, 0.6), rng.uniform(-0.4, 0.4), 1.0)
            * rng.uniform(3.0, 15.0);
        let world = inverse.transform_vector(&p_cam);
        let px = if rng.next_f64() < outlier_ratio {
            Point2::new(rng.uniform(0.0, 1024.0), rng.uniform(0.0, 683.0))
        } else {
            let px = camera.project(&p_cam).unwrap();
            Point2::new(px.x + rng.uniform(-0.5, 0.5), px.y + rng.uniform(-0.5, 0.5))
        };
        keypoints.push([px.x as f32, px.y as f32]);
        points.push([world.x as f32, world.y as f32, world.z as f32]);
    }
    Scene {
        camera,
        keypoints,
        points,
    }
}

#[test]
fn geometry_hot_path_does_not_allocate() {
    // The counter itself must see allocations, or the zero checks below prove nothing.
    let (control, v) = allocations_during(|| std::hint::black_box(Vec::<u8>::with_capacity(16)));
    assert_eq!(control, 1);
    drop(v);

    let s = scene(500, 0.7);
    let mut ransac = PnpRansac::new(400, PnpRansacConfig::default()).unwrap();

    // Includes truncation (500 inputs > capacity 400), local optimisation and refinement.
    let (count, estimate) =
        allocations_during(|| ransac.estimate(&s.camera, &s.keypoints, &s.points));
    let estimate = estimate.unwrap();
    assert!(estimate.truncated && estimate.refinement.is_some());
    assert_eq!(count, 0, "PnpRansac::estimate allocated {count} times");

    let mask = ransac.inliers().to_vec();
    assert_eq!(mask.len(), 400);

    // Failure paths must not allocate either (errors carry no heap data).
    let (count, result) =
        allocations_during(|| ransac.estimate(&s.camera, &s.keypoints[..5], &s.points[..5]));
    assert!(result.is_err());
    assert_eq!(count, 0, "failing estimate allocated {count} times");

    let (count, report) = allocations_during(|| {
        refine_pose(
            &s.camera,
            &estimate.pose,
            &s.keypoints[..400],
            &s.points[..400],
            &mask,
            &RefineConfig::default(),
        )
    });
    assert!(report.is_ok());
    assert_eq!(count, 0, "refine_pose allocated {count} times");

    let bearings = [
        s.camera.pixel_to_bearing(&Point2::new(100.0, 200.0)),
        s.camera.pixel_to_bearing(&Point2::new(900.0, 150.0)),
        s.camera.pixel_to_bearing(&Point2::new(500.0, 600.0)),
    ];
    let world = [
        Vector3::new(-1.0, 0.0, 5.0),
        Vector3::new(1.0, -0.5, 6.0),
        Vector3::new(0.0, 1.0, 4.0),
    ];
    let mut out = heapless::Vec::new();
    let (count, ()) = allocations_during(|| lambda_twist(&bearings, &world, &mut out));
    assert_eq!(count, 0, "lambda_twist allocated {count} times");
}
