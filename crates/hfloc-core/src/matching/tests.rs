//! Behaviour of the public matcher: the landmark-aware rule, encodings, row blocks, ties,
//! bad input and allocation. The kernels' own battery is in `kernel`.
#![allow(clippy::unwrap_used)]

use super::search::{NearestTwo, Segment};
use super::test_support::{TestRng, allocations_during, normalise, random_unit_rows};
use super::*;

fn to_f16(values: &[f32]) -> Vec<f16> {
    values.iter().map(|&v| f16::from_f32(v)).collect()
}

fn to_i8(values: &[f32]) -> (Vec<i8>, f32) {
    let max_abs = values.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let scale = max_abs / 127.0;
    (
        values.iter().map(|v| (v / scale).round() as i8).collect(),
        scale,
    )
}

/// The same rows as the three databases the matcher takes: f32, f16 and i8.
fn encodings<'a>(
    db: &'a [f32],
    f16: &'a [f16],
    i8: &'a [i8],
    scale: f32,
) -> [DbDescriptors<'a>; 3] {
    [
        DbDescriptors::F32(db),
        DbDescriptors::F16(f16),
        DbDescriptors::I8 { data: i8, scale },
    ]
}

/// Straightforward f64 reference: every query's dot with every row, fully sorted.
fn reference_scores(query: &[f32], db: &[f32], dim: usize) -> Vec<Vec<(f64, u32)>> {
    query
        .chunks_exact(dim)
        .map(|q| {
            let mut scores: Vec<(f64, u32)> = db
                .chunks_exact(dim)
                .zip(0u32..)
                .map(|(row, index)| {
                    (
                        q.iter()
                            .zip(row)
                            .map(|(&a, &b)| f64::from(a) * f64::from(b))
                            .sum(),
                        index,
                    )
                })
                .collect();
            scores.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
            scores
        })
        .collect()
}

fn run(
    matcher: &mut LandmarkMatcher,
    query: &[f32],
    db: DbDescriptors<'_>,
    points: &[u32],
    ratio: f32,
) -> (Vec<Match>, MatchStats) {
    let mut out = MatchBuffer::with_capacity(query.len() / matcher.dim());
    let stats = matcher
        .match_landmark_aware(query, db, points, ratio, &mut out)
        .unwrap();
    (out.as_slice().to_vec(), stats)
}

#[test]
fn search_finds_the_same_two_neighbours_as_a_naive_reference() {
    let mut rng = TestRng::new(7);
    // Odd sizes on purpose: partial query groups, partial row blocks, a dimension that is
    // not a multiple of 16, tiles that do not divide the database, and a database split
    // into segments (one empty) that tiles straddle.
    for &(queries, rows, dim, tile) in &[
        (37, 203, 37, 48),
        (64, 1000, 128, 256),
        (5, 17, 16, 1),
        (1, 2, 3, 500),
    ] {
        let query = random_unit_rows(&mut rng, queries, dim);
        let db = random_unit_rows(&mut rng, rows, dim);
        let reference = reference_scores(&query, &db, dim);
        let split = rows / 3;
        let whole = [Segment {
            descriptors: DbDescriptors::F32(&db),
            rows,
        }];
        let parts = [
            Segment {
                descriptors: DbDescriptors::F32(&db[..split * dim]),
                rows: split,
            },
            Segment {
                descriptors: DbDescriptors::F32(&[]),
                rows: 0,
            },
            Segment {
                descriptors: DbDescriptors::F32(&db[split * dim..]),
                rows: rows - split,
            },
        ];
        for segments in [&whole[..], &parts[..]] {
            let mut engine = NearestTwo::new(queries, dim, tile).unwrap();
            engine.search(&query, queries, segments);
            for (q, expected) in reference.iter().enumerate() {
                let found = engine.neighbours(q);
                let separated = expected[0].0 - expected[1].0 > 1e-4
                    && (expected.len() < 3 || expected[1].0 - expected[2].0 > 1e-4);
                if separated {
                    assert_eq!(
                        (found.best_row, found.second_row),
                        (expected[0].1, expected[1].1)
                    );
                }
                assert!((f64::from(found.best) - expected[0].0).abs() < 1e-4);
                assert!((f64::from(found.second) - expected[1].0).abs() < 1e-4);
            }
        }
    }
}

