//! 2D-3D matching: 2,000 query descriptors of 256 dimensions (HF-Net's) against the
//! observations of a place, 1k / 10k / 100k rows stored as f16 or i8, with the
//! landmark-aware ratio test (0.9). Observations come four per 3D point, each a noisy copy
//! of its point's descriptor, and every query has a true point, so the ratio test sees
//! both same-point and different-point neighbour pairs.
//!
//! 100k rows take tens of seconds a call on the 2-core x86 dev machine, so that size runs
//! only with `HFLOC_BENCH_LARGE=1`.

use std::time::Duration;

use criterion::{
    BenchmarkId, Criterion, SamplingMode, Throughput, criterion_group, criterion_main,
};
use hfloc_benches as support;
use hfloc_core::matching::{DEFAULT_TILE_ROWS, DbDescriptors, LandmarkMatcher, MatchBuffer};

const QUERIES: usize = 2_000;
const DIM: usize = 256;
const ROWS: &[usize] = &[1_000, 10_000];
const LARGE_ROWS: &[usize] = &[100_000];
const RATIO: f32 = 0.9;

fn matching(c: &mut Criterion) {
    let mut matcher = match LandmarkMatcher::new(QUERIES, DIM, DEFAULT_TILE_ROWS) {
        Ok(m) => m,
        Err(e) => return support::skip("matching", e),
    };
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

criterion_group! {
    name = benches;
    config = support::criterion();
    targets = matching
}
criterion_main!(benches);
