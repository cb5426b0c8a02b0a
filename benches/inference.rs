//! Inference alone (tract, one thread, input already filled): the HF-Net-architecture test
//! models in fp32 and int8 at 320x240 and 640x480, the shipped student (`models/`) in fp32 and
//! int8 at 640x480, the DISK teacher at 320x240 (640x480
//! with `HFLOC_BENCH_LARGE=1`: about 5 s a run), any global teacher
//! (`build/models/teachers/global-*.onnx`) alone, and the two-network extraction (DISK +
//! global: resample, both networks, NMS, sampling) when a global teacher is present.

use std::path::{Path, PathBuf};
use std::time::Duration;

use criterion::{
    BenchmarkGroup, Criterion, SamplingMode, criterion_group, criterion_main, measurement::WallTime,
};
use hfloc_benches as support;
use hfloc_net::{
    DetectorConfig, FeatureExtractor, Model, ModelConfig, ModelSet, declared_input_size,
};

/// One model to time.
struct Case {
    id: &'static str,
    path: &'static str,
    width: usize,
    height: usize,
    /// Seconds per run are in the hundreds of ms or more: flat sampling, longer budget.
    slow: bool,
    /// Runs in the smoke test too (the rest only when measuring).
    smoke: bool,
    large_only: bool,
}

const CASES: &[Case] = &[
    Case {
        id: "hfnet-test-fp32/320x240",
        path: "build/models/test/hfnet-test-fp32.onnx",
        width: 320,
        height: 240,
        slow: false,
        smoke: true,
        large_only: false,
    },
    Case {
        id: "hfnet-test-int8/320x240",
        path: "build/models/test/hfnet-test-int8.onnx",
        width: 320,
        height: 240,
        slow: false,
        smoke: true,
        large_only: false,
    },
    Case {
        id: "hfnet-test-fp32/640x480",
        path: "build/models/test-480x640/hfnet-test-fp32.onnx",
        width: 640,
        height: 480,
        slow: true,
        smoke: false,
        large_only: false,
    },
    Case {
        id: "hfnet-test-int8/640x480",
        path: "build/models/test-480x640/hfnet-test-int8.onnx",
        width: 640,
        height: 480,
        slow: true,
        smoke: false,
        large_only: false,
    },
    // The shipped student, the device's own networks: item 3 of issue #13 compares these two
    // on a board (`benches/run_on_board.sh --only inference`).
    Case {
        id: "student-fp32/640x480",
        path: "models/hfnet-fp32.onnx",
        width: 640,
        height: 480,
        slow: true,
        smoke: false,
        large_only: false,
    },
    Case {
        id: "student-int8/640x480",
        path: "models/hfnet-int8.onnx",
        width: 640,
        height: 480,
        slow: true,
        smoke: false,
        large_only: false,
    },
    Case {
        id: "disk/320x240",
        path: "build/models/teachers/disk-240x320.onnx",
        width: 320,
        height: 240,
        slow: true,
        smoke: false,
        large_only: false,
    },
    Case {
        id: "disk/640x480",
        path: "build/models/teachers/disk-480x640.onnx",
        width: 640,
        height: 480,
        slow: true,
        smoke: false,
        large_only: true,
    },
];

fn load(path: &Path, width: usize, height: usize) -> Result<Model, support::FixtureError> {
    let mut model = Model::load(
        path,
        &ModelConfig {
            height,
            width,
            threads: 1,
            ..ModelConfig::default()
        },
    )?;
    // A mid-gray frame: inference time does not depend on the pixel values.
    model.with_input(|input| input.fill(0.5))?;
    // One run first, so tract's lazily built caches are not in the measurement.
    drop(model.run()?);
    Ok(model)
}

fn bench_model(
    group: &mut BenchmarkGroup<'_, WallTime>,
    id: &str,
    path: &Path,
    width: usize,
    height: usize,
) {
    match load(path, width, height) {
        Ok(mut model) => {
            group.bench_function(id, |b| b.iter(|| model.run()));
        }
        Err(e) => support::skip(&format!("inference/{id}"), e),
    }
}

fn global_teachers() -> Vec<PathBuf> {
    let dir = support::root().join("build/models/teachers");
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Vec::new();
    };
    let mut found: Vec<PathBuf> = entries
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("global-") && n.ends_with(".onnx"))
        })
        .collect();
    found.sort();
    found
}

