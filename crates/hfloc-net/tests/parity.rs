//! tract against onnxruntime on the same model and the same input tensor.
//!
//! Needs the generated test models (`tools/setup.sh` writes them to `build/models/test`) and
//! the project's Python venv with onnxruntime (`HFLOC_PYTHON`, default `.venv/bin/python`).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::{Path, PathBuf};
use std::process::Command;

use hfloc_net::{Model, ModelConfig, Resampler, declared_input_size, load_gray};

fn root() -> PathBuf {
    hfloc_testkit::manifest_dir!().join("../..")
}

fn python() -> PathBuf {
    std::env::var_os("HFLOC_PYTHON").map_or_else(|| root().join(".venv/bin/python"), PathBuf::from)
}

fn test_model(name: &str) -> PathBuf {
    let path = root().join("build/models/test").join(name);
    assert!(
        path.is_file(),
        "{} is missing: run `bash tools/setup.sh` first",
        path.display()
    );
    path
}

fn read_f32(path: &Path) -> Vec<f32> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// Cosine similarity of the two maps' `[1, D, h, w]` descriptor columns, worst and mean.
fn column_cosines(a: &[f32], b: &[f32], dim: usize) -> (f32, f32) {
    let plane = a.len() / dim;
    let mut worst = 1.0f32;
    let mut sum = 0.0f64;
    for i in 0..plane {
        let (mut ab, mut aa, mut bb) = (0.0f32, 0.0f32, 0.0f32);
        for c in 0..dim {
            let (x, y) = (a[c * plane + i], b[c * plane + i]);
            ab += x * y;
            aa += x * x;
            bb += y * y;
        }
        let cos = ab / (aa.sqrt() * bb.sqrt()).max(1e-12);
        worst = worst.min(cos);
        sum += f64::from(cos);
    }
    (worst, (sum / plane as f64) as f32)
}

fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let ab: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    let na: f32 = a.iter().map(|x| x * x).sum::<f32>().sqrt();
    let nb: f32 = b.iter().map(|x| x * x).sum::<f32>().sqrt();
    ab / (na * nb)
}

/// Softmax over the 65 cell channels, then the largest difference in probability.
fn max_probability_difference(a: &[f32], b: &[f32]) -> f32 {
    let plane = a.len() / 65;
    let probs = |m: &[f32], i: usize| {
        let mx = (0..65)
            .map(|c| m[c * plane + i])
            .fold(f32::NEG_INFINITY, f32::max);
        let e: Vec<f32> = (0..65).map(|c| (m[c * plane + i] - mx).exp()).collect();
        let s: f32 = e.iter().sum();
        e.into_iter().map(move |v| v / s)
    };
    (0..plane)
        .flat_map(|i| probs(a, i).zip(probs(b, i)).map(|(x, y)| (x - y).abs()))
        .fold(0.0, f32::max)
}

/// `path` loaded at `height x width` (one thread), fountain-P11's first image in its input.
fn model_fed_the_fountain_image(path: &Path, height: usize, width: usize) -> Model {
    let config = ModelConfig {
        height,
        width,
        threads: 1,
        ..ModelConfig::default()
    };
    model_with_config_fed_the_fountain_image(path, &config)
}

fn model_with_config_fed_the_fountain_image(path: &Path, config: &ModelConfig) -> Model {
    let (height, width) = (config.height, config.width);
    let mut model = Model::load(path, config).unwrap();
    let image = load_gray(&root().join("maps/fountain-P11/images/0000.jpg")).unwrap();
    let mut resampler = Resampler::new(image.width, image.height, width, height);
    model
        .with_input(|input| resampler.resample(&image.pixels, image.width, input))
        .unwrap()
        .unwrap();
    model
}

struct Agreement {
    keypoint_probability_max_diff: f32,
    local_worst_cosine: f32,
    local_mean_cosine: f32,
    global_cosine: f32,
}

