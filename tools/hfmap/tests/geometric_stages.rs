//! The geometric stages end to end on a synthetic scene, without a network: pair selection,
//! matching (both searches), Sampson verification, tracks and triangulation recover the known
//! points and reject injected outliers.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use hfloc_core::triangulate::fundamental_from_poses;
use hfmap::geometry::bearings;
use hfmap::pairs::{PairParams, select_pairs};
use hfmap::tracks::build_tracks;
use hfmap::triangulation::{TriangulatedPoint, TriangulationParams, triangulate_tracks};
use hfmap::verify::{MatchParams, PairMatches, PairMatching, match_pair};
use nalgebra::{Vector2, Vector3};

struct Outcome {
    matches: Vec<PairMatches>,
    points: Vec<TriangulatedPoint>,
}

const SEARCHES: [PairMatching; 2] = [PairMatching::Epipolar, PairMatching::Descriptors];

fn params(search: PairMatching) -> MatchParams {
    MatchParams {
        search,
        ..MatchParams::default()
    }
}

fn run(scene: &common::Scene, search: PairMatching) -> Outcome {
    let pairs = select_pairs(&scene.views, None, &PairParams::default());
    let all_bearings: Vec<Vec<Vector3<f64>>> = scene
        .views
        .iter()
        .zip(&scene.features.images)
        .map(|(v, f)| bearings(&v.camera, &f.keypoints))
        .collect();
    let matches: Vec<PairMatches> = pairs
        .iter()
        .map(|&p| {
            match_pair(
                p,
                &scene.views,
                &scene.features,
                &all_bearings,
                &params(search),
            )
            .unwrap()
        })
        .collect();
    let (tracks, _) = build_tracks(&scene.features.keypoint_counts(), &matches);
    let (points, _) = triangulate_tracks(
        &scene.views,
        &scene.features,
        &all_bearings,
        &tracks,
        &TriangulationParams::default(),
    );
    Outcome { matches, points }
}

/// The single ground-truth point every observation of `point` sees, or `None` if they disagree.
fn truth_of(scene: &common::Scene, point: &TriangulatedPoint) -> Option<usize> {
    let ids: Vec<Option<usize>> = point
        .observations
        .iter()
        .map(|&(i, k)| scene.truth[i as usize][k as usize])
        .collect();
    let first = ids[0]?;
    ids.iter().all(|id| *id == Some(first)).then_some(first)
}

#[test]
fn clean_synthetic_scene_is_recovered_to_a_micrometre() {
    for search in SEARCHES {
        clean_scene_is_recovered(search);
    }
}

fn clean_scene_is_recovered(search: PairMatching) {
    let scene = common::scene(6, 12.0, 300, 40, 7);
    let outcome = run(&scene, search);
    let seen_twice = (0..scene.points.len())
        .filter(|&p| {
            (0..scene.views.len())
                .filter(|&i| scene.keypoint_of(i, p).is_some())
                .count()
                >= 2
        })
        .count();
    assert!(
        outcome.points.len() as f64 >= 0.95 * seen_twice as f64,
        "{search:?}: {} of {seen_twice}",
        outcome.points.len()
    );
    let mut worst: f64 = 0.0;
    for point in &outcome.points {
        let id = truth_of(&scene, point).expect("a track mixes ground-truth points");
        worst = worst.max((point.xyz - scene.points[id]).norm());
    }
    assert!(worst < 1e-6, "{search:?}: worst 3D error {worst}");
    eprintln!(
        "{search:?}: {} points of {seen_twice} seen twice, worst error {worst:e}",
        outcome.points.len()
    );
    // Each ground-truth point appears at most once: tracks were merged across all pairs.
    let mut ids: Vec<usize> = outcome
        .points
        .iter()
        .filter_map(|p| truth_of(&scene, p))
        .collect();
    ids.sort_unstable();
    let before = ids.len();
    ids.dedup();
    assert_eq!(before, ids.len());
}

