//! hfloc-map: the map image format and COLMAP model readers.
//!
//! - [`colmap`] reads COLMAP sparse models (text and binary) for the host-side map compiler.
//! - [`map`] is the on-device map file: written once by the compiler ([`map::write_map`]),
//!   memory-mapped and validated in place on the device ([`map::Map::open`]), with no
//!   deserialisation, so opening a multi-GB map costs a validation pass and resident memory
//!   follows what the localizer reads.
//! - [`atomic`] is the workspace's one atomic file writer (temp file, fsync, rename, fsync dir).
//! - [`synthetic`] builds deterministic synthetic maps for tests, fuzz seeds and benchmarks.

// The archive is little-endian and read in place as native slices; a big-endian reader would
// need a byte-swapping copy, which this crate deliberately does not have.
#[cfg(target_endian = "big")]
compile_error!(
    "hfloc-map reads little-endian map files in place and supports only little-endian targets"
);

pub mod atomic;
pub mod colmap;
pub mod map;
pub mod synthetic;

pub use colmap::{
    ColmapCamera, ColmapError, ColmapImage, ColmapModel, ColmapPoint3D, read_model, read_name_list,
};
pub use map::{Map, MapData, MapError, MapView, OpenOptions, write_map};

/// The hash a map records for a model file ([`map::BuildParams::model_xxh3`]): xxh3-64 of its
/// bytes. One function, so `hfmap build` and the device compare the same number.
pub fn model_file_xxh3(path: impl AsRef<std::path::Path>) -> Result<u64, MapError> {
    use std::io::Read;
    let path = path.as_ref();
    let io = |source| MapError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut file = std::fs::File::open(path).map_err(io)?;
    let mut hasher = xxhash_rust::xxh3::Xxh3Default::new();
    let mut buffer = vec![0u8; 1 << 20];
    loop {
        let n = file.read(&mut buffer).map_err(io)?;
        if n == 0 {
            return Ok(hasher.digest());
        }
        hasher.update(&buffer[..n]);
    }
}
