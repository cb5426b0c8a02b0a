//! Opening a map costs memory for its index arrays, not its size: a map several times larger
//! than the budget is opened (checksum off, as on the device) and a few images' observations
//! are read in a fresh child process, whose resident set is then measured.
//!
//! Resident memory is measured (VmRSS) rather than capped: `ulimit -v` / `prlimit --as` limit
//! address space, which a large mapping exceeds before a single page is touched.
#![allow(clippy::unwrap_used, clippy::panic)]

use std::process::Command;
use std::time::Instant;

use hfloc_map::map::{DescriptorEncoding, DescriptorRows, Map, OpenOptions, write_map};
use hfloc_map::synthetic::{SyntheticSpec, synthetic_map};

const PROBE_ENV: &str = "HFLOC_MAP_RSS_PROBE";
/// The map is 8× this budget; the child must stay well inside it.
const RSS_BUDGET: u64 = 32 << 20;
const MAP_BYTES: u64 = 8 * RSS_BUDGET;
/// Images whose observations the child reads, like one place of a few covisible frames.
const PLACE: [usize; 5] = [17, 18, 19, 20, 300];

fn vm_rss_bytes() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = status.lines().find(|l| l.starts_with("VmRSS:")).unwrap();
    let kib: u64 = line.split_whitespace().nth(1).unwrap().parse().unwrap();
    kib * 1024
}

#[test]
fn reading_a_few_images_of_a_large_map_keeps_resident_memory_small() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("large.hfmap");
    {
        let data = synthetic_map(&SyntheticSpec::hfnet_sized(
            MAP_BYTES,
            DescriptorEncoding::F16,
        ));
        write_map(&path, &data).unwrap();
    }
    let file_len = std::fs::metadata(&path).unwrap().len();
    assert!(
        file_len >= MAP_BYTES * 9 / 10,
        "map is only {file_len} bytes"
    );

    // Under an emulator (tools/test-aarch64.sh sets HFLOC_TEST_RUNNER to the qemu command) the
    // child must go through it too: without binfmt_misc the kernel cannot exec a foreign binary.
    let runner = std::env::var("HFLOC_TEST_RUNNER").unwrap_or_default();
    let mut runner = runner.split_whitespace();
    let mut command = match runner.next() {
        Some(program) => {
            let mut command = Command::new(program);
            command.args(runner).arg(std::env::current_exe().unwrap());
            command
        }
        None => Command::new(std::env::current_exe().unwrap()),
    };
    let output = command
        .args([
            "rss_probe_child",
            "--exact",
            "--ignored",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(PROBE_ENV, &path)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "child failed:\n{stderr}");
    let report = stderr
        .lines()
        .find(|l| l.starts_with("RSS_PROBE"))
        .unwrap_or_else(|| {
            panic!("child printed no RSS_PROBE line:\n{stderr}");
        });
    let value = |key: &str| -> u64 {
        report
            .split_whitespace()
            .find_map(|kv| kv.strip_prefix(key).and_then(|v| v.strip_prefix('=')))
            .unwrap()
            .parse()
            .unwrap()
    };
    let (before, after_open, after_read) =
        (value("before"), value("after_open"), value("after_read"));
    eprintln!(
        "map {:.1} MiB: RSS before open {:.1} MiB, after open {:.1} MiB, after reading {} images {:.1} MiB; \
         full-checksum open afterwards {:.1} MiB; open took {} us without checksum, {} us with",
        file_len as f64 / 1048576.0,
        before as f64 / 1048576.0,
        after_open as f64 / 1048576.0,
        PLACE.len(),
        after_read as f64 / 1048576.0,
        value("after_checksum_open") as f64 / 1048576.0,
        value("open_us"),
        value("checksum_open_us"),
    );
    let growth = after_read.saturating_sub(before);
    assert!(
        growth < RSS_BUDGET,
        "opening and reading {} images grew RSS by {growth} bytes, budget {RSS_BUDGET} (file {file_len})",
        PLACE.len()
    );
}

/// Runs only as the child of the test above (which sets the environment variable).
#[test]
#[ignore = "helper process of reading_a_few_images_of_a_large_map_keeps_resident_memory_small"]
fn rss_probe_child() {
    let Some(path) = std::env::var_os(PROBE_ENV) else {
        return;
    };
    let before = vm_rss_bytes();
    let start = Instant::now();
    let map = Map::open_with(
        &path,
        OpenOptions {
            verify_checksum: false,
        },
    )
    .unwrap();
    let open_us = start.elapsed().as_micros();
    let after_open = vm_rss_bytes();

    let view = map.view();
    let mut checksum = 0f64;
    for &image in &PLACE {
        let obs = view.image_observations(image).unwrap();
        checksum += obs
            .xy
            .iter()
            .map(|xy| f64::from(xy[0] + xy[1]))
            .sum::<f64>();
        checksum += obs
            .points
            .iter()
            .map(|&p| f64::from(view.points_xyz()[p as usize][2]))
            .sum::<f64>();
        if let DescriptorRows::F16(desc) = obs.desc {
            checksum += desc.iter().map(|v| f64::from(v.to_f32())).sum::<f64>();
        }
        checksum += view
            .global_descriptor(image)
            .unwrap()
            .iter()
            .map(|v| f64::from(v.to_f32()))
            .sum::<f64>();
    }
    let after_read = vm_rss_bytes();
    drop(map);

    let start = Instant::now();
    let verified = Map::open(&path).unwrap();
    let checksum_open_us = start.elapsed().as_micros();
    let after_checksum_open = vm_rss_bytes();
    drop(verified);
    eprintln!(
        "RSS_PROBE before={before} after_open={after_open} after_read={after_read} \
         after_checksum_open={after_checksum_open} open_us={open_us} \
         checksum_open_us={checksum_open_us} sum={checksum}"
    );
}