#[test]
fn integer_search_is_exact_for_dimensions_that_do_not_fill_the_packing_units() {
    let mut rng = TestRng::new(8);
    // Not multiples of 2 (x86 pairs), 4 (sdot quads) or 16 (the padding).
    for &(queries, rows, dim) in &[(3, 40, 3), (33, 70, 37), (5, 19, 130)] {
        let query = random_unit_rows(&mut rng, queries, dim);
        let (db, scale) = to_i8(&random_unit_rows(&mut rng, rows, dim));
        let mut engine = NearestTwo::new(queries, dim, 16).unwrap();
        let segment = Segment {
            descriptors: DbDescriptors::I8 { data: &db, scale },
            rows,
        };
        engine.search(&query, queries, &[segment]);
        for (q, values) in query.chunks_exact(dim).enumerate() {
            // The engine's quantisation, then exact integer dot products.
            let level = values.iter().fold(0.0f32, |m, v| m.max(v.abs())) / 127.0;
            let levels: Vec<i32> = values.iter().map(|v| (v / level).round() as i32).collect();
            let mut scores: Vec<(i32, u32)> = db
                .chunks_exact(dim)
                .zip(0u32..)
                .map(|(row, r)| {
                    (
                        row.iter()
                            .zip(&levels)
                            .map(|(&d, &l)| i32::from(d) * l)
                            .sum(),
                        r,
                    )
                })
                .collect();
            scores.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
            let found = engine.neighbours(q);
            assert_eq!(
                (found.best_row, found.second_row),
                (scores[0].1, scores[1].1)
            );
            assert_eq!(found.best, scores[0].0 as f32 * (level * scale));
        }
    }
}

#[test]
fn landmark_aware_matches_agree_with_a_naive_reference_on_random_data() {
    let mut rng = TestRng::new(11);
    let (queries, rows, dim) = (300, 700, 64);
    let db = random_unit_rows(&mut rng, rows, dim);
    // Every point seen by about three rows, so both branches of the rule are exercised.
    let points: Vec<u32> = (0..rows).map(|_| rng.below(230)).collect();
    // Queries near database rows, with enough noise that many fail the ratio test.
    let mut query = Vec::with_capacity(queries * dim);
    for _ in 0..queries {
        let base = rng.below(rows as u32) as usize;
        let noise = 0.05 + 0.25 * rng.uniform();
        let mut q: Vec<f32> = db[base * dim..(base + 1) * dim]
            .iter()
            .map(|&v| v + noise * rng.normal())
            .collect();
        normalise(&mut q);
        query.extend_from_slice(&q);
    }
    let ratio = 0.9;
    let mut matcher = LandmarkMatcher::new(queries, dim, 64).unwrap();
    let (matches, stats) = run(
        &mut matcher,
        &query,
        DbDescriptors::F32(&db),
        &points,
        ratio,
    );
    assert_eq!(
        stats.queries,
        stats.matched + stats.rejected_by_ratio + stats.truncated
    );

    let reference = reference_scores(&query, &db, dim);
    let mut checked = 0;
    let mut accepted_via_same_point = 0;
    for (q, scores) in reference.iter().enumerate() {
        let (s1, r1) = scores[0];
        let (s2, r2) = scores[1];
        let d1 = (2.0 - 2.0 * s1).max(0.0).sqrt();
        let d2 = (2.0 - 2.0 * s2).max(0.0).sqrt();
        let clear =
            s1 - s2 > 1e-4 && s2 - scores[2].0 > 1e-4 && (d1 - f64::from(ratio) * d2).abs() > 1e-4;
        if !clear {
            continue;
        }
        checked += 1;
        let same_point = points[r1 as usize] == points[r2 as usize];
        accepted_via_same_point += usize::from(same_point && d1 >= f64::from(ratio) * d2);
        let expected = same_point || d1 < f64::from(ratio) * d2;
        let got = matches.iter().find(|m| m.query as usize == q);
        assert_eq!(got.is_some(), expected, "query {q}");
        if let Some(m) = got {
            assert_eq!((m.db_row, m.point), (r1, points[r1 as usize]));
            assert!((f64::from(m.distance) - d1).abs() < 1e-3);
        }
    }
    assert!(checked > queries * 9 / 10, "only {checked} clear queries");
    assert!(stats.matched > 0 && stats.rejected_by_ratio > 0);
    assert!(
        accepted_via_same_point > 0,
        "the same-point branch was never needed"
    );
}

