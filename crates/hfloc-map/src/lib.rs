//! hfloc-map: the map image format and COLMAP model readers.
//!
//! - [`colmap`] reads COLMAP sparse models (text and binary) for the host-side map compiler.
//! - [`map`] is the on-device map file: written once by the compiler ([`map::write_map`]),
//!   memory-mapped and validated in place on the device ([`map::Map::open`]), with no
//!   deserialisation, so opening a multi-GB map costs a validation pass and resident memory
//!   follows what the localizer reads.
//! - [`synthetic`] builds deterministic synthetic maps for tests, fuzz seeds and benchmarks.

// The archive is little-endian and read in place as native slices; a big-endian reader would
// need a byte-swapping copy, which this crate deliberately does not have.
#[cfg(target_endian = "big")]
compile_error!(
    "hfloc-map reads little-endian map files in place and supports only little-endian targets"
);

pub mod colmap;
pub mod map;
pub mod synthetic;

pub use colmap::{
    ColmapCamera, ColmapError, ColmapImage, ColmapModel, ColmapPoint3D, read_model, read_name_list,
};
pub use map::{Map, MapData, MapError, MapView, OpenOptions, write_map};
