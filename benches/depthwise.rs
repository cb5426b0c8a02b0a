//! The fused 3x3 depthwise convolution + bias + ReLU6 (`hfloc_net::fused`), portable kernel
//! against the vector kernel this CPU runs, on the student's depthwise layers at 640x480: the
//! two costliest, layer 2 (96 channels, 320x240 in, stride 2) and layer 3 (144 channels,
//! 160x120, stride 1), and the narrow deep planes, layer 8 (384 channels, 40x30) and layer 15
//! (960 channels, 20x15), where per-row costs weigh most. The in-graph comparison with tract's
//! own operator is `hfloc features --profile-ops` (BENCHMARKS.md).

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use hfloc_core::rng::Rng;
use hfloc_net::fused::kernel::{Clamp, Geometry, Kernel};

const RELU6: Clamp = Clamp { lo: 0.0, hi: 6.0 };

fn depthwise(c: &mut Criterion) {
    let mut group = c.benchmark_group("depthwise");
    let mut rng = Rng::new(5);
    let layers = [
        ("layer2_96x240x320_s2", Geometry::padded(96, 240, 320, 2)),
        ("layer3_144x120x160_s1", Geometry::padded(144, 120, 160, 1)),
        ("layer8_384x30x40_s1", Geometry::padded(384, 30, 40, 1)),
        ("layer15_960x15x20_s1", Geometry::padded(960, 15, 20, 1)),
    ];
    for (name, g) in layers {
        let input: Vec<f32> = (0..g.channels * g.in_plane())
            .map(|_| rng.uniform(0.0, 6.0) as f32)
            .collect();
        let weights: Vec<f32> = (0..g.channels * 9)
            .map(|_| rng.uniform(-1.0, 1.0) as f32)
            .collect();
        let bias: Vec<f32> = (0..g.channels)
            .map(|_| rng.uniform(-1.0, 1.0) as f32)
            .collect();
        let mut output = vec![0.0f32; g.channels * g.out_plane()];
        group.throughput(Throughput::Elements(
            (g.channels * g.out_plane() * 9) as u64,
        ));
        for kernel in [Kernel::Portable, Kernel::best()] {
            group.bench_function(BenchmarkId::new(format!("{kernel:?}"), name), |b| {
                b.iter(|| kernel.run(&g, 0, &input, &weights, &bias, RELU6, &mut output));
            });
        }
    }
    group.finish();
}

criterion_group!(benches, depthwise);
criterion_main!(benches);
