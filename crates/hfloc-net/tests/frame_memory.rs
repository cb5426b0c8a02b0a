//! What one frame of the shipped student holds in the frame arena. A test binary of its own: the
//! arena is the process's global allocator and its peak is per process.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use hfloc_net::arena::{self, FrameArena};
use hfloc_net::{Model, ModelConfig};

#[global_allocator]
static ALLOCATOR: FrameArena = FrameArena::new();

/// The banded blocks exist so that the student's largest activations, the expansions at
/// stride 2 (layer 2's is 96 channels at half the input size), are only ever a band at a time.
/// That needs each band to run from its slice to its projection before the next band starts;
/// tract's default plan order ran the bands breadth-first instead, every band's expansion alive
/// at once (19.6 MiB at 640x480 against 10.1 MiB depth-first).
#[test]
fn banded_blocks_run_band_after_band_so_a_frame_holds_under_half_the_largest_expansion() {
    let (height, width) = (480, 640);
    assert!(arena::reserve(256 << 20));
    let path = hfloc_testkit::manifest_dir!().join("../../models/hfnet-fp32.onnx");
    let config = ModelConfig {
        height,
        width,
        threads: 1,
        fuse_depthwise: true,
    };
    let mut model = Model::load(&path, &config).unwrap();
    model.with_input(|pixels| pixels.fill(0.5)).unwrap();
    drop(model.run().unwrap());

    let peak = arena::region_stats().peak_live;
    let layer_2_expansion = 96 * (height / 2) * (width / 2) * size_of::<f32>();
    assert!(
        peak < layer_2_expansion / 2,
        "a frame held {:.1} MiB at once, layer 2's whole expansion is {:.1} MiB",
        peak as f64 / f64::from(1 << 20),
        layer_2_expansion as f64 / f64::from(1 << 20)
    );
}