/// Database of point pairs and queries whose fate is clear-cut, so quantisation cannot
/// change any decision.
fn clear_margin_scene() -> ClearMarginScene {
    let mut rng = TestRng::new(3);
    let (rows, dim) = (320, 128);
    let db = random_unit_rows(&mut rng, rows, dim);
    // Rows 2k and 2k+1 observe point 1000 + k for even k; for odd k they observe
    // different points.
    let points: Vec<u32> = (0..rows as u32)
        .map(|r| {
            if (r / 2) % 2 == 0 {
                1000 + r / 2
            } else {
                5000 + r
            }
        })
        .collect();
    let mut query = Vec::new();
    let mut expected = Vec::new();
    let row = |r: usize| &db[r * dim..(r + 1) * dim];
    for pair in 0..rows / 2 {
        let (a, b) = (2 * pair, 2 * pair + 1);
        // 1. Close to a single row: accepted, whatever the points.
        let mut near: Vec<f32> = row(a).iter().map(|&v| v + 0.02 * rng.normal()).collect();
        normalise(&mut near);
        query.extend_from_slice(&near);
        expected.push(Some((a as u32, points[a])));
        // 2. Between two rows (barely closer to a): the ratio test fails, so it is accepted only
        //    when both rows observe the same point.
        let mut between: Vec<f32> = row(a)
            .iter()
            .zip(row(b))
            .map(|(&x, &y)| 0.51 * x + 0.49 * y)
            .collect();
        normalise(&mut between);
        query.extend_from_slice(&between);
        expected.push((points[a] == points[b]).then_some((a as u32, points[a])));
    }
    ClearMarginScene {
        db,
        points,
        query,
        expected,
    }
}

struct ClearMarginScene {
    db: Vec<f32>,
    points: Vec<u32>,
    query: Vec<f32>,
    /// Per query: the expected `(db_row, point)`, or `None` for a rejection.
    expected: Vec<Option<(u32, u32)>>,
}

#[test]
fn f32_f16_and_i8_databases_give_the_same_matches_when_margins_are_clear() {
    let ClearMarginScene {
        db,
        points,
        query,
        expected,
    } = clear_margin_scene();
    let dim = 128;
    let db_f16 = to_f16(&db);
    let (db_i8, scale) = to_i8(&db);
    let mut matcher = LandmarkMatcher::new(expected.len(), dim, 100).unwrap();
    let encodings = encodings(&db, &db_f16, &db_i8, scale);
    let mut results = Vec::new();
    for db in encodings {
        let (matches, stats) = run(&mut matcher, &query, db, &points, 0.9);
        let got: Vec<Option<(u32, u32)>> = (0..expected.len() as u32)
            .map(|q| {
                matches
                    .iter()
                    .find(|m| m.query == q)
                    .map(|m| (m.db_row, m.point))
            })
            .collect();
        assert_eq!(got, expected, "{} database", db.encoding());
        assert_eq!(stats.truncated, 0);
        results.push(matches);
    }
    for other in &results[1..] {
        for (x, y) in results[0].iter().zip(other) {
            assert!((x.distance - y.distance).abs() < 0.02, "{x:?} vs {y:?}");
        }
    }
}

#[test]
fn same_point_neighbours_skip_the_ratio_test_and_different_points_do_not() {
    let dim = 4;
    let db = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    let mut query = [0.6, 0.55, 0.0, 0.0];
    normalise(&mut query);
    let mut matcher = LandmarkMatcher::new(1, dim, 16).unwrap();
    // Rows 0 and 1 nearly equidistant: same point → accepted, different → rejected.
    let (matches, _) = run(
        &mut matcher,
        &query,
        DbDescriptors::F32(&db),
        &[7, 7, 8],
        0.9,
    );
    assert_eq!(matches.len(), 1);
    assert_eq!((matches[0].db_row, matches[0].point), (0, 7));
    let (matches, stats) = run(
        &mut matcher,
        &query,
        DbDescriptors::F32(&db),
        &[7, 9, 8],
        0.9,
    );
    assert!(matches.is_empty());
    assert_eq!(stats.rejected_by_ratio, 1);
}

