use std::path::PathBuf;

/// Why a map file was refused (on open) or could not be written.
///
/// Each kind of damage has its own variant so tools and tests can tell a cut download
/// ([`MapError::Truncated`]) from bit rot ([`MapError::ChecksumMismatch`]) from a file built by
/// a newer compiler ([`MapError::UnsupportedVersion`]). Errors from [`crate::map::Map::open`]
/// other than [`MapError::Io`] do not repeat the path: the caller knows which file it opened.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("not an hfloc map: file starts with {found:?}, expected \"HFLOCMAP\"")]
    WrongMagic { found: Vec<u8> },
    #[error(
        "map format version {found} is not supported (this build reads version {supported}); rebuild the map with this version's `hfmap build`"
    )]
    UnsupportedVersion { found: u32, supported: u32 },
    #[error("map header flags {found:#010x} are not supported (this build knows {known:#010x})")]
    UnsupportedFlags { found: u32, known: u32 },
    #[error("map header reserved byte {offset} is {value:#04x}, must be zero")]
    ReservedNotZero { offset: usize, value: u8 },
    #[error("map payload offset is {found}, this version requires {expected}")]
    BadPayloadOffset { found: u64, expected: u64 },
    #[error("map file is truncated: header promises {expected} bytes, file has {actual}")]
    Truncated { expected: u64, actual: u64 },
    #[error("map file has {actual} bytes but its header accounts for only {expected}")]
    TrailingBytes { expected: u64, actual: u64 },
    #[error(
        "map payload checksum mismatch: header says {stored:#018x}, payload hashes to {computed:#018x}"
    )]
    ChecksumMismatch { stored: u64, computed: u64 },
    #[error("map payload at address {address:#x} is not {required}-byte aligned")]
    Misaligned { address: usize, required: usize },
    #[error("map archive is invalid: {message}")]
    ArchiveInvalid { message: String },
    #[error("{array}[{position}] = {index} is out of range: {target} has {len} entries")]
    IndexOutOfRange {
        array: &'static str,
        position: u64,
        index: u64,
        target: &'static str,
        len: u64,
    },
    #[error("{what} has {actual} entries, expected {expected} ({why})")]
    InconsistentLengths {
        what: &'static str,
        expected: u64,
        actual: u64,
        why: &'static str,
    },
    #[error("{array} must be {order}, but entry {position} is {value} after {previous}")]
    NotSorted {
        array: &'static str,
        order: &'static str,
        position: u64,
        previous: u64,
        value: u64,
    },
    #[error(
        "observations of image {image} start at {start}, expected {expected}: observations must be grouped contiguously by image, in image order"
    )]
    ObservationsNotGrouped {
        image: u64,
        start: u64,
        expected: u64,
    },
    #[error("map parameter {name} = {value} is invalid: {why}")]
    InvalidParameter {
        name: &'static str,
        value: String,
        why: &'static str,
    },
    #[error("invalid map data: {what}")]
    InvalidData { what: String },
    #[error(
        "map payload would take about {estimated} bytes; this format (32-bit relative pointers) holds at most {max}"
    )]
    TooLarge { estimated: u64, max: u64 },
    #[error("serialising the map failed: {message}")]
    Serialize { message: String },
}

impl From<crate::atomic::AtomicWriteError> for MapError {
    fn from(error: crate::atomic::AtomicWriteError) -> Self {
        MapError::Io {
            path: error.path,
            source: error.source,
        }
    }
}
