//! Opening a map, for synthetic HF-Net-sized maps (256-d f16 descriptors, 500 observations
//! per image, 4096-d global descriptors reduced to 1024; below 64 MB, where that 16 MB PCA
//! basis would be most of the file, 1024-d reduced to 64) of 1 MB, 16 MB and 64 MB, plus 256 MB and
//! 1 GB with `HFLOC_BENCH_LARGE=1`. The page
//! cache is warm (the file was just written), which is the cost of every boot after the
//! first; a cold first read is bounded by the storage's sequential bandwidth instead.
//!
//! The parts are measured separately:
//! - `mmap`: open(2) + mmap(2) alone;
//! - `validate` / `validate_checksum`: `MapView::from_bytes` on the file already in memory,
//!   i.e. header, bytecheck and index checks (the part that touches pages), then the same
//!   plus the payload's xxh3;
//! - `open` / `open_checksum`: `Map::open_with` as the device calls it, everything together.

use std::fs::File;
use std::path::Path;
use std::time::Duration;

use criterion::{
    BenchmarkGroup, BenchmarkId, Criterion, SamplingMode, Throughput, criterion_group,
    criterion_main, measurement::WallTime,
};
use hfloc_benches as support;
use hfloc_map::map::{DescriptorEncoding, Map, MapView, OpenOptions, write_map};
use hfloc_map::synthetic::{SyntheticSpec, synthetic_map};
use memmap2::Mmap;

const DEFAULT_MB: &[u64] = &[1, 16, 64];
const LARGE_MB: &[u64] = &[256, 1024];
const PAYLOAD_ALIGN: usize = 16;

/// The file's bytes in a buffer whose payload (at offset 64) is 16-byte aligned, as
/// `MapView::from_bytes` requires.
struct AlignedCopy {
    buffer: Vec<u8>,
    offset: usize,
    len: usize,
}

impl AlignedCopy {
    fn read(path: &Path) -> Result<Self, support::FixtureError> {
        let bytes = std::fs::read(path).map_err(|source| support::FixtureError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut buffer = vec![0u8; bytes.len() + PAYLOAD_ALIGN];
        let offset = buffer.as_ptr().align_offset(PAYLOAD_ALIGN);
        buffer[offset..offset + bytes.len()].copy_from_slice(&bytes);
        Ok(Self {
            buffer,
            offset,
            len: bytes.len(),
        })
    }

    fn bytes(&self) -> &[u8] {
        &self.buffer[self.offset..self.offset + self.len]
    }
}

/// A spec whose file is about `bytes` long.
fn spec_of_size(bytes: u64) -> SyntheticSpec {
    let (global, reduced) = if bytes >= 64 << 20 {
        (4096u32, 1024u32)
    } else {
        (1024, 64)
    };
    let pca_bytes = u64::from(global) * u64::from(reduced) * 4;
    SyntheticSpec {
        global_desc_dim: global,
        reduced_global_dim: reduced,
        ..SyntheticSpec::hfnet_sized(bytes.saturating_sub(pca_bytes), DescriptorEncoding::F16)
    }
}

fn mmap_only(path: &Path) -> std::io::Result<usize> {
    let file = File::open(path)?;
    // SAFETY: read-only private mapping of a file this process wrote and nobody modifies
    // while the bench runs; only its length is read.
    let mapping = unsafe { Mmap::map(&file) }?;
    Ok(mapping.len())
}

fn bench_size(
    group: &mut BenchmarkGroup<'_, WallTime>,
    dir: &Path,
    mb: u64,
) -> Result<(), support::FixtureError> {
    let path = dir.join(format!("synthetic-{mb}MB.hfmap"));
    write_map(&path, &synthetic_map(&spec_of_size(mb << 20)))?;
    let len = std::fs::metadata(&path)
        .map_err(|source| support::FixtureError::Io {
            path: path.clone(),
            source,
        })?
        .len();
    let copy = AlignedCopy::read(&path)?;
    let label = format!("{mb}MB");
    if support::measuring() {
        eprintln!(
            "map_open/{label}: file of {:.1} MiB",
            len as f64 / 1048576.0
        );
    }
    let quick = OpenOptions {
        verify_checksum: false,
    };
    let full = OpenOptions {
        verify_checksum: true,
    };
    // Fail here, not inside the timing loop.
    MapView::from_bytes(copy.bytes(), full)?;
    Map::open_with(&path, full)?;
    mmap_only(&path).map_err(|source| support::FixtureError::Io {
        path: path.clone(),
        source,
    })?;

    group.throughput(Throughput::Bytes(len));
    group.bench_function(BenchmarkId::new("mmap", &label), |b| {
        b.iter(|| mmap_only(&path))
    });
    group.bench_function(BenchmarkId::new("validate", &label), |b| {
        b.iter(|| MapView::from_bytes(copy.bytes(), quick).is_ok())
    });
    group.bench_function(BenchmarkId::new("validate_checksum", &label), |b| {
        b.iter(|| MapView::from_bytes(copy.bytes(), full).is_ok())
    });
    group.bench_function(BenchmarkId::new("open", &label), |b| {
        b.iter(|| Map::open_with(&path, quick))
    });
    group.bench_function(BenchmarkId::new("open_checksum", &label), |b| {
        b.iter(|| Map::open_with(&path, full))
    });
    Ok(())
}

fn map_open(c: &mut Criterion) {
    let dir = match tempfile::tempdir() {
        Ok(d) => d,
        Err(e) => return support::skip("map_open", e),
    };
    let mut sizes: Vec<u64> = support::sizes(DEFAULT_MB).to_vec();
    if support::measuring() && support::large() {
        sizes.extend_from_slice(LARGE_MB);
    } else if support::measuring() {
        support::skip("map_open/256MB, 1024MB", "set HFLOC_BENCH_LARGE=1");
    }
    let mut group = c.benchmark_group("map_open");
    for mb in sizes {
        if mb >= 256 {
            group
                .sampling_mode(SamplingMode::Flat)
                .measurement_time(Duration::from_secs(5));
        }
        if let Err(e) = bench_size(&mut group, dir.path(), mb) {
            support::skip(&format!("map_open/{mb}MB"), e);
        }
        // Each size's file is deleted before the next is written: 1 GB maps add up.
        let _ = std::fs::remove_file(dir.path().join(format!("synthetic-{mb}MB.hfmap")));
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = support::criterion();
    targets = map_open
}
criterion_main!(benches);