fn compare_with_onnxruntime(model_file: &str) -> Agreement {
    let path = test_model(model_file);
    let (height, width) = declared_input_size(&path)
        .unwrap()
        .expect("test models declare their input size");
    let mut model = model_fed_the_fountain_image(&path, height, width);

    let dir = tempfile::tempdir().unwrap();
    let input_path = dir.path().join("input.f32");
    let bytes: Vec<u8> = model
        .with_input(|input| input.iter().flat_map(|v| v.to_le_bytes()).collect())
        .unwrap();
    std::fs::write(&input_path, bytes).unwrap();
    let status = Command::new(python())
        .arg(root().join("tools/model/ort_run.py"))
        .arg("--model")
        .arg(&path)
        .arg("--input")
        .arg(&input_path)
        .arg("--shape")
        .arg(format!("1,1,{height},{width}"))
        .arg("--out")
        .arg(dir.path())
        .status()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", python().display()));
    assert!(status.success(), "onnxruntime run failed");

    let outputs = model.run().unwrap();
    let layout = model.layout().clone();
    let (ki, _) = layout.keypoints.unwrap();
    let (li, dim, _) = layout.local.unwrap();
    let (gi, _) = layout.global.unwrap();
    let ort = |name: &str| read_f32(&dir.path().join(format!("{name}.f32")));
    let (worst, mean) = column_cosines(outputs.slice(li).unwrap(), &ort("local_descriptors"), dim);
    let agreement = Agreement {
        keypoint_probability_max_diff: max_probability_difference(
            outputs.slice(ki).unwrap(),
            &ort("keypoint_scores"),
        ),
        local_worst_cosine: worst,
        local_mean_cosine: mean,
        global_cosine: cosine(outputs.slice(gi).unwrap(), &ort("global_descriptor")),
    };
    eprintln!(
        "{model_file}: keypoint prob max |diff| {:.2e}, local cosine worst {:.6} mean {:.6}, global cosine {:.6}",
        agreement.keypoint_probability_max_diff,
        agreement.local_worst_cosine,
        agreement.local_mean_cosine,
        agreement.global_cosine
    );
    agreement
}

#[test]
fn fp32_model_agrees_with_onnxruntime() {
    let a = compare_with_onnxruntime("hfnet-test-fp32.onnx");
    assert!(a.keypoint_probability_max_diff < 1e-4);
    assert!(a.local_worst_cosine > 0.999);
    assert!(a.global_cosine > 0.999);
}

#[test]
fn int8_model_agrees_with_onnxruntime_within_quantisation_tolerance() {
    let a = compare_with_onnxruntime("hfnet-test-int8.onnx");
    assert!(a.keypoint_probability_max_diff < 0.05);
    assert!(a.local_mean_cosine > 0.99);
    assert!(a.global_cosine > 0.99);
}

/// An exporter declares one input size, but one file serves every board: the same test model
/// runs at half its declared size (cheap enough for CI under qemu) with outputs shaped for that
/// size and unit descriptors.
#[test]
fn hfnet_runs_at_an_input_size_other_than_the_declared_one() {
    for file in ["hfnet-test-fp32.onnx", "hfnet-test-int8.onnx"] {
        let path = test_model(file);
        let (height, width) = declared_input_size(&path)
            .unwrap()
            .expect("test models declare their input size");
        let (height, width) = (height / 2, width / 2);
        let mut model = model_fed_the_fountain_image(&path, height, width);
        let layout = model.layout().clone();
        assert_eq!((layout.height, layout.width), (height, width), "{file}");
        let outputs = model.run().unwrap();
        let (ki, _) = layout.keypoints.unwrap();
        let (li, dim, stride) = layout.local.unwrap();
        let (gi, global_dim) = layout.global.unwrap();
        let cells = (height / 8) * (width / 8);
        assert_eq!(stride, 8, "{file}");
        assert_eq!(outputs.slice(ki).unwrap().len(), 65 * cells, "{file}");
        let local = outputs.slice(li).unwrap();
        assert_eq!(local.len(), dim * cells, "{file}");
        let column_norm = |i: usize| {
            (0..dim)
                .map(|c| local[c * cells + i].powi(2))
                .sum::<f32>()
                .sqrt()
        };
        assert!(
            (column_norm(0) - 1.0).abs() < 1e-2 && (column_norm(cells - 1) - 1.0).abs() < 1e-2,
            "{file}"
        );
        let global = outputs.slice(gi).unwrap();
        assert_eq!(global.len(), global_dim, "{file}");
        let norm = global.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-3, "{file}: global norm {norm}");
    }
}

