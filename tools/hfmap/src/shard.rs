//! The files between the stages of a sharded build: one small versioned binary file per
//! shard, written atomically (`hfloc_map::atomic`), with a fixed header that says what the
//! shard was made from, so a stage refuses a file of another run by name and field, and a
//! rerun recognises a complete shard.
//!
//! Layout, little-endian (64-byte header, then the payload):
//!
//! | bytes | field |
//! |---|---|
//! | 8 | magic `HFMSHARD` |
//! | 4 | format version ([`FORMAT_VERSION`]) |
//! | 4 | kind: 1 features, 2 pairs, 3 matches |
//! | 8 | xxh3 of the model file(s) |
//! | 8 | xxh3 of the settings the stage depends on |
//! | 8 | xxh3 of the input: the shard's image list (features), the whole image list (pairs), the pair list (matches) |
//! | 4 + 4 | shard index and count |
//! | 8 | payload length |
//! | 8 | payload xxh3 (a truncated or damaged file is refused, never half read) |
//!
//! Payloads are flat sequences of u32/u64/f32/f64 fields ([`encode_features`],
//! [`encode_pairs`], [`encode_matches`]); f32 and f64 values are stored bit for bit, so a
//! sharded build sees exactly the numbers the one-process build keeps in memory.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use hfloc_map::atomic::AtomicFile;
use xxhash_rust::xxh3::xxh3_64;

use crate::error::BuildError;
use crate::extract::{Extraction, FeatureSet, ImageFeatures};
use crate::pairs::ImagePair;
use crate::verify::{PairMatches, TwoViewMatch};

pub const MAGIC: [u8; 8] = *b"HFMSHARD";
pub const FORMAT_VERSION: u32 = 1;
pub const HEADER_LEN: usize = 64;

/// Which stage wrote a shard.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShardKind {
    Features = 1,
    Pairs = 2,
    Matches = 3,
}

impl ShardKind {
    fn from_u32(v: u32) -> Option<Self> {
        match v {
            1 => Some(Self::Features),
            2 => Some(Self::Pairs),
            3 => Some(Self::Matches),
            _ => None,
        }
    }

    /// The `hfmap stage` command that writes this kind.
    pub fn stage(self) -> &'static str {
        match self {
            Self::Features => "extract",
            Self::Pairs => "pairs",
            Self::Matches => "match",
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Features => "features",
            Self::Pairs => "pairs",
            Self::Matches => "matches",
        }
    }
}

/// What a shard was made from: its header, less the payload's length and hash.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Provenance {
    pub kind: ShardKind,
    pub model_xxh3: u64,
    pub settings_xxh3: u64,
    pub input_xxh3: u64,
    pub index: u32,
    pub count: u32,
}

fn corrupt(path: &Path, problem: impl Into<String>) -> BuildError {
    BuildError::ShardFile {
        path: path.to_path_buf(),
        problem: problem.into(),
    }
}

/// Writes a shard atomically: a reader sees the old file, no file, or the whole new one.
pub fn write_shard(path: &Path, provenance: &Provenance, payload: &[u8]) -> Result<(), BuildError> {
    let mut e = Encoder(Vec::with_capacity(HEADER_LEN));
    e.0.extend_from_slice(&MAGIC);
    e.u32(FORMAT_VERSION);
    e.u32(provenance.kind as u32);
    e.u64(provenance.model_xxh3);
    e.u64(provenance.settings_xxh3);
    e.u64(provenance.input_xxh3);
    e.u32(provenance.index);
    e.u32(provenance.count);
    e.u64(payload.len() as u64);
    e.u64(xxh3_64(payload));
    let header = e.0;
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| BuildError::io(parent, e))?;
    }
    let atomic = |e: hfloc_map::atomic::AtomicWriteError| BuildError::io(&e.path, e.source);
    let mut file = AtomicFile::create(path).map_err(atomic)?;
    let temp = file.temp_path().to_path_buf();
    let handle = file.file().map_err(atomic)?;
    handle
        .write_all(&header)
        .and_then(|()| handle.write_all(payload))
        .map_err(|e| BuildError::io(&temp, e))?;
    file.commit().map_err(atomic)
}

/// A shard's header as read from its file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    pub provenance: Provenance,
    pub payload_len: u64,
    pub payload_xxh3: u64,
}