#[test]
fn swapped_descriptors_are_rejected_by_the_epipolar_check() {
    let mut scene = common::scene(6, 12.0, 300, 40, 11);
    // In image 2, exchange the descriptors of 30 pairs of true keypoints: each now matches the
    // other point's observations elsewhere, which lie off its epipolar lines.
    let dim = scene.features.dim;
    let true_kps: Vec<usize> = (0..scene.truth[2].len())
        .filter(|&k| scene.truth[2][k].is_some())
        .take(60)
        .collect();
    let mut swapped = Vec::new();
    for pair in true_kps.chunks_exact(2) {
        let (a, b) = (pair[0], pair[1]);
        let desc = &mut scene.features.images[2].descriptors;
        for c in 0..dim {
            desc.swap(a * dim + c, b * dim + c);
        }
        swapped.extend([a as u32, b as u32]);
    }
    // The swap does produce wrong putative matches: the descriptors alone cannot tell.
    let putative = hfloc_core::matching::mutual_nn_ratio(
        &scene.features.images[1].descriptors,
        &scene.features.images[2].descriptors,
        dim,
        MatchParams::default().ratio,
    )
    .unwrap();
    let wrong_putative = putative.iter().filter(|(_, j)| swapped.contains(j)).count();
    assert!(wrong_putative >= 20, "{wrong_putative}");
    for search in SEARCHES {
        swapped_descriptors_make_no_point(&scene, &swapped, search);
    }
}

fn swapped_descriptors_make_no_point(scene: &common::Scene, swapped: &[u32], search: PairMatching) {
    let outcome = run(scene, search);
    let wrong_verified: usize = outcome
        .matches
        .iter()
        .flat_map(|m| m.verified.iter().map(move |v| (m.pair, v)))
        .filter(|(pair, v)| {
            let ta = scene.truth[pair.a as usize][v.kp_a as usize];
            let tb = scene.truth[pair.b as usize][v.kp_b as usize];
            ta.is_none() || ta != tb
        })
        .count();
    let total_verified: usize = outcome.matches.iter().map(|m| m.verified.len()).sum();
    assert!(
        wrong_verified * 100 <= total_verified,
        "{search:?}: {wrong_verified} wrong of {total_verified} verified"
    );
    for point in &outcome.points {
        let id = truth_of(scene, point).expect("a wrong match survived into a point");
        assert!((point.xyz - scene.points[id]).norm() < 1e-6);
        assert!(
            !point
                .observations
                .iter()
                .any(|&(i, k)| i == 2 && swapped.contains(&k))
        );
    }
}

#[test]
fn an_outlier_on_the_epipolar_line_is_dropped_by_reprojection() {
    let mut scene = common::scene(6, 12.0, 300, 0, 5);
    // A point seen by every camera; its keypoint in image 3 slides 15 px along the epipolar
    // line of its image-1 observation, so the (1, 3) match passes the Sampson check.
    let point = (0..scene.points.len())
        .find(|&p| (0..6).all(|i| scene.keypoint_of(i, p).is_some()))
        .expect("a point seen by all cameras");
    // The pixel-space epipolar line needs a pinhole target view (cameras 2 and 5 are OPENCV).
    let target = 3;
    assert!(!scene.views[target].camera.has_distortion_terms());
    let (k1, kt) = (
        scene.keypoint_of(1, point).unwrap(),
        scene.keypoint_of(target, point).unwrap(),
    );
    let (v1, vt) = (scene.views[1], scene.views[target]);
    let f = fundamental_from_poses(&v1.camera, &v1.pose, &vt.camera, &vt.pose);
    let p1 = scene.pixel(1, k1);
    let line = f * Vector3::new(p1.x, p1.y, 1.0);
    let dir = Vector2::new(-line.y, line.x).normalize() * 15.0;
    scene.shift(target, kt, [dir.x as f32, dir.y as f32]);
    for search in SEARCHES {
        the_shifted_keypoint_is_dropped(&scene, point, (k1, target, kt), search);
    }
}

fn the_shifted_keypoint_is_dropped(
    scene: &common::Scene,
    point: usize,
    (k1, target, kt): (usize, usize, usize),
    search: PairMatching,
) {
    let outcome = run(scene, search);
    // The shifted keypoint passes the Sampson check against image 1...
    let m12 = outcome
        .matches
        .iter()
        .find(|m| (m.pair.a, m.pair.b) == (1, target as u32))
        .unwrap();
    assert!(
        m12.verified
            .iter()
            .any(|v| (v.kp_a, v.kp_b) == (k1 as u32, kt as u32)),
        "{search:?}"
    );
    // ...so only triangulation can drop it.
    let recovered = outcome
        .points
        .iter()
        .find(|p| {
            p.observations
                .iter()
                .any(|&(i, k)| i == 1 && k == k1 as u32)
        })
        .expect("the point is still triangulated from the other views");
    assert!(
        !recovered.observations.contains(&(target as u32, kt as u32)),
        "{search:?}: {:?}",
        recovered.observations
    );
    assert!(recovered.observations.len() >= 4);
    assert!((recovered.xyz - scene.points[point]).norm() < 1e-6);
}

