//! hfloc's int8 kernels (`hfloc_net::fused::{qkernel, quantize}`), portable against each
//! vector kernel this CPU runs, on the student's shapes at 640x480: the 3x3 head convolution
//! (O 128, K 1,152 over 60x82 columns), a block's 1x1 expansion (768 x 128 at 60x80) and
//! the first block's 1x1 projection (96 x 16 at 240x320); and the quantising and dequantising
//! casts of one 96-channel 240x320 tensor. The in-graph comparison with tract's own operators
//! is `hfloc features --profile-ops` (BENCHMARKS.md).

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use hfloc_core::rng::Rng;
use hfloc_net::fused::Cast;
use hfloc_net::fused::qkernel::{
    Output, PackedWeights, QKernel, Rounding, Rows, Scales, packed_len,
};

fn products(c: &mut Criterion) {
    let mut group = c.benchmark_group("int8_product");
    group.sample_size(20);
    let mut rng = Rng::new(9);
    let shapes = [
        ("head3x3_o128_k1152_p4920", 128, 1152, 4920),
        ("expand1x1_o768_k128_p4800", 768, 128, 4800),
        ("project1x1_o96_k16_p76800", 96, 16, 76800),
    ];
    for (name, o, k, p) in shapes {
        let bytes = |n: usize, rng: &mut Rng| -> Vec<i8> {
            (0..n).map(|_| rng.uniform(-128.0, 127.0) as i8).collect()
        };
        let activations = bytes(k * p, &mut rng);
        let weights = bytes(o * k, &mut rng);
        let packed_weights = PackedWeights::pack(&weights, o, k);
        let weights = PackedWeights {
            out_channels: o,
            k,
            bytes: &packed_weights,
        };
        let multipliers = vec![1e-3f32; o];
        let offsets = vec![0i32; o];
        let scales = Scales {
            multipliers: &multipliers,
            offsets: &offsets,
            output_zero: 0,
            rounding: Rounding::F32Product,
        };
        let mut packed = vec![0u8; packed_len(k)];
        let mut out = vec![0i8; o * p];
        group.throughput(Throughput::Elements((o * k * p) as u64));
        for kernel in QKernel::available() {
            group.bench_function(BenchmarkId::new(format!("{kernel:?}"), name), |b| {
                b.iter(|| {
                    let rows = Rows::Signed {
                        data: &activations,
                        stride: p,
                    };
                    let mut out = Output::channel_first(&mut out, p);
                    kernel.run(weights, scales, rows, p, &mut packed, &mut out);
                });
            });
        }
    }
    group.finish();
}

fn casts(c: &mut Criterion) {
    let mut group = c.benchmark_group("int8_cast");
    let mut rng = Rng::new(10);
    let len = 96 * 240 * 320;
    let floats: Vec<f32> = (0..len).map(|_| rng.uniform(-1.0, 7.0) as f32).collect();
    let mut bytes = vec![0i8; len];
    group.throughput(Throughput::Elements(len as u64));
    group.bench_function("quantize_96x240x320", |b| {
        b.iter(|| Cast::run_quantize(1.0 / 0.047, -128, &floats, &mut bytes));
    });
    let mut back = vec![0f32; len];
    group.bench_function("dequantize_96x240x320", |b| {
        b.iter(|| Cast::run_dequantize(0.047, -128, &bytes, &mut back));
    });
    group.finish();
}

criterion_group!(benches, products, casts);
criterion_main!(benches);