fn parse_header(path: &Path, bytes: &[u8; HEADER_LEN]) -> Result<Header, BuildError> {
    let mut d = Decoder::new(path, bytes);
    if d.array::<8>("the magic bytes")? != MAGIC {
        return Err(corrupt(path, "not an hfmap shard file (wrong magic bytes)"));
    }
    let version = d.u32("the format version")?;
    if version != FORMAT_VERSION {
        return Err(corrupt(
            path,
            format!("shard format version {version}, this hfmap reads version {FORMAT_VERSION}"),
        ));
    }
    let kind = d.u32("the shard kind")?;
    let kind = ShardKind::from_u32(kind)
        .ok_or_else(|| corrupt(path, format!("unknown shard kind {kind}")))?;
    Ok(Header {
        provenance: Provenance {
            kind,
            model_xxh3: d.u64("the model hash")?,
            settings_xxh3: d.u64("the settings hash")?,
            input_xxh3: d.u64("the input hash")?,
            index: d.u32("the shard index")?,
            count: d.u32("the shard count")?,
        },
        payload_len: d.u64("the payload length")?,
        payload_xxh3: d.u64("the payload hash")?,
    })
}

fn check_provenance(
    path: &Path,
    found: &Provenance,
    expected: &Provenance,
) -> Result<(), BuildError> {
    let mismatch = |what: &'static str, found: String, expected: String| {
        Err(BuildError::ShardMismatch {
            path: path.to_path_buf(),
            what,
            found,
            expected,
        })
    };
    let hex = |v: u64| format!("{v:016x}");
    if found.kind != expected.kind {
        return mismatch(
            "a shard of kind",
            found.kind.name().into(),
            expected.kind.name().into(),
        );
    }
    if found.model_xxh3 != expected.model_xxh3 {
        return mismatch(
            "the model file hash",
            hex(found.model_xxh3),
            hex(expected.model_xxh3),
        );
    }
    if found.settings_xxh3 != expected.settings_xxh3 {
        return mismatch(
            "the settings hash",
            hex(found.settings_xxh3),
            hex(expected.settings_xxh3),
        );
    }
    if found.input_xxh3 != expected.input_xxh3 {
        let what = match expected.kind {
            ShardKind::Features | ShardKind::Pairs => "the image list hash",
            ShardKind::Matches => "the pair list hash",
        };
        return mismatch(what, hex(found.input_xxh3), hex(expected.input_xxh3));
    }
    if (found.index, found.count) != (expected.index, expected.count) {
        return mismatch(
            "shard",
            format!("{}/{}", found.index, found.count),
            format!("{}/{}", expected.index, expected.count),
        );
    }
    Ok(())
}

/// Reads a shard, checks its header against `expected` and its payload against the recorded
/// length and hash, and returns the payload with its hash. A missing file is
/// [`BuildError::ShardMissing`]; another run's file [`BuildError::ShardMismatch`]; a truncated
/// or damaged one [`BuildError::ShardFile`].
pub fn read_shard(path: &Path, expected: &Provenance) -> Result<(Vec<u8>, u64), BuildError> {
    let mut file = match std::fs::File::open(path) {
        Ok(file) => file,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(BuildError::ShardMissing {
                path: path.to_path_buf(),
                stage: expected.kind.stage(),
                index: expected.index,
                count: expected.count,
            });
        }
        Err(e) => return Err(BuildError::io(path, e)),
    };
    let file_len = file.metadata().map_err(|e| BuildError::io(path, e))?.len();
    let mut header = [0u8; HEADER_LEN];
    if file_len < HEADER_LEN as u64 {
        return Err(corrupt(
            path,
            format!("truncated: {file_len} bytes, shorter than the {HEADER_LEN}-byte header"),
        ));
    }
    file.read_exact(&mut header)
        .map_err(|e| BuildError::io(path, e))?;
    let header = parse_header(path, &header)?;
    check_provenance(path, &header.provenance, expected)?;
    let expected_len = HEADER_LEN as u64 + header.payload_len;
    if file_len != expected_len {
        return Err(corrupt(
            path,
            format!(
                "{} bytes, but its header announces {expected_len}",
                file_len
            ) + if file_len < expected_len {
                " (truncated: the task that wrote it was cut off or the copy is incomplete)"
            } else {
                ""
            },
        ));
    }
    let len = usize::try_from(header.payload_len)
        .map_err(|_| corrupt(path, "payload too large for this machine"))?;
    let mut payload = vec![0u8; len];
    file.read_exact(&mut payload)
        .map_err(|e| BuildError::io(path, e))?;
    let hash = xxh3_64(&payload);
    if hash != header.payload_xxh3 {
        return Err(corrupt(
            path,
            format!(
                "payload hash {hash:016x} differs from the recorded {:016x}: the file is damaged",
                header.payload_xxh3
            ),
        ));
    }
    Ok((payload, hash))
}