#[test]
fn ratio_test_compares_distances_not_squared_distances() {
    // d1/d2 = 0.87, so d1²/d2² ≈ 0.757: a threshold of 0.85 rejects it on distances but
    // would accept it on squared distances.
    let dim = 2;
    let target_ratio: f32 = 0.87;
    // Query at angle 0; rows at angles giving chord distances d = 2 sin(θ/2).
    let d2: f32 = 1.0;
    let d1 = target_ratio * d2;
    let angle = |d: f32| 2.0 * (d / 2.0).asin();
    let (a1, a2) = (angle(d1), -angle(d2));
    let db = [a1.cos(), a1.sin(), a2.cos(), a2.sin()];
    let query = [1.0, 0.0];
    let mut matcher = LandmarkMatcher::new(1, dim, 16).unwrap();
    let (matches, _) = run(&mut matcher, &query, DbDescriptors::F32(&db), &[1, 2], 0.9);
    assert_eq!(matches.len(), 1, "0.87 < 0.9 on distances");
    assert!((matches[0].distance - d1).abs() < 1e-5);
    let (matches, _) = run(&mut matcher, &query, DbDescriptors::F32(&db), &[1, 2], 0.85);
    assert!(
        matches.is_empty(),
        "0.87 > 0.85 on distances, though 0.757 < 0.85 squared"
    );
}

#[test]
fn full_sink_truncates_the_highest_query_indices_and_counts_them() {
    let ClearMarginScene {
        db,
        points,
        query,
        expected,
    } = clear_margin_scene();
    let accepted = expected.iter().filter(|e| e.is_some()).count();
    let mut matcher = LandmarkMatcher::new(expected.len(), 128, 256).unwrap();
    let mut out: heapless::Vec<Match, 10> = heapless::Vec::new();
    let stats = matcher
        .match_landmark_aware(&query, DbDescriptors::F32(&db), &points, 0.9, &mut out)
        .unwrap();
    assert_eq!(stats.matched, 10);
    assert_eq!(stats.truncated, accepted - 10);
    let first_ten: Vec<u32> = expected
        .iter()
        .zip(0u32..)
        .filter(|(e, _)| e.is_some())
        .map(|(_, q)| q)
        .take(10)
        .collect();
    assert_eq!(out.iter().map(|m| m.query).collect::<Vec<_>>(), first_ten);
}

#[test]
fn databases_with_fewer_than_two_rows_reject_every_query() {
    let mut matcher = LandmarkMatcher::new(2, 2, 16).unwrap();
    let query = [1.0, 0.0, 0.0, 1.0];
    for db in [&[][..], &[1.0, 0.0][..]] {
        let points = vec![0; db.len() / 2];
        let (matches, stats) = run(&mut matcher, &query, DbDescriptors::F32(db), &points, 0.9);
        assert!(matches.is_empty());
        assert_eq!(
            stats,
            MatchStats {
                queries: 2,
                matched: 0,
                rejected_by_ratio: 2,
                truncated: 0
            }
        );
    }
}

#[test]
fn bad_inputs_are_reported_not_panicked_on() {
    let mut matcher = LandmarkMatcher::new(2, 4, 16).unwrap();
    let mut out = MatchBuffer::with_capacity(4);
    let db = [0.0f32; 8];
    let q = [0.0f32; 4];
    let mut call = |query: &[f32], db: DbDescriptors<'_>, points: &[u32], ratio: f32| {
        matcher
            .match_landmark_aware(query, db, points, ratio, &mut out)
            .unwrap_err()
    };
    assert!(matches!(
        call(&[0.0; 5], DbDescriptors::F32(&db), &[0, 1], 0.9),
        MatchError::RaggedDescriptors { .. }
    ));
    assert!(matches!(
        call(&[0.0; 12], DbDescriptors::F32(&db), &[0, 1], 0.9),
        MatchError::TooManyQueries { .. }
    ));
    assert!(matches!(
        call(&q, DbDescriptors::F32(&db[..7]), &[0, 1], 0.9),
        MatchError::RaggedDescriptors { .. }
    ));
    assert!(matches!(
        call(&q, DbDescriptors::F32(&db), &[0], 0.9),
        MatchError::PointCountMismatch { .. }
    ));
    assert!(matches!(
        call(&q, DbDescriptors::F32(&db), &[0, 1], 0.0),
        MatchError::InvalidRatio(_)
    ));
    assert!(matches!(
        call(&q, DbDescriptors::F32(&db), &[0, 1], f32::NAN),
        MatchError::InvalidRatio(_)
    ));
    let i8_db = [0i8; 8];
    assert!(matches!(
        call(
            &q,
            DbDescriptors::I8 {
                data: &i8_db,
                scale: -1.0
            },
            &[0, 1],
            0.9
        ),
        MatchError::InvalidScale(_)
    ));
    assert_eq!(
        LandmarkMatcher::new(2, 0, 16).unwrap_err(),
        MatchError::ZeroDimension
    );
    assert_eq!(
        LandmarkMatcher::new(2, 4, 0).unwrap_err(),
        MatchError::ZeroTile
    );
}