#[test]
fn a_repeated_descriptor_off_the_epipolar_line_hides_no_match_from_the_epipolar_search() {
    let mut scene = common::scene(6, 12.0, 300, 40, 13);
    let (a, b) = (1usize, 2usize);
    let dim = scene.features.dim;
    // Bearings depend on keypoint positions only, which this test leaves as they are.
    let all_bearings: Vec<_> = scene
        .views
        .iter()
        .zip(&scene.features.images)
        .map(|(v, f)| bearings(&v.camera, &f.keypoints))
        .collect();
    let (va, vb) = (scene.views[a], scene.views[b]);
    let essential = hfloc_core::triangulate::essential_from_poses(&va.pose, &vb.pose);
    let sampson_px = |ka: usize, kb: usize| {
        hfloc_core::triangulate::sampson_distance_normalized(
            &essential,
            &all_bearings[a][ka],
            &all_bearings[b][kb],
        ) * va.focal()
    };
    // Copy the descriptors of 20 points seen by both images onto distractors of image b that
    // lie far from the points' epipolar lines: a repeated pattern elsewhere in the image.
    let mut distractors: Vec<usize> = (0..scene.truth[b].len())
        .filter(|&k| scene.truth[b][k].is_none())
        .collect();
    let mut repeated = Vec::new();
    for p in 0..scene.points.len() {
        if repeated.len() == 20 {
            break;
        }
        let (Some(ka), Some(kb)) = (scene.keypoint_of(a, p), scene.keypoint_of(b, p)) else {
            continue;
        };
        let Some(slot) = distractors.iter().position(|&d| sampson_px(ka, d) > 50.0) else {
            continue;
        };
        let d = distractors.swap_remove(slot);
        let desc = &mut scene.features.images[b].descriptors;
        let copy: Vec<f32> = desc[kb * dim..(kb + 1) * dim].to_vec();
        desc[d * dim..(d + 1) * dim].copy_from_slice(&copy);
        repeated.push((ka as u32, kb as u32));
    }
    assert_eq!(repeated.len(), 20);
    // Searched over every keypoint, each repeated point has two equally near candidates and
    // fails the ratio test.
    let putative = hfloc_core::matching::mutual_nn_ratio(
        &scene.features.images[a].descriptors,
        &scene.features.images[b].descriptors,
        dim,
        MatchParams::default().ratio,
    )
    .unwrap();
    assert!(repeated.iter().all(|m| !putative.contains(m)));
    // Along the epipolar line only the true keypoint is a candidate.
    let pair = hfmap::pairs::ImagePair {
        a: a as u32,
        b: b as u32,
        by_pose: true,
        by_retrieval: false,
    };
    let found = match_pair(
        pair,
        &scene.views,
        &scene.features,
        &all_bearings,
        &params(PairMatching::Epipolar),
    )
    .unwrap();
    for m in &repeated {
        assert!(
            found.verified.iter().any(|v| (v.kp_a, v.kp_b) == *m),
            "{m:?} not found"
        );
    }
}

#[test]
fn epipolar_matches_are_mutual_and_within_the_sampson_bound() {
    let scene = common::scene(6, 12.0, 300, 200, 17);
    let outcome = run(&scene, PairMatching::Epipolar);
    let max = MatchParams::default().max_sampson_px;
    for m in &outcome.matches {
        let mut a: Vec<u32> = m.verified.iter().map(|v| v.kp_a).collect();
        let mut b: Vec<u32> = m.verified.iter().map(|v| v.kp_b).collect();
        a.sort_unstable();
        b.sort_unstable();
        let (na, nb) = (a.len(), b.len());
        a.dedup();
        b.dedup();
        assert_eq!((a.len(), b.len()), (na, nb), "a keypoint matched twice");
        assert!(m.verified.iter().all(|v| v.sampson_px <= max));
        // 200 random distractors per image: none is close enough in descriptor space.
        for v in &m.verified {
            let ta = scene.truth[m.pair.a as usize][v.kp_a as usize];
            assert!(ta.is_some() && ta == scene.truth[m.pair.b as usize][v.kp_b as usize]);
        }
    }
}
