//! Post-processing: NMS + top-k (`KeypointDetector::detect`) on the cell layout of HF-Net
//! (65 logits per 8x8 cell: softmax, depth-to-space, then NMS) and on the dense layout of
//! DISK (one score per pixel), at 320x240 and 640x480, and bilinear descriptor sampling of
//! 2,000 keypoints from a stride-8 (HF-Net) and a stride-1 (DISK) 128-d map.
//!
//! Score maps are synthetic but shaped like real ones: sparse peaks over a low background,
//! a few thousand NMS survivors, so the top-k selection has work to do.

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use hfloc_benches as support;
use hfloc_core::rng::Rng;
use hfloc_net::{DetectorConfig, KeypointDetector, KeypointLayout, sample_descriptors};

const SIZES: &[(usize, usize)] = &[(320, 240), (640, 480)];
const DIM: usize = 128;

/// `[65, h/8, w/8]` logits: background cells favour the dustbin, one cell in three has a
/// strong pixel.
fn cell_logits(width: usize, height: usize, rng: &mut Rng) -> Vec<f32> {
    let (ch, cw) = (height / 8, width / 8);
    let plane = ch * cw;
    let mut raw: Vec<f32> = (0..65 * plane)
        .map(|_| rng.uniform(-1.0, 1.0) as f32)
        .collect();
    for cell in 0..plane {
        raw[64 * plane + cell] = 4.0;
        if rng.below(3) == 0 {
            raw[rng.below(64) * plane + cell] = 6.0 + rng.uniform(0.0, 2.0) as f32;
        }
    }
    raw
}

/// `[h, w]` scores in [0, 1]: a low background with many local peaks.
fn dense_scores(width: usize, height: usize, rng: &mut Rng) -> Vec<f32> {
    (0..width * height)
        .map(|_| (rng.next_f64().powi(8)) as f32)
        .collect()
}

fn detect(c: &mut Criterion) {
    let mut group = c.benchmark_group("detect");
    let mut rng = Rng::new(11);
    for &(w, h) in support::sizes(SIZES) {
        let layouts = [
            (
                "cells",
                KeypointLayout::Cells {
                    cells_h: h / 8,
                    cells_w: w / 8,
                },
                cell_logits(w, h, &mut rng),
            ),
            ("dense", KeypointLayout::Dense, dense_scores(w, h, &mut rng)),
        ];
        for (name, layout, raw) in layouts {
            let mut detector = KeypointDetector::new(layout, h, w, DetectorConfig::default());
            let (mut keypoints, mut scores) = (Vec::with_capacity(2000), Vec::with_capacity(2000));
            if let Err(e) = detector.detect(&raw, &mut keypoints, &mut scores) {
                support::skip(&format!("detect/{name}"), e);
                continue;
            }
            if support::measuring() {
                eprintln!("detect/{name}/{w}x{h}: {} keypoints kept", keypoints.len());
            }
            group.bench_function(BenchmarkId::new(name, format!("{w}x{h}")), |b| {
                b.iter(|| detector.detect(&raw, &mut keypoints, &mut scores));
            });
        }
    }
    group.finish();
}

fn sample(c: &mut Criterion) {
    let mut group = c.benchmark_group("sample_descriptors");
    let mut rng = Rng::new(12);
    for &(w, h) in support::sizes(SIZES) {
        let keypoints: Vec<[f32; 2]> = (0..2000)
            .map(|_| [rng.below(w) as f32, rng.below(h) as f32])
            .collect();
        for (name, stride) in [("stride8", 8usize), ("stride1", 1)] {
            let (mh, mw) = (h / stride, w / stride);
            let map: Vec<f32> = (0..DIM * mh * mw)
                .map(|_| rng.uniform(-1.0, 1.0) as f32)
                .collect();
            let mut out = Vec::with_capacity(2000 * DIM);
            group.bench_function(
                BenchmarkId::new(format!("{name}_2000kp"), format!("{w}x{h}")),
                |b| {
                    b.iter(|| sample_descriptors(&map, DIM, mh, mw, stride, &keypoints, &mut out));
                },
            );
        }
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = support::criterion();
    targets = detect, sample
}
criterion_main!(benches);
