//! Global retrieval: PCA projection of a 4096-d global descriptor to 1024 dimensions
//! (NetVLAD's size and the reduction `SyntheticSpec::hfnet_sized` uses), then the top 10 of
//! 1k / 10k / 100k reference descriptors stored as f16, as maps store them.

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use hfloc_benches as support;
use hfloc_core::matching::DbDescriptors;
use hfloc_core::retrieval::{MAX_PRIORS, Pca, Prior, top_k};
use hfloc_core::rng::Rng;

const GLOBAL_DIM: usize = 4096;
const REDUCED_DIM: usize = 1024;
const PRIORS: usize = 10;
const REFERENCES: &[usize] = &[1_000, 10_000, 100_000];

fn project(c: &mut Criterion) {
    let mut rng = Rng::new(21);
    let (mean, basis) = (
        support::unit_rows(&mut rng, 1, GLOBAL_DIM),
        support::unit_rows(&mut rng, REDUCED_DIM, GLOBAL_DIM),
    );
    let pca = match Pca::new(&mean, &basis) {
        Ok(p) => p,
        Err(e) => return support::skip("retrieval/pca", e),
    };
    let query = support::unit_rows(&mut rng, 1, GLOBAL_DIM);
    let mut reduced = vec![0.0f32; REDUCED_DIM];
    let mut group = c.benchmark_group("retrieval");
    group.bench_function(
        BenchmarkId::new("pca_project", format!("{GLOBAL_DIM}_to_{REDUCED_DIM}")),
        |b| {
            b.iter(|| pca.project(&query, &mut reduced));
        },
    );
    group.finish();
}

fn top10(c: &mut Criterion) {
    let mut group = c.benchmark_group("retrieval");
    for &n in support::sizes(REFERENCES) {
        let mut rng = Rng::new(22 + n as u64);
        let refs = support::to_f16(&support::unit_rows(&mut rng, n, REDUCED_DIM));
        let query = support::unit_rows(&mut rng, 1, REDUCED_DIM);
        let mut priors: heapless::Vec<Prior, MAX_PRIORS> = heapless::Vec::new();
        if let Err(e) = top_k(&query, DbDescriptors::F16(&refs), PRIORS, &mut priors) {
            support::skip("retrieval/top10_f16", e);
            continue;
        }
        group.throughput(Throughput::Elements(n as u64));
        group.bench_with_input(BenchmarkId::new("top10_f16", n), &n, |b, _| {
            b.iter(|| top_k(&query, DbDescriptors::F16(&refs), PRIORS, &mut priors));
        });
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = support::criterion();
    targets = project, top10
}
criterion_main!(benches);
