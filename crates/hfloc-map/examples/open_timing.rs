//! Measures map open time (with and without the checksum) and resident-memory growth per
//! image read, on synthetic maps written to a temporary directory.
//!
//! `cargo run --release -p hfloc-map --example open_timing -- [large_MiB]` (default 256).
//! Numbers are with a warm page cache: the file was just written.

use std::time::{Duration, Instant};

use hfloc_map::map::{DescriptorEncoding, Map, OpenOptions, write_map};
use hfloc_map::synthetic::{SyntheticSpec, synthetic_map};

fn vm_rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse().ok()))
        })
        .unwrap_or(0)
}

fn median_open(
    path: &std::path::Path,
    options: OpenOptions,
    runs: usize,
) -> Result<Duration, String> {
    let mut times = Vec::with_capacity(runs);
    for _ in 0..runs {
        let start = Instant::now();
        let map = Map::open_with(path, options).map_err(|e| e.to_string())?;
        times.push(start.elapsed());
        drop(map);
    }
    times.sort();
    Ok(times[runs / 2])
}

fn main() -> Result<(), String> {
    let large_mib: u64 = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(256);
    let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
    let specs = [
        ("small", SyntheticSpec::small()),
        (
            "large-f16",
            SyntheticSpec::hfnet_sized(large_mib << 20, DescriptorEncoding::F16),
        ),
        (
            "large-i8",
            SyntheticSpec::hfnet_sized(large_mib << 20, DescriptorEncoding::I8),
        ),
    ];
    for (name, spec) in specs {
        let path = dir.path().join(format!("{name}.hfmap"));
        let start = Instant::now();
        write_map(&path, &synthetic_map(&spec)).map_err(|e| e.to_string())?;
        let write_time = start.elapsed();
        let len = std::fs::metadata(&path).map_err(|e| e.to_string())?.len();
        let runs = if len < 1 << 20 { 101 } else { 11 };
        let fast = median_open(
            &path,
            OpenOptions {
                verify_checksum: false,
            },
            runs,
        )?;
        let full = median_open(
            &path,
            OpenOptions {
                verify_checksum: true,
            },
            runs,
        )?;
        eprintln!(
            "{name}: {:.2} MiB ({} images, {} points, {} obs); write {:.0} ms; open {:.1} us without checksum, {:.1} us with (median of {runs})",
            len as f64 / 1048576.0,
            spec.n_images,
            spec.n_points,
            spec.n_images as u64 * spec.obs_per_image.min(spec.n_points) as u64,
            write_time.as_secs_f64() * 1e3,
            fast.as_secs_f64() * 1e6,
            full.as_secs_f64() * 1e6,
        );

        let before = vm_rss_kib();
        let map = Map::open_with(
            &path,
            OpenOptions {
                verify_checksum: false,
            },
        )
        .map_err(|e| e.to_string())?;
        let after_open = vm_rss_kib();
        let view = map.view();
        let mut deltas = Vec::new();
        let mut sum = 0f32;
        for image in (0..view.n_images())
            .step_by((view.n_images() / 5).max(1))
            .take(5)
        {
            let rss = vm_rss_kib();
            if let Some(obs) = view.image_observations(image) {
                sum += obs.xy.iter().map(|xy| xy[0]).sum::<f32>();
                sum += match obs.desc {
                    hfloc_map::map::DescriptorRows::F16(d) => {
                        d.iter().map(|v| v.to_f32()).sum::<f32>()
                    }
                    hfloc_map::map::DescriptorRows::I8 { data, scale } => {
                        data.iter().map(|&v| f32::from(v) * scale).sum::<f32>()
                    }
                };
            }
            deltas.push(vm_rss_kib() - rss);
        }
        eprintln!(
            "  RSS: open +{} KiB; per image read +{deltas:?} KiB (image payload {} KiB) [{sum:.1}]",
            after_open - before,
            (spec.obs_per_image.min(spec.n_points) as usize
                * (spec.local_desc_dim as usize * spec.encoding.bytes_per_component() + 12))
                / 1024,
        );
    }
    Ok(())
}
