//! The map image: one file, memory-mapped and read in place.
//!
//! A map file is a 64-byte header ([`header`]) followed by an rkyv 0.8 archive of
//! [`MapData`]. [`Map::open`] checks the header, the file length, optionally the payload's
//! xxh3 checksum, the archive's structure (bytecheck) and every index the accessors follow;
//! it never deserialises or copies. [`MapView`] then hands out native slices (`&[u32]`,
//! `&[[f32; 3]]`, `&[f16]`) straight from the mapping. See the crate README for the layout.

mod check;
mod data;
mod error;
pub mod header;
mod view;
mod write;

pub use crate::atomic::temp_file_prefix;
pub use data::{
    ArchivedBuildParams, ArchivedDetectorParams, ArchivedMapCamera, ArchivedMapData,
    ArchivedMapImage, ArchivedObsDescriptors, AsF16Bits, BuildParams, DescriptorEncoding,
    DetectorParams, MAX_PAYLOAD_LEN, MapCamera, MapData, MapImage, NO_STAND_IN, ObsDescriptors,
};
pub use error::MapError;
pub use header::Header;
pub use view::{DescriptorRows, Map, MapStats, MapView, ObservationsView, OpenOptions};
pub use write::write_map;