#[test]
fn matcher_is_reusable_across_calls_of_different_sizes() {
    let mut rng = TestRng::new(5);
    let dim = 32;
    let db = random_unit_rows(&mut rng, 90, dim);
    let points: Vec<u32> = (0..90).collect();
    let big = random_unit_rows(&mut rng, 40, dim);
    let mut matcher = LandmarkMatcher::new(40, dim, 32).unwrap();
    let (alone, _) = run(
        &mut matcher,
        &big[..3 * dim],
        DbDescriptors::F32(&db),
        &points,
        1.0,
    );
    run(&mut matcher, &big, DbDescriptors::F32(&db), &points, 1.0);
    let (again, _) = run(
        &mut matcher,
        &big[..3 * dim],
        DbDescriptors::F32(&db),
        &points,
        1.0,
    );
    assert_eq!(alone, again);
}

#[test]
fn ties_go_to_the_lowest_row_in_every_encoding() {
    let dim = 16;
    let mut row = [0.0f32; 16];
    row[0] = 1.0;
    let db: Vec<f32> = row.iter().cycle().take(dim * 40).copied().collect();
    let points: Vec<u32> = vec![3; 40];
    let db_f16 = to_f16(&db);
    let (db_i8, scale) = to_i8(&db);
    let mut matcher = LandmarkMatcher::new(1, dim, 16).unwrap();
    for db in encodings(&db, &db_f16, &db_i8, scale) {
        let (matches, _) = run(&mut matcher, &row, db, &points, 0.9);
        assert_eq!(matches.len(), 1);
        assert_eq!(matches[0].db_row, 0, "{}", db.encoding());
    }
}

/// The clear-margin scene's database as three blocks with their own, unordered row
/// numbers, as a place's reference images arrive (retrieval order, not map order).
fn split_blocks<'a>(db: DbDescriptors<'a>, points: &'a [u32], dim: usize) -> RowBlocks<'a> {
    let cut = |values: DbDescriptors<'a>, rows: std::ops::Range<usize>| match values {
        DbDescriptors::F32(v) => DbDescriptors::F32(&v[rows.start * dim..rows.end * dim]),
        DbDescriptors::F16(v) => DbDescriptors::F16(&v[rows.start * dim..rows.end * dim]),
        DbDescriptors::I8 { data, scale } => DbDescriptors::I8 {
            data: &data[rows.start * dim..rows.end * dim],
            scale,
        },
    };
    let mut blocks = RowBlocks::new();
    for (rows, first_row) in [(0..101, 5000), (101..101, 7), (101..320, 40)] {
        blocks
            .push(RowBlock {
                first_row,
                points: &points[rows.clone()],
                descriptors: cut(db, rows),
            })
            .unwrap();
    }
    blocks
}