/// A little-endian field writer.
#[derive(Debug, Default)]
struct Encoder(Vec<u8>);

impl Encoder {
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn len(&mut self, what: &'static str, n: usize) -> Result<(), BuildError> {
        self.u32(u32::try_from(n).map_err(|_| BuildError::TooMany { what, count: n })?);
        Ok(())
    }
    fn f32s(&mut self, values: &[f32]) {
        self.0.reserve(values.len() * 4);
        for v in values {
            self.0.extend_from_slice(&v.to_le_bytes());
        }
    }
    fn str(&mut self, s: &str) -> Result<(), BuildError> {
        self.len("string bytes", s.len())?;
        self.0.extend_from_slice(s.as_bytes());
        Ok(())
    }
}

/// A little-endian field reader that refuses to read past the end, naming the file.
struct Decoder<'a> {
    path: &'a Path,
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Decoder<'a> {
    fn new(path: &'a Path, bytes: &'a [u8]) -> Self {
        Decoder { path, bytes, at: 0 }
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], BuildError> {
        let end = self
            .at
            .checked_add(n)
            .filter(|&end| end <= self.bytes.len())
            .ok_or_else(|| {
                corrupt(
                    self.path,
                    format!("payload ends inside {what} (at byte {})", self.at),
                )
            })?;
        let slice = &self.bytes[self.at..end];
        self.at = end;
        Ok(slice)
    }

    fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N], BuildError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N, what)?);
        Ok(a)
    }

    fn u8(&mut self, what: &str) -> Result<u8, BuildError> {
        Ok(self.array::<1>(what)?[0])
    }
    fn u32(&mut self, what: &str) -> Result<u32, BuildError> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }
    fn u64(&mut self, what: &str) -> Result<u64, BuildError> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }
    fn f64(&mut self, what: &str) -> Result<f64, BuildError> {
        Ok(f64::from_le_bytes(self.array(what)?))
    }
    fn count(&mut self, what: &str) -> Result<usize, BuildError> {
        Ok(self.u32(what)? as usize)
    }
    fn f32s(&mut self, n: usize, what: &str) -> Result<Vec<f32>, BuildError> {
        let bytes_len = n
            .checked_mul(4)
            .ok_or_else(|| corrupt(self.path, format!("{what}: count {n} overflows")))?;
        let bytes = self.take(bytes_len, what)?;
        Ok(bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }
    fn string(&mut self, what: &str) -> Result<String, BuildError> {
        let n = self.count(what)?;
        let bytes = self.take(n, what)?;
        String::from_utf8(bytes.to_vec())
            .map_err(|_| corrupt(self.path, format!("{what} is not UTF-8")))
    }
    fn finish(&self) -> Result<(), BuildError> {
        if self.at == self.bytes.len() {
            Ok(())
        } else {
            Err(corrupt(
                self.path,
                format!(
                    "{} unread bytes after the payload",
                    self.bytes.len() - self.at
                ),
            ))
        }
    }
}

/// Features of a range of images, with the model identity and the extraction time.
pub fn encode_features(extraction: &Extraction) -> Result<Vec<u8>, BuildError> {
    let f = &extraction.features;
    let mut e = Encoder::default();
    e.len("descriptor dimension", f.dim)?;
    e.len("global descriptor dimension", f.global_dim)?;
    e.str(&extraction.model_identity)?;
    e.f64(extraction.seconds);
    e.len("images", f.images.len())?;
    for image in &f.images {
        e.len("keypoints", image.keypoints.len())?;
        for kp in &image.keypoints {
            e.f32s(kp);
        }
        e.f32s(&image.descriptors);
        e.f32s(&image.global);
    }
    Ok(e.0)
}

