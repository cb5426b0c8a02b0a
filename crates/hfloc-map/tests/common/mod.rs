//! Helpers shared by the integration tests.
#![allow(dead_code, clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use hfloc_map::map::header::{HEADER_LEN, Header};
use hfloc_map::map::{MapData, write_map};
use hfloc_map::synthetic::{SyntheticSpec, synthetic_map};
use rkyv::util::AlignedVec;

/// A small valid map file in a fresh temporary directory.
pub fn small_map_file() -> (tempfile::TempDir, PathBuf, MapData) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("small.hfmap");
    let data = synthetic_map(&SyntheticSpec::small());
    write_map(&path, &data).unwrap();
    (dir, path, data)
}

/// A complete, correctly checksummed file for `data`, bypassing `MapData::validate`, so tests
/// can make archives that are structurally sound but violate the map's own invariants.
pub fn unchecked_file_bytes(data: &MapData) -> Vec<u8> {
    let payload = rkyv::to_bytes::<rkyv::rancor::Error>(data).unwrap();
    let header = Header::for_payload(payload.len() as u64, xxhash_rust::xxh3::xxh3_64(&payload));
    let mut file = header.encode().to_vec();
    file.extend_from_slice(&payload);
    file
}

/// Copies file bytes into a buffer whose payload is aligned as a mapping's would be.
pub fn aligned(bytes: &[u8]) -> AlignedVec<16> {
    let mut out = AlignedVec::<16>::with_capacity(bytes.len());
    out.extend_from_slice(bytes);
    out
}

/// Rewrites the payload checksum after the test edited the payload, so the edit reaches the
/// structural checks.
pub fn fix_checksum(file: &mut [u8]) {
    let hash = xxhash_rust::xxh3::xxh3_64(&file[HEADER_LEN..]);
    file[32..40].copy_from_slice(&hash.to_le_bytes());
}

pub fn write_bytes(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}
