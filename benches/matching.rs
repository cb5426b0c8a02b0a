//! 2D-3D matching with the landmark-aware ratio test (0.9), rows stored as f16 or i8.
//! Observations come four per 3D point, each a noisy copy of its point's descriptor, and
//! every query has a true point, so the ratio test sees both same-point and
//! different-point neighbour pairs.
//!
//! - `matching`: 2,000 queries of 256 dimensions against one contiguous run of 1k / 10k /
//!   100k rows. 100k rows take seconds a call, so that size runs only with
//!   `HFLOC_BENCH_LARGE=1`.
//! - `place`: the localizer's case on the fountain-P11 map: 1,000 and 2,000 queries of 128
//!   dimensions against a place of 8,192 observations in 10 reference images, searched as
//!   10 row blocks in place (`match_row_blocks`), a point's observations spread over them;
//!   `_2threads`: the same matcher with its helper thread searching half the queries.
//! - `projection`: the localizer's second matching of that place, by projection from the
//!   first pose (`ProjectionMatcher`, 6 px): the 2,048 points spread over a 1024x683 frame at
//!   4-12 m, 2,000 keypoints at random in it.

use std::time::Duration;

use criterion::{
    BenchmarkId, Criterion, SamplingMode, Throughput, criterion_group, criterion_main,
};
use hfloc_benches as support;
use hfloc_core::camera::Camera;
use hfloc_core::matching::{
    DEFAULT_TILE_ROWS, DbDescriptors, LandmarkMatcher, MatchBuffer, ProjectionMatcher,
    ProjectionSearch, RowBlock, RowBlocks,
};
use hfloc_core::pose::Pose;
use hfloc_core::rng::Rng;

const QUERIES: usize = 2_000;
const DIM: usize = 256;
const ROWS: &[usize] = &[1_000, 10_000];
const LARGE_ROWS: &[usize] = &[100_000];
const RATIO: f32 = 0.9;
const PLACE_DIM: usize = 128;
const PLACE_ROWS: usize = 8_192;
const PLACE_IMAGES: usize = 10;
const PLACE_QUERIES: &[usize] = &[1_000, 2_000];

fn matching(c: &mut Criterion) {
    let mut matcher = match LandmarkMatcher::new(QUERIES, DIM, DEFAULT_TILE_ROWS) {
        Ok(m) => m,
        Err(e) => return support::skip("matching", e),
    };
    if support::measuring() {
        let (f32_kernel, int_kernel) = matcher.kernels();
        eprintln!("matching kernels: {f32_kernel} (f16), {int_kernel} (i8)");
    }
    let mut matches = MatchBuffer::with_capacity(QUERIES);
    let mut group = c.benchmark_group("matching");
    let mut sizes = support::sizes(ROWS).to_vec();
    if support::measuring() && support::large() {
        sizes.extend_from_slice(LARGE_ROWS);
    } else if support::measuring() {
        support::skip(
            "matching/100000",
            "set HFLOC_BENCH_LARGE=1 (tens of seconds a call)",
        );
    }
    for rows in sizes {
        let obs = support::observations(rows, DIM, 4, QUERIES, 31 + rows as u64);
        let f16 = support::to_f16(&obs.db);
        let (i8_data, scale) = support::quantise_i8(&obs.db);
        if rows >= 10_000 {
            // Seconds per call here: fixed iteration counts, a longer budget.
            group
                .sampling_mode(SamplingMode::Flat)
                .measurement_time(Duration::from_secs(10));
        }
        group.throughput(Throughput::Elements((rows * QUERIES) as u64));
        let encodings = [
            ("f16", DbDescriptors::F16(&f16)),
            (
                "i8",
                DbDescriptors::I8 {
                    data: &i8_data,
                    scale,
                },
            ),
        ];
        for (name, db) in encodings {
            matches.clear();
            match matcher.match_landmark_aware(&obs.queries, db, &obs.db_point, RATIO, &mut matches)
            {
                Ok(stats) if support::measuring() => {
                    eprintln!(
                        "matching/{name}/{rows}: {} of {} queries matched",
                        stats.matched, stats.queries
                    );
                }
                Ok(_) => {}
                Err(e) => {
                    support::skip(&format!("matching/{name}"), e);
                    continue;
                }
            }
            group.bench_with_input(
                BenchmarkId::new(format!("{QUERIES}x{DIM}_{name}"), rows),
                &rows,
                |b, _| {
                    b.iter(|| {
                        matches.clear();
                        matcher.match_landmark_aware(
                            &obs.queries,
                            db,
                            &obs.db_point,
                            RATIO,
                            &mut matches,
                        )
                    });
                },
            );
        }
    }
    group.finish();
}

/// The place as the localizer hands it over: one row block per reference image, each a
/// slice of the map's observation arrays.
fn place_blocks<'a>(
    descriptors: DbDescriptors<'a>,
    points: &'a [u32],
    dim: usize,
) -> RowBlocks<'a> {
    let per_image = points.len().div_ceil(PLACE_IMAGES);
    let mut blocks = RowBlocks::new();
    for (image, rows) in (0..points.len()).step_by(per_image).enumerate() {
        let rows = rows..(rows + per_image).min(points.len());
        let values = rows.start * dim..rows.end * dim;
        let descriptors = match descriptors {
            DbDescriptors::F32(v) => DbDescriptors::F32(&v[values]),
            DbDescriptors::F16(v) => DbDescriptors::F16(&v[values]),
            DbDescriptors::I8 { data, scale } => DbDescriptors::I8 {
                data: &data[values],
                scale,
            },
        };
        // Images in retrieval order, not map order, as a place lists them.
        let first_row = ((PLACE_IMAGES - image) * per_image) as u32;
        if blocks
            .push(RowBlock {
                first_row,
                points: &points[rows],
                descriptors,
            })
            .is_err()
        {
            break;
        }
    }
    blocks
}

