//! Preprocessing: the antialiased resampler from a Strecha frame (1024x683, 8-bit gray) to
//! the network inputs 640x480 and 320x240 (f32 in [0, 1]).

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use hfloc_benches as support;
use hfloc_net::Resampler;

fn resample(c: &mut Criterion) {
    let query = match support::strecha_query() {
        Ok(q) => q,
        Err(e) => return support::skip("preprocess", e),
    };
    let image = &query.image;
    let mut group = c.benchmark_group("preprocess");
    group.throughput(Throughput::Elements((image.width * image.height) as u64));
    for &(w, h) in support::sizes(&[(320usize, 240usize), (640, 480)]) {
        let mut resampler = Resampler::new(image.width, image.height, w, h);
        let mut out = vec![0.0f32; w * h];
        if let Err(e) = resampler.resample(&image.pixels, image.width, &mut out) {
            support::skip("preprocess", e);
            continue;
        }
        let id = BenchmarkId::new("resample_1024x683_to", format!("{w}x{h}"));
        group.bench_function(id, |b| {
            b.iter(|| resampler.resample(&image.pixels, image.width, &mut out));
        });
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = support::criterion();
    targets = resample
}
criterion_main!(benches);