/// tract's AMX int8 kernel over-reads its packed panels (see `EXCLUDED_TRACT_KERNELS`), so once
/// the runtime has loaded a model, tract's kernel pool must not offer it on any x86 machine.
#[cfg(target_arch = "x86_64")]
#[test]
fn loading_a_model_keeps_tracts_amx_int8_kernel_out_of_the_pool() {
    use tract_linalg::isa::{Isa, native};
    let path = test_model("hfnet-test-int8.onnx");
    Model::load(
        &path,
        &ModelConfig {
            height: 64,
            width: 64,
            threads: 1,
            ..ModelConfig::default()
        },
    )
    .unwrap();
    if std::env::var_os("TRACT_CPU_ISA").is_some() {
        return; // a deployer's own edit takes precedence, by design
    }
    assert_eq!(
        tract_linalg::knobs::TRACT_CPU_ISA.get().as_deref(),
        Some(hfloc_net::EXCLUDED_TRACT_KERNELS)
    );
    assert!(
        !native().has(Isa::X86_64AmxInt8),
        "tract still offers amx-int8: {:?}",
        native()
    );
}

#[test]
fn operator_profile_times_every_convolution_and_counts_its_multiply_adds() {
    let mut model = model_fed_the_fountain_image(&test_model("hfnet-test-fp32.onnx"), 240, 320);
    let profile = model.profile(2).unwrap();
    assert!(
        profile
            .iter()
            .all(|n| n.best_ms.is_finite() && n.best_ms >= 0.0)
    );
    let mut names: Vec<&str> = profile.iter().map(|n| n.name.as_str()).collect();
    names.sort_unstable();
    names.dedup();
    assert_eq!(names.len(), profile.len(), "one entry per node");
    // The heads' two 3x3 convolutions (96 channels in at width 0.75, 128 out) alone are
    // 2 x 30 x 40 x 9 x 96 x 128 MACs at 320x240; the whole network's count must include them
    // and stay within the architecture's order of magnitude (about 1 G at this size).
    let macs: u64 = profile.iter().map(|n| n.macs).sum();
    assert!(macs > 2 * 30 * 40 * 9 * 96 * 128, "{macs} MACs");
    assert!(macs < 4_000_000_000, "{macs} MACs");
    assert!(
        profile
            .iter()
            .any(|n| n.op.contains("MatMul") && n.macs > 0)
    );
}

/// `path` at `height x width`, fed the fountain image, with hfloc's operators on or off: the
/// outputs, how many nodes of the plan are each depthwise operator, and how many 3x3
/// convolutions run as Winograd tiles, and in how many bands of rows in all.
fn run_with_fusion(
    path: &Path,
    height: usize,
    width: usize,
    fuse: bool,
) -> (Vec<Vec<f32>>, usize, usize, (usize, usize)) {
    let config = ModelConfig {
        height,
        width,
        threads: 1,
        fuse_depthwise: fuse,
    };
    let mut model = model_with_config_fed_the_fountain_image(path, &config);
    let outputs = model.run().unwrap();
    let values = (0..outputs.0.len())
        .map(|i| outputs.slice(i).unwrap().to_vec())
        .collect();
    drop(outputs);
    let profile = model.profile(1).unwrap();
    let count = |op: &str| profile.iter().filter(|n| n.op == op).count();
    (
        values,
        count("hfloc.Depthwise3x3"),
        count("DepthWiseConv"),
        (
            profile
                .iter()
                .filter(|n| n.op == "hfloc.WinogradOutput" && n.name.ends_with("rows0.output"))
                .count(),
            count("hfloc.WinogradOutput"),
        ),
    )
}