fn place(c: &mut Criterion) {
    let max_queries = PLACE_QUERIES[PLACE_QUERIES.len() - 1];
    // The calling thread alone, and with the helper thread searching half the queries.
    let matcher = || LandmarkMatcher::new(max_queries, PLACE_DIM, DEFAULT_TILE_ROWS);
    let mut matchers = match (matcher(), matcher().and_then(|m| m.with_helper_thread())) {
        (Ok(one), Ok(two)) => [("", one), ("_2threads", two)],
        (Err(e), _) | (_, Err(e)) => return support::skip("place", e),
    };
    let mut matches = MatchBuffer::with_capacity(max_queries);
    let obs = support::observations(PLACE_ROWS, PLACE_DIM, 4, max_queries, 77);
    let f16 = support::to_f16(&obs.db);
    let (i8_data, scale) = support::quantise_i8(&obs.db);
    let mut group = c.benchmark_group("place");
    for &queries in support::sizes(PLACE_QUERIES) {
        let query = &obs.queries[..queries * PLACE_DIM];
        group.throughput(Throughput::Elements((PLACE_ROWS * queries) as u64));
        let encodings = [
            ("f16", DbDescriptors::F16(&f16)),
            (
                "i8",
                DbDescriptors::I8 {
                    data: &i8_data,
                    scale,
                },
            ),
        ];
        for (name, db) in encodings {
            for (threads, matcher) in &mut matchers {
                let blocks = place_blocks(db, &obs.db_point, PLACE_DIM);
                matches.clear();
                match matcher.match_row_blocks(query, &blocks, RATIO, &mut matches) {
                    Ok(stats) if support::measuring() => eprintln!(
                        "place/{name}{threads}/{queries}: {} of {} queries matched",
                        stats.matched, stats.queries
                    ),
                    Ok(_) => {}
                    Err(e) => {
                        support::skip(&format!("place/{name}"), e);
                        continue;
                    }
                }
                group.bench_with_input(
                    BenchmarkId::new(format!("{queries}x{PLACE_DIM}_{name}{threads}"), PLACE_ROWS),
                    &queries,
                    |b, _| {
                        b.iter(|| {
                            matches.clear();
                            matcher.match_row_blocks(query, &blocks, RATIO, &mut matches)
                        });
                    },
                );
            }
        }
    }
    group.finish();
}

fn projection(c: &mut Criterion) {
    let queries = PLACE_QUERIES[PLACE_QUERIES.len() - 1];
    let camera = match Camera::from_colmap("PINHOLE", 1024, 683, &[919.8, 921.8, 506.6, 335.4]) {
        Ok(camera) => camera,
        Err(e) => return support::skip("projection", e),
    };
    let mut matcher = match ProjectionMatcher::new(queries, PLACE_DIM) {
        Ok(m) => m,
        Err(e) => return support::skip("projection", e),
    };
    let obs = support::observations(PLACE_ROWS, PLACE_DIM, 4, queries, 77);
    let f16 = support::to_f16(&obs.db);
    let blocks = place_blocks(DbDescriptors::F16(&f16), &obs.db_point, PLACE_DIM);
    let mut rng = Rng::new(78);
    let n_points = obs.db_point.iter().max().map_or(0, |&p| p as usize + 1);
    let points: Vec<[f32; 3]> = (0..n_points)
        .map(|_| {
            let depth = rng.uniform(4.0, 12.0);
            let x = (rng.uniform(0.0, 1024.0) - 506.6) / 919.8 * depth;
            let y = (rng.uniform(0.0, 683.0) - 335.4) / 921.8 * depth;
            [x as f32, y as f32, depth as f32]
        })
        .collect();
    let keypoints: Vec<[f32; 2]> = (0..queries)
        .map(|_| {
            [
                rng.uniform(0.0, 1024.0) as f32,
                rng.uniform(0.0, 683.0) as f32,
            ]
        })
        .collect();
    let search = ProjectionSearch {
        radius_px: 6.0,
        ratio: RATIO,
        max_distance: 0.8,
    };
    let pose = Pose::identity();
    let mut matches = MatchBuffer::with_capacity(queries);
    let mut run = |matches: &mut MatchBuffer| {
        matches.clear();
        matcher.match_by_projection(
            &camera,
            &pose,
            &keypoints,
            &obs.queries,
            &blocks,
            &points,
            &search,
            matches,
        )
    };
    match run(&mut matches) {
        Ok(stats) if support::measuring() => eprintln!(
            "projection: {} of {} keypoints matched",
            stats.matched, stats.queries
        ),
        Ok(_) => {}
        Err(e) => return support::skip("projection", e),
    }
    let mut group = c.benchmark_group("projection");
    group.throughput(Throughput::Elements(PLACE_ROWS as u64));
    group.bench_function(format!("{queries}x{PLACE_DIM}_f16/{PLACE_ROWS}"), |b| {
        b.iter(|| run(&mut matches));
    });
    group.finish();
}

criterion_group! {
    name = benches;
    config = support::criterion();
    targets = matching, place, projection
}
criterion_main!(benches);
