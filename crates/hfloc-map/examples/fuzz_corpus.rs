//! Writes seed inputs for the `validate` fuzz target: small but real-looking maps in both
//! descriptor encodings, one without points, and a tiny one the fuzzer can mutate quickly.
//!
//! `cargo run -p hfloc-map --example fuzz_corpus [-- OUT_DIR]`
//! (default `crates/hfloc-map/fuzz/corpus/validate`).

use std::path::PathBuf;

use hfloc_map::map::{DescriptorEncoding, write_map};
use hfloc_map::synthetic::{SyntheticSpec, synthetic_map};

fn main() -> Result<(), String> {
    let out = std::env::args()
        .nth(1)
        .map(PathBuf::from)
        .unwrap_or_else(|| hfloc_testkit::manifest_dir!().join("fuzz/corpus/validate"));
    std::fs::create_dir_all(&out).map_err(|e| format!("{}: {e}", out.display()))?;
    let tiny = SyntheticSpec {
        n_images: 3,
        obs_per_image: 4,
        n_points: 6,
        local_desc_dim: 4,
        global_desc_dim: 8,
        reduced_global_dim: 2,
        encoding: DescriptorEncoding::F16,
        seed: 3,
    };
    let seeds = [
        ("tiny-f16", tiny),
        (
            "tiny-i8",
            SyntheticSpec {
                encoding: DescriptorEncoding::I8,
                seed: 4,
                ..tiny
            },
        ),
        (
            "tiny-no-points",
            SyntheticSpec {
                n_points: 0,
                ..tiny
            },
        ),
        ("small-f16", SyntheticSpec::small()),
        (
            "small-i8",
            SyntheticSpec {
                encoding: DescriptorEncoding::I8,
                ..SyntheticSpec::small()
            },
        ),
    ];
    for (name, spec) in seeds {
        let path = out.join(format!("{name}.hfmap"));
        write_map(&path, &synthetic_map(&spec)).map_err(|e| format!("{}: {e}", path.display()))?;
        let len = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
        eprintln!("wrote {} ({len} bytes)", path.display());
    }
    Ok(())
}