#[test]
fn row_blocks_match_like_their_rows_gathered_and_report_their_own_row_numbers() {
    let ClearMarginScene {
        db, points, query, ..
    } = clear_margin_scene();
    let dim = 128;
    let db_f16 = to_f16(&db);
    let (db_i8, scale) = to_i8(&db);
    let mut matcher = LandmarkMatcher::new(query.len() / dim, dim, 64).unwrap();
    for db in encodings(&db, &db_f16, &db_i8, scale) {
        let (gathered, gathered_stats) = run(&mut matcher, &query, db, &points, 0.9);
        let blocks = split_blocks(db, &points, dim);
        let mut out = MatchBuffer::with_capacity(query.len() / dim);
        let stats = matcher
            .match_row_blocks(&query, &blocks, 0.9, &mut out)
            .unwrap();
        assert_eq!(stats, gathered_stats, "{}", db.encoding());
        let renumbered: Vec<Match> = gathered
            .iter()
            .map(|m| Match {
                db_row: if m.db_row < 101 {
                    5000 + m.db_row
                } else {
                    40 + m.db_row - 101
                },
                ..*m
            })
            .collect();
        assert_eq!(out.as_slice(), &renumbered[..], "{}", db.encoding());
    }
}

#[test]
fn ties_across_row_blocks_go_to_the_block_searched_first() {
    let dim = 4;
    let row = [0.0, 1.0, 0.0, 0.0];
    let mut matcher = LandmarkMatcher::new(1, dim, 16).unwrap();
    let mut blocks = RowBlocks::new();
    for first_row in [900, 3] {
        blocks
            .push(RowBlock {
                first_row,
                points: &[11],
                descriptors: DbDescriptors::F32(&row),
            })
            .unwrap();
    }
    let mut out = MatchBuffer::with_capacity(1);
    matcher
        .match_row_blocks(&row, &blocks, 0.9, &mut out)
        .unwrap();
    assert_eq!(out.as_slice()[0].db_row, 900);
}