/// The shipped student (fp32, and the int8 file whose depthwise convolutions stay f32) runs
/// every depthwise convolution through the fused operator, and its outputs are tract's own to
/// float rounding. fp32 also computes its large blocks in bands of rows (a fused node per band)
/// and its two 128-channel 3x3 head convolutions as Winograd tiles, each in bands too; int8's blocks expand
/// through quantised products, which stay whole, and its quantised heads stay on those.
#[test]
fn fused_depthwise_replaces_every_float_depthwise_convolution_and_keeps_the_outputs() {
    for (file, height, width, banded, heads) in [
        ("hfnet-fp32.onnx", 240, 320, true, 2),
        ("hfnet-int8.onnx", 128, 160, false, 0),
    ] {
        let path = root().join("models").join(file);
        let (fused, ours, tracts, (winograd, bands)) = run_with_fusion(&path, height, width, true);
        let (reference, none, all, (unrewritten, _)) = run_with_fusion(&path, height, width, false);
        let expected = if banded { ours > 17 } else { ours == 17 };
        assert!(
            expected && tracts == 0,
            "{file}: {ours} fused / {tracts} tract depthwise nodes"
        );
        assert!(
            winograd == heads && (bands > heads) == (banded && heads > 0),
            "{file}: {winograd} 3x3 convolutions as Winograd tiles, in {bands} bands"
        );
        assert_eq!(
            (none, all, unrewritten),
            (0, 17, 0),
            "{file}: with fusion off"
        );
        for (got, want) in fused.iter().zip(&reference) {
            let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let worst = got
                .iter()
                .zip(want)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(
                worst <= 1e-4 * scale.max(1.0),
                "{file}: off by {worst} (scale {scale})"
            );
        }
    }
}

/// HF-Net's global head cut off the local outputs' graph: a run that defers it leaves its
/// slot empty, the deferred run gives what a whole run gives, bit for bit, and once only; with
/// hfloc's rewrites off the graph stays one plan.
#[test]
fn the_global_head_runs_on_demand_with_the_whole_runs_values() {
    let path = root().join("models").join("hfnet-fp32.onnx");
    let config = |fuse_depthwise| ModelConfig {
        height: 128,
        width: 160,
        threads: 1,
        fuse_depthwise,
    };
    let mut model = model_with_config_fed_the_fountain_image(&path, &config(true));
    assert!(model.defers_global());
    let (gi, global_dim) = model.layout().global.unwrap();
    let (ki, _) = model.layout().keypoints.unwrap();
    let whole = model.run().unwrap();
    let (whole_global, whole_keypoints) = (
        whole.slice(gi).unwrap().to_vec(),
        whole.slice(ki).unwrap().to_vec(),
    );
    drop(whole);
    assert_eq!(whole_global.len(), global_dim);
    let local = model.run_deferring_global().unwrap();
    assert_eq!(local.slice(gi).unwrap().len(), 0);
    assert_eq!(local.slice(ki).unwrap(), &whole_keypoints[..]);
    drop(local);
    let global = model.run_deferred_global().unwrap().unwrap();
    let values = global.as_plain_ram().unwrap().as_slice::<f32>().unwrap();
    assert_eq!(values, &whole_global[..]);
    assert!(model.run_deferred_global().unwrap().is_none());
    let tracts = model_with_config_fed_the_fountain_image(&path, &config(false));
    assert!(!tracts.defers_global());
}

/// The shipped int8 student through tract alone, decluttered, optionally with every int8
/// convolution and cast on hfloc's kernels (forced on any CPU, so a machine without VNNI runs
/// the portable product), fed a ramp: the outputs and how many convolutions and casts moved.
fn int8_student_outputs(
    height: usize,
    width: usize,
    hfloc_kernels: bool,
) -> (usize, usize, Vec<Vec<f32>>) {
    use tract_onnx::prelude::*;
    let path = root().join("models/hfnet-int8.onnx");
    let mut model = tract_onnx::onnx().model_for_path(&path).unwrap();
    model
        .set_input_fact(0, f32::fact([1, 1, height, width]).into())
        .unwrap();
    for index in 0..model.output_outlets().unwrap().len() {
        model
            .set_output_fact(index, InferenceFact::default())
            .unwrap();
    }
    let mut typed = model.into_typed().unwrap().into_decluttered().unwrap();
    let (convolutions, casts) = if hfloc_kernels {
        (
            hfloc_net::fused::rewrite_quantized_convolutions(&mut typed).unwrap(),
            hfloc_net::fused::fuse_casts(&mut typed).unwrap(),
        )
    } else {
        (0, 0)
    };
    let plan = typed.into_optimized().unwrap().into_runnable().unwrap();
    let pixels: Vec<f32> = (0..height * width)
        .map(|i| ((i % width) as f32 / width as f32 + (i / width) as f32 / height as f32) * 0.5)
        .collect();
    let input = Tensor::from_shape(&[1, 1, height, width], &pixels).unwrap();
    let outputs = plan.run(tvec!(input.into_tvalue())).unwrap();
    let values = outputs
        .iter()
        .map(|o| {
            o.try_as_plain_ram()
                .unwrap()
                .as_slice::<f32>()
                .unwrap()
                .to_vec()
        })
        .collect();
    (convolutions, casts, values)
}

