//! The fixed 64-byte little-endian header in front of the rkyv payload.
//!
//! | offset | size | field |
//! |---|---|---|
//! | 0 | 8 | magic `HFLOCMAP` |
//! | 8 | 4 | format version (`u32`, currently 2) |
//! | 12 | 4 | flags (`u32`, none defined: must be 0) |
//! | 16 | 8 | payload offset (`u64`, = 64) |
//! | 24 | 8 | payload length (`u64`) |
//! | 32 | 8 | xxh3-64 of the payload bytes (`u64`) |
//! | 40 | 24 | reserved, zero |
//!
//! The header is one cache line and the payload starts 64-byte aligned, so with a page-aligned
//! mapping every archived field is at least as aligned as its native type.

use super::MapError;

/// First eight bytes of every map file.
pub const MAGIC: [u8; 8] = *b"HFLOCMAP";
/// The only format version this build reads and writes. 2 records every extractor setting
/// (both models' input sizes and hashes, the detector); 3 adds the exposure normalisation to
/// the detector's; 4 the observations' stand-in images. An older map must be rebuilt.
pub const FORMAT_VERSION: u32 = 4;
/// Header flags this build understands (none yet).
pub const KNOWN_FLAGS: u32 = 0;
/// Header size; also where the payload starts.
pub const HEADER_LEN: usize = 64;
/// Alignment the payload needs in memory (the archive's largest field alignment is 8; 16 leaves
/// room for SIMD-friendly loads). Mappings are page aligned, so files always satisfy it.
pub const PAYLOAD_ALIGN: usize = 16;
/// Bytes 40..64 are reserved and must be zero.
const RESERVED: std::ops::Range<usize> = 40..HEADER_LEN;

/// The decoded header of a map file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    pub version: u32,
    pub flags: u32,
    pub payload_offset: u64,
    pub payload_len: u64,
    pub payload_xxh3: u64,
}

impl Header {
    /// The header for a payload of `payload_len` bytes hashing to `payload_xxh3`.
    pub fn for_payload(payload_len: u64, payload_xxh3: u64) -> Self {
        Header {
            version: FORMAT_VERSION,
            flags: 0,
            payload_offset: HEADER_LEN as u64,
            payload_len,
            payload_xxh3,
        }
    }

    /// The 64 bytes written at the start of the file.
    pub fn encode(&self) -> [u8; HEADER_LEN] {
        let mut out = [0u8; HEADER_LEN];
        out[0..8].copy_from_slice(&MAGIC);
        out[8..12].copy_from_slice(&self.version.to_le_bytes());
        out[12..16].copy_from_slice(&self.flags.to_le_bytes());
        out[16..24].copy_from_slice(&self.payload_offset.to_le_bytes());
        out[24..32].copy_from_slice(&self.payload_len.to_le_bytes());
        out[32..40].copy_from_slice(&self.payload_xxh3.to_le_bytes());
        out
    }

    /// Decodes and checks the header of a file whose full contents are `file` (only the first
    /// 64 bytes are read, plus the length). Checks run from the most to the least telling:
    /// magic, size of the header, version, flags, reserved bytes, payload offset, file length.
    pub fn decode(file: &[u8]) -> Result<Header, MapError> {
        let magic_len = file.len().min(MAGIC.len());
        if file[..magic_len] != MAGIC[..magic_len] {
            return Err(MapError::WrongMagic {
                found: file[..magic_len].to_vec(),
            });
        }
        let Some(bytes) = file.get(..HEADER_LEN) else {
            return Err(MapError::Truncated {
                expected: HEADER_LEN as u64,
                actual: file.len() as u64,
            });
        };
        let u32_at = |at: usize| {
            let mut b = [0u8; 4];
            b.copy_from_slice(&bytes[at..at + 4]);
            u32::from_le_bytes(b)
        };
        let u64_at = |at: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&bytes[at..at + 8]);
            u64::from_le_bytes(b)
        };
        let header = Header {
            version: u32_at(8),
            flags: u32_at(12),
            payload_offset: u64_at(16),
            payload_len: u64_at(24),
            payload_xxh3: u64_at(32),
        };
        if header.version != FORMAT_VERSION {
            return Err(MapError::UnsupportedVersion {
                found: header.version,
                supported: FORMAT_VERSION,
            });
        }
        if header.flags & !KNOWN_FLAGS != 0 {
            return Err(MapError::UnsupportedFlags {
                found: header.flags,
                known: KNOWN_FLAGS,
            });
        }
        if let Some(offset) = RESERVED.clone().find(|&i| bytes[i] != 0) {
            return Err(MapError::ReservedNotZero {
                offset,
                value: bytes[offset],
            });
        }
        if header.payload_offset != HEADER_LEN as u64 {
            return Err(MapError::BadPayloadOffset {
                found: header.payload_offset,
                expected: HEADER_LEN as u64,
            });
        }
        let expected = header.payload_offset.saturating_add(header.payload_len);
        let actual = file.len() as u64;
        if actual < expected {
            return Err(MapError::Truncated { expected, actual });
        }
        if actual > expected {
            return Err(MapError::TrailingBytes { expected, actual });
        }
        Ok(header)
    }

    /// Total file length this header describes.
    pub fn file_len(&self) -> u64 {
        self.payload_offset + self.payload_len
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    #[test]
    fn header_round_trips_through_its_encoding() {
        let header = Header::for_payload(5, 0x1234_5678_9abc_def0);
        let mut file = header.encode().to_vec();
        file.extend_from_slice(&[1, 2, 3, 4, 5]);
        assert_eq!(Header::decode(&file).ok(), Some(header));
    }

    #[test]
    fn short_prefix_of_the_magic_is_truncated_not_wrong_magic() {
        assert!(matches!(
            Header::decode(b"HFLOC"),
            Err(MapError::Truncated {
                expected: 64,
                actual: 5
            })
        ));
        assert!(matches!(
            Header::decode(b"PK\x03"),
            Err(MapError::WrongMagic { .. })
        ));
        assert!(matches!(
            Header::decode(b""),
            Err(MapError::Truncated { actual: 0, .. })
        ));
    }

    #[test]
    fn nonzero_reserved_byte_is_refused() {
        let mut file = Header::for_payload(0, 0).encode().to_vec();
        file[50] = 7;
        assert!(matches!(
            Header::decode(&file),
            Err(MapError::ReservedNotZero {
                offset: 50,
                value: 7
            })
        ));
    }

    #[test]
    fn unknown_flags_are_refused() {
        let mut file = Header::for_payload(0, 0).encode().to_vec();
        file[12] = 1;
        assert!(matches!(
            Header::decode(&file),
            Err(MapError::UnsupportedFlags { found: 1, .. })
        ));
    }

    #[test]
    fn payload_offset_other_than_header_length_is_refused() {
        let mut header = Header::for_payload(0, 0);
        header.payload_offset = 128;
        let file = header.encode();
        assert!(matches!(
            Header::decode(&file),
            Err(MapError::BadPayloadOffset {
                found: 128,
                expected: 64
            })
        ));
    }

    #[test]
    fn huge_payload_length_does_not_overflow() {
        let file = Header::for_payload(u64::MAX, 0).encode();
        assert!(matches!(
            Header::decode(&file),
            Err(MapError::Truncated {
                expected: u64::MAX,
                actual: 64
            })
        ));
    }
}