#[test]
fn row_blocks_that_cannot_be_searched_together_are_reported() {
    let dim = 2;
    let f32_rows = [1.0, 0.0];
    let f16_rows = [f16::ONE, f16::ZERO];
    let i8_rows = [127i8, 0];
    let mut matcher = LandmarkMatcher::new(1, dim, 16).unwrap();
    let mut out = MatchBuffer::with_capacity(1);
    let mut call = |pair: [(u32, DbDescriptors<'_>); 2]| {
        let blocks: RowBlocks<'_> = pair
            .into_iter()
            .map(|(first_row, descriptors)| RowBlock {
                first_row,
                points: &[0],
                descriptors,
            })
            .collect();
        matcher
            .match_row_blocks(&[1.0, 0.0], &blocks, 0.9, &mut out)
            .unwrap_err()
    };
    let i8_with = |scale| DbDescriptors::I8 {
        data: &i8_rows,
        scale,
    };
    assert!(matches!(
        call([
            (0, DbDescriptors::F32(&f32_rows)),
            (1, DbDescriptors::F16(&f16_rows))
        ]),
        MatchError::MixedBlocks { block: 1, .. }
    ));
    assert!(matches!(
        call([(0, i8_with(0.01)), (1, i8_with(0.02))]),
        MatchError::MixedBlocks { block: 1, .. }
    ));
    assert!(matches!(
        call([
            (0, DbDescriptors::F32(&f32_rows)),
            (u32::MAX, DbDescriptors::F32(&f32_rows))
        ]),
        MatchError::TooManyRows { .. }
    ));
}

#[test]
fn mutual_nn_ratio_keeps_mutual_distinctive_pairs_only() {
    let mut rng = TestRng::new(9);
    let dim = 48;
    let a = random_unit_rows(&mut rng, 50, dim);
    // b: noisy copies of a's rows 0..40 in reverse order, plus two near-duplicates of a's
    // row 45 (ambiguous, fails the ratio test) and random rows.
    let mut b = Vec::new();
    for i in (0..40).rev() {
        let mut v: Vec<f32> = a[i * dim..(i + 1) * dim]
            .iter()
            .map(|&x| x + 0.05 * rng.normal())
            .collect();
        normalise(&mut v);
        b.extend_from_slice(&v);
    }
    for _ in 0..2 {
        let mut v: Vec<f32> = a[45 * dim..46 * dim]
            .iter()
            .map(|&x| x + 0.01 * rng.normal())
            .collect();
        normalise(&mut v);
        b.extend_from_slice(&v);
    }
    b.extend_from_slice(&random_unit_rows(&mut rng, 10, dim));
    let pairs = mutual_nn_ratio(&a, &b, dim, 0.8).unwrap();
    let expected: Vec<(u32, u32)> = (0..40u32).map(|i| (i, 39 - i)).collect();
    assert_eq!(pairs, expected);
    assert_eq!(mutual_nn_ratio(&a, &b[..dim], dim, 0.8).unwrap(), vec![]);
    assert!(mutual_nn_ratio(&a, &b[..dim - 1], dim, 0.8).is_err());
}

#[test]
fn row_dot_kernels_agree_across_encodings() {
    let mut rng = TestRng::new(13);
    let dim = 150; // several 64-chunks plus a tail
    let q = random_unit_rows(&mut rng, 1, dim);
    let db = random_unit_rows(&mut rng, 3, dim);
    let db_f16 = to_f16(&db);
    let (db_i8, scale) = to_i8(&db);
    for row in 0..3 {
        let exact: f32 = q.iter().zip(&db[row * dim..]).map(|(a, b)| a * b).sum();
        let f32_dot = DbDescriptors::F32(&db).row_dot(&q, row, dim);
        let f16_dot = DbDescriptors::F16(&db_f16).row_dot(&q, row, dim);
        let i8_dot = DbDescriptors::I8 {
            data: &db_i8,
            scale,
        }
        .row_dot(&q, row, dim);
        assert!((f32_dot - exact).abs() < 1e-5);
        assert!((f16_dot - exact).abs() < 2e-3);
        assert!((i8_dot - exact).abs() < 2e-2);
    }
    let mean = vec![0.25f32; dim];
    let centred: Vec<f32> = q.iter().map(|x| x - 0.25).collect();
    assert!((dot_centred(&db[..dim], &q, &mean) - dot_f32(&db[..dim], &centred)).abs() < 1e-5);
}

#[test]
fn matching_does_not_allocate_after_construction() {
    assert!(
        allocations_during(|| drop(std::hint::black_box(vec![0u8; 16]))).0 > 0,
        "the counter must see allocations"
    );
    let ClearMarginScene {
        db,
        points,
        query,
        expected,
    } = clear_margin_scene();
    let db_f16 = to_f16(&db);
    let (db_i8, scale) = to_i8(&db);
    let mut matcher = LandmarkMatcher::new(expected.len(), 128, 64).unwrap();
    let mut buffer = MatchBuffer::with_capacity(expected.len());
    let mut fixed: heapless::Vec<Match, 64> = heapless::Vec::new();
    for db in encodings(&db, &db_f16, &db_i8, scale) {
        buffer.clear();
        fixed.clear();
        let (allocations, ()) = allocations_during(|| {
            matcher
                .match_landmark_aware(&query, db, &points, 0.9, &mut buffer)
                .unwrap();
            matcher
                .match_landmark_aware(&query, db, &points, 0.9, &mut fixed)
                .unwrap();
            buffer.clear();
            let blocks = split_blocks(db, &points, 128);
            matcher
                .match_row_blocks(&query, &blocks, 0.9, &mut buffer)
                .unwrap();
        });
        assert_eq!(allocations, 0, "{} database", db.encoding());
        assert!(!buffer.is_empty() && fixed.is_full());
    }
}

/// Rough throughput of the three encodings at frame scale. Run with
/// `cargo test --release -p hfloc-core matching_throughput -- --ignored --nocapture`.
#[test]
#[ignore = "measurement, not a test"]
fn matching_throughput() {
    let mut rng = TestRng::new(1);
    let (queries, rows, dim) = (2000, 10_000, 128);
    let db = random_unit_rows(&mut rng, rows, dim);
    // Noisy observations of database rows, so a realistic share passes the ratio test.
    let mut query = Vec::with_capacity(queries * dim);
    for _ in 0..queries {
        let base = rng.below(rows as u32) as usize;
        let mut q: Vec<f32> = db[base * dim..(base + 1) * dim]
            .iter()
            .map(|&v| v + 0.1 * rng.normal())
            .collect();
        normalise(&mut q);
        query.extend_from_slice(&q);
    }
    let points: Vec<u32> = (0..rows as u32).map(|r| r / 3).collect();
    let db_f16 = to_f16(&db);
    let (db_i8, scale) = to_i8(&db);
    let mut matcher = LandmarkMatcher::new(queries, dim, DEFAULT_TILE_ROWS).unwrap();
    let mut out = MatchBuffer::with_capacity(queries);
    for db in encodings(&db, &db_f16, &db_i8, scale) {
        let mut best = f64::INFINITY;
        for _ in 0..3 {
            out.clear();
            let start = std::time::Instant::now();
            matcher
                .match_landmark_aware(&query, db, &points, 0.9, &mut out)
                .unwrap();
            best = best.min(start.elapsed().as_secs_f64());
        }
        let gmacs = (queries * rows * dim) as f64 / best / 1e9;
        eprintln!(
            "{:>3}: {:.1} ms ({gmacs:.1} GMAC/s), {} matches",
            db.encoding(),
            best * 1e3,
            out.len()
        );
    }
}

/// Half the queries searched on the helper thread give the serial search's matches and
/// counts exactly, whatever the encoding, the query count (below, at and above the split
/// threshold, partial query groups) and the row blocks.
#[test]
fn the_helper_thread_gives_the_serial_matches_exactly() {
    let mut rng = TestRng::new(11);
    let (rows, dim) = (320, 128);
    let db = random_unit_rows(&mut rng, rows, dim);
    let points: Vec<u32> = (0..rows as u32).map(|r| r / 2).collect();
    let db_f16 = to_f16(&db);
    let (db_i8, scale) = to_i8(&db);
    let max_queries = 700;
    let mut serial = LandmarkMatcher::new(max_queries, dim, 64).unwrap();
    let mut split = LandmarkMatcher::new(max_queries, dim, 64)
        .unwrap()
        .with_helper_thread()
        .unwrap();
    assert!(split.has_helper_thread() && !serial.has_helper_thread());
    for queries in [1, 127, 128, 129, 333, 700] {
        // Noisy copies of database rows, so that some pass the ratio test and some do not.
        let mut query = Vec::with_capacity(queries * dim);
        for _ in 0..queries {
            let base = rng.below(rows as u32) as usize;
            let noise = 0.01 * rng.below(20) as f32;
            let mut q: Vec<f32> = db[base * dim..(base + 1) * dim]
                .iter()
                .map(|&v| v + noise * rng.normal())
                .collect();
            normalise(&mut q);
            query.extend(q);
        }
        for db in encodings(&db, &db_f16, &db_i8, scale) {
            let blocks = split_blocks(db, &points, dim);
            let mut want = MatchBuffer::with_capacity(queries);
            let mut got = MatchBuffer::with_capacity(queries);
            let want_stats = serial
                .match_row_blocks(&query, &blocks, 0.9, &mut want)
                .unwrap();
            let got_stats = split
                .match_row_blocks(&query, &blocks, 0.9, &mut got)
                .unwrap();
            assert_eq!(
                got_stats,
                want_stats,
                "{queries} queries, {}",
                db.encoding()
            );
            assert_eq!(
                got.as_slice(),
                want.as_slice(),
                "{queries} queries, {}",
                db.encoding()
            );
            assert!(want_stats.matched > 0 && want_stats.rejected_by_ratio > 0 || queries < 128);
        }
    }
}

#[test]
fn matching_with_the_helper_thread_allocates_on_neither_thread() {
    let ClearMarginScene {
        db, points, query, ..
    } = clear_margin_scene();
    let queries = query.len() / 128;
    let mut matcher = LandmarkMatcher::new(queries.max(200), 128, 64)
        .unwrap()
        .with_helper_thread()
        .unwrap();
    // Enough queries to split: the scene's, repeated.
    let query: Vec<f32> = query.iter().copied().cycle().take(200 * 128).collect();
    let mut buffer = MatchBuffer::with_capacity(200);
    let blocks = split_blocks(DbDescriptors::F32(&db), &points, 128);
    matcher
        .match_row_blocks(&query, &blocks, 0.9, &mut buffer)
        .unwrap();
    let before = matcher.helper.as_ref().unwrap().allocations();
    let (allocations, ()) = allocations_during(|| {
        for _ in 0..3 {
            buffer.clear();
            matcher
                .match_row_blocks(&query, &blocks, 0.9, &mut buffer)
                .unwrap();
        }
    });
    assert_eq!(allocations, 0, "the calling thread allocated");
    assert_eq!(
        matcher.helper.as_ref().unwrap().allocations(),
        before,
        "the helper thread allocated"
    );
    assert!(!buffer.is_empty());
}