fn inference(c: &mut Criterion) {
    let measuring = support::measuring();
    {
        let mut fast = c.benchmark_group("inference");
        fast.sampling_mode(SamplingMode::Flat);
        for case in CASES.iter().filter(|c| !c.slow && (measuring || c.smoke)) {
            match support::existing(case.path) {
                Ok(path) => bench_model(&mut fast, case.id, &path, case.width, case.height),
                Err(e) => support::skip(&format!("inference/{}", case.id), e),
            }
        }
        fast.finish();
    }
    if !measuring {
        return;
    }
    let mut slow = c.benchmark_group("inference_slow");
    slow.sampling_mode(SamplingMode::Flat)
        .measurement_time(Duration::from_secs(10));
    for case in CASES.iter().filter(|c| c.slow) {
        if case.large_only && !support::large() {
            support::skip(
                &format!("inference_slow/{}", case.id),
                "set HFLOC_BENCH_LARGE=1 (about 5 s a run)",
            );
            continue;
        }
        match support::existing(case.path) {
            Ok(path) => bench_model(&mut slow, case.id, &path, case.width, case.height),
            Err(e) => support::skip(&format!("inference_slow/{}", case.id), e),
        }
    }
    let globals = global_teachers();
    if globals.is_empty() {
        support::skip(
            "inference_slow/global-*",
            "no build/models/teachers/global-*.onnx",
        );
    }
    for global in globals {
        let name = global
            .file_stem()
            .and_then(|n| n.to_str())
            .unwrap_or("global")
            .to_owned();
        let (height, width) = match declared_input_size(&global) {
            Ok(Some(size)) => size,
            Ok(None) => (240, 320),
            Err(e) => {
                support::skip(&format!("inference_slow/{name}"), e);
                continue;
            }
        };
        bench_model(
            &mut slow,
            &format!("{name}/{width}x{height}"),
            &global,
            width,
            height,
        );
        if (width, height) != (320, 240) {
            // The two-network configuration runs both at the local model's size when it can.
            bench_model(&mut slow, &format!("{name}/320x240"), &global, 320, 240);
        }
        two_network(&mut slow, &global, &name);
    }
    slow.finish();
}

/// DISK at 320x240 plus `global` (at 320x240 when its graph accepts that size, else at the
/// size it declares), through the extractor on the Strecha query.
fn two_network(group: &mut BenchmarkGroup<'_, WallTime>, global: &Path, name: &str) {
    let setup = || -> Result<_, support::FixtureError> {
        let local = support::existing("build/models/teachers/disk-240x320.onnx")?;
        let local_config = ModelConfig {
            height: 240,
            width: 320,
            threads: 1,
            ..ModelConfig::default()
        };
        let small = ModelSet::load(&local, &local_config, Some((global, &local_config)));
        let (models, global_size) = match small {
            Ok(models) => (models, (320, 240)),
            Err(_) => {
                let (gh, gw) = declared_input_size(global)?.unwrap_or((480, 640));
                let config = ModelConfig {
                    height: gh,
                    width: gw,
                    threads: 1,
                    ..ModelConfig::default()
                };
                (
                    ModelSet::load(&local, &local_config, Some((global, &config)))?,
                    (gw, gh),
                )
            }
        };
        let extractor = FeatureExtractor::new(models, DetectorConfig::default())?;
        let query = support::strecha_query()?;
        Ok((extractor, query, global_size))
    };
    match setup() {
        Ok((mut extractor, query, (gw, gh))) => {
            let id = format!("extract_disk_320x240+{name}_{gw}x{gh}");
            let mut features = extractor.new_features();
            let image = &query.image;
            let mut run = || {
                extractor.extract(
                    &image.pixels,
                    image.width,
                    image.height,
                    image.width,
                    &mut features,
                )
            };
            if let Err(e) = run() {
                return support::skip(&id, e);
            }
            group.bench_function(id, |b| b.iter(&mut run));
        }
        Err(e) => support::skip(&format!("inference_slow/extract_disk+{name}"), e),
    }
}

criterion_group! {
    name = benches;
    config = support::criterion();
    targets = inference
}
criterion_main!(benches);