pub fn decode_features(path: &Path, payload: &[u8]) -> Result<Extraction, BuildError> {
    let mut d = Decoder::new(path, payload);
    let dim = d.count("descriptor dimension")?;
    let global_dim = d.count("global descriptor dimension")?;
    let model_identity = d.string("model identity")?;
    let seconds = d.f64("extraction time")?;
    let n = d.count("image count")?;
    let mut images = Vec::with_capacity(n.min(payload.len()));
    for _ in 0..n {
        let k = d.count("keypoint count")?;
        let flat = d.f32s(k.saturating_mul(2), "keypoints")?;
        let keypoints = flat.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
        let descriptors = d.f32s(k.saturating_mul(dim), "descriptors")?;
        let global = d.f32s(global_dim, "global descriptor")?;
        images.push(ImageFeatures {
            keypoints,
            descriptors,
            global,
        });
    }
    d.finish()?;
    Ok(Extraction {
        features: FeatureSet {
            dim,
            global_dim,
            images,
        },
        model_identity,
        seconds,
    })
}

fn encode_pair(e: &mut Encoder, pair: &ImagePair) {
    e.u32(pair.a);
    e.u32(pair.b);
    e.u8(u8::from(pair.by_pose) | (u8::from(pair.by_retrieval) << 1));
}

fn decode_pair(d: &mut Decoder<'_>) -> Result<ImagePair, BuildError> {
    let a = d.u32("pair")?;
    let b = d.u32("pair")?;
    let flags = d.u8("pair")?;
    Ok(ImagePair {
        a,
        b,
        by_pose: flags & 1 != 0,
        by_retrieval: flags & 2 != 0,
    })
}

pub fn encode_pairs(pairs: &[ImagePair]) -> Result<Vec<u8>, BuildError> {
    let mut e = Encoder::default();
    e.len("pairs", pairs.len())?;
    for pair in pairs {
        encode_pair(&mut e, pair);
    }
    Ok(e.0)
}

pub fn decode_pairs(path: &Path, payload: &[u8]) -> Result<Vec<ImagePair>, BuildError> {
    let mut d = Decoder::new(path, payload);
    let n = d.count("pair count")?;
    let pairs = (0..n)
        .map(|_| decode_pair(&mut d))
        .collect::<Result<Vec<_>, _>>()?;
    d.finish()?;
    Ok(pairs)
}

/// Matches of a range of pairs, with the matching time.
pub fn encode_matches(matched: &[PairMatches], seconds: f64) -> Result<Vec<u8>, BuildError> {
    let mut e = Encoder::default();
    e.f64(seconds);
    e.len("pairs", matched.len())?;
    for m in matched {
        encode_pair(&mut e, &m.pair);
        e.u64(m.putative as u64);
        e.len("verified matches", m.verified.len())?;
        for v in &m.verified {
            e.u32(v.kp_a);
            e.u32(v.kp_b);
            e.f64(v.sampson_px);
        }
    }
    Ok(e.0)
}

pub fn decode_matches(path: &Path, payload: &[u8]) -> Result<(Vec<PairMatches>, f64), BuildError> {
    let mut d = Decoder::new(path, payload);
    let seconds = d.f64("matching time")?;
    let n = d.count("pair count")?;
    let mut matched = Vec::with_capacity(n.min(payload.len()));
    for _ in 0..n {
        let pair = decode_pair(&mut d)?;
        let putative = usize::try_from(d.u64("putative count")?)
            .map_err(|_| corrupt(path, "putative count overflows"))?;
        let k = d.count("verified count")?;
        let mut verified = Vec::with_capacity(k.min(payload.len()));
        for _ in 0..k {
            verified.push(TwoViewMatch {
                kp_a: d.u32("match")?,
                kp_b: d.u32("match")?,
                sampson_px: d.f64("match")?,
            });
        }
        matched.push(PairMatches {
            pair,
            putative,
            verified,
        });
    }
    d.finish()?;
    Ok((matched, seconds))
}

/// `dir/<stem>-IIII-of-NNNN.bin`: the file of shard `index` of `count`.
pub fn shard_path(dir: &Path, stem: &str, index: u32, count: u32) -> PathBuf {
    dir.join(format!("{stem}-{index:04}-of-{count:04}.bin"))
}