/// hfloc's int8 convolution ([`hfloc_net::fused::QConv`]) and casts compute tract's integers
/// (the casts and the 3x3 convolutions bit for bit; the 1x1 products round a few near-ties the
/// other way, 0.06 % of the keypoint logits at 640x480), so the student's outputs are tract's
/// own to that rounding; and every one of its 39 int8 convolutions (the stem, the 1x1
/// expansions and projections, the heads' 3x3, the global head's projection) moves, on aarch64
/// too, where tract's decluttering puts the expansions' outputs and the projections' inputs
/// channel-last. An off-by-one zero point fails it.
#[test]
fn int8_convolutions_and_casts_on_hflocs_kernels_reproduce_tracts_outputs() {
    let (convolutions, casts, ours) = int8_student_outputs(96, 128, true);
    let (_, _, tracts) = int8_student_outputs(96, 128, false);
    assert_eq!(convolutions, 39);
    assert!(casts >= 27, "{casts} casts");
    let [keypoints, local, global] = &ours[..] else {
        panic!("{} outputs", ours.len())
    };
    let probability = max_probability_difference(keypoints, &tracts[0]);
    let (_, local_mean) = column_cosines(local, &tracts[1], 128);
    let global = cosine(global, &tracts[2]);
    // At 640x480: 0.011, 0.9999985 and 0.9996.
    assert!(
        probability < 0.02,
        "keypoint probability off by {probability}"
    );
    assert!(
        local_mean > 0.99999,
        "local descriptors: mean cosine {local_mean}"
    );
    assert!(global > 0.999, "global descriptor: cosine {global}");
}

/// With two inference threads each [`hfloc_net::fused::QConv`] splits its output channels over
/// tract's pool; the shares compute exactly what one thread does, so the outputs are
/// bit-identical: channel-first products split by output channels, channel-last ones (on
/// aarch64) by pixels. (Without AVX2, VNNI or `sdot`, both runs are tract's own.)
#[test]
fn int8_convolutions_split_over_two_threads_give_the_single_thread_outputs() {
    let path = root().join("models/hfnet-int8.onnx");
    let run = |threads: usize| {
        let config = ModelConfig {
            height: 240,
            width: 320,
            threads,
            ..ModelConfig::default()
        };
        let mut model = model_with_config_fed_the_fountain_image(&path, &config);
        let outputs = model.run().unwrap();
        let values: Vec<Vec<f32>> = (0..outputs.0.len())
            .map(|i| outputs.slice(i).unwrap().to_vec())
            .collect();
        drop(outputs);
        let profile = model.profile(1).unwrap();
        let convolutions = profile.iter().filter(|n| n.op == "hfloc.QConv").count();
        (values, convolutions)
    };
    let (one, one_convolutions) = run(1);
    let (two, two_convolutions) = run(2);
    let expected = if hfloc_net::fused::qkernel::QKernel::has_vector_product() {
        39
    } else {
        0
    };
    assert_eq!((one_convolutions, two_convolutions), (expected, expected));
    for (i, (a, b)) in one.iter().zip(&two).enumerate() {
        let differing = a
            .iter()
            .zip(b)
            .filter(|(x, y)| x.to_bits() != y.to_bits())
            .count();
        assert_eq!(differing, 0, "output {i}: {differing} values differ");
    }
}
