//! Writing a map atomically.
//!
//! The payload is streamed through rkyv straight into a temporary file next to the target
//! (hashing it on the way, so the map is never held twice in memory), behind a zeroed
//! placeholder header. Only after the payload is complete is the real header, magic included,
//! written; then the file is fsynced, re-opened and fully validated, renamed over the target,
//! and the directory fsynced. A build interrupted at any point leaves either the old map or a
//! temporary file with no magic, never a file that looks valid.

use std::fs::File;
use std::io::{self, BufWriter, Seek, SeekFrom, Write};
use std::path::Path;

use rkyv::ser::writer::IoWriter;
use xxhash_rust::xxh3::Xxh3Default;

use super::MapError;
use super::data::MapData;
use super::header::{HEADER_LEN, Header};
use super::view::{Map, OpenOptions};
use crate::atomic::AtomicFile;
#[cfg(test)]
use crate::atomic::temp_file_prefix;

/// Writes `data` to `path` atomically (see the module docs), after [`MapData::validate`].
/// On error the previous file at `path`, if any, is untouched and the temporary file removed.
pub fn write_map(path: impl AsRef<Path>, data: &MapData) -> Result<(), MapError> {
    write_map_with(path.as_ref(), data, None)
}

/// A simulated failure, so tests can prove what a failed or interrupted build leaves behind.
#[derive(Debug, Clone, Copy)]
struct Fault {
    /// The payload writer fails once this many payload bytes are written.
    fail_after: u64,
    /// Leave the temporary file behind, as a killed process would.
    keep_temp: bool,
}

fn write_map_with(path: &Path, data: &MapData, fault: Option<Fault>) -> Result<(), MapError> {
    data.validate()?;
    let mut temp = AtomicFile::create(path)?;
    let temp_path = temp.temp_path().to_path_buf();
    let result = temp
        .file()
        .map_err(MapError::from)
        .and_then(|file| write_and_check(&temp_path, file, data, fault.map(|f| f.fail_after)));
    if let Err(error) = result {
        if fault.is_some_and(|f| f.keep_temp) {
            temp.abandon();
        }
        return Err(error);
    }
    Ok(temp.commit()?)
}

fn write_and_check(
    temp_path: &Path,
    file: &mut File,
    data: &MapData,
    fail_after: Option<u64>,
) -> Result<(), MapError> {
    let io = |source| MapError::Io {
        path: temp_path.to_path_buf(),
        source,
    };
    file.write_all(&[0u8; HEADER_LEN]).map_err(io)?;
    let mut sink = PayloadSink {
        inner: BufWriter::with_capacity(1 << 20, &*file),
        hasher: Xxh3Default::new(),
        written: 0,
        fail_after,
        error: None,
    };
    let serialized =
        rkyv::api::high::to_bytes_in::<_, rkyv::rancor::BoxedError>(data, IoWriter::new(&mut sink));
    if let Err(error) = serialized {
        return Err(match sink.error.take() {
            Some(source) => io(source),
            None => MapError::Serialize {
                message: error.to_string(),
            },
        });
    }
    sink.inner.flush().map_err(io)?;
    let header = Header::for_payload(sink.written, sink.hasher.digest());
    drop(sink);
    file.seek(SeekFrom::Start(0)).map_err(io)?;
    file.write_all(&header.encode()).map_err(io)?;
    // A full read-back costs one pass over data still in the page cache and catches any
    // writer bug before the file replaces a good one.
    Map::open_with(
        temp_path,
        OpenOptions {
            verify_checksum: true,
        },
    )
    .map(drop)
}

/// Counts and hashes the payload as it streams to the file, and keeps the first I/O error
/// (rkyv only passes on its message).
struct PayloadSink<W> {
    inner: W,
    hasher: Xxh3Default,
    written: u64,
    fail_after: Option<u64>,
    error: Option<io::Error>,
}

impl<W: Write> Write for PayloadSink<W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        if let Some(limit) = self.fail_after
            && self.written + buf.len() as u64 > limit
        {
            return Err(self.keep(io::Error::other("injected write failure")));
        }
        match self.inner.write(buf) {
            Ok(n) => {
                self.hasher.update(&buf[..n]);
                self.written += n as u64;
                Ok(n)
            }
            Err(e) if e.kind() == io::ErrorKind::Interrupted => Err(e),
            Err(e) => Err(self.keep(e)),
        }
    }

    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

impl<W> PayloadSink<W> {
    fn keep(&mut self, error: io::Error) -> io::Error {
        let copy = io::Error::new(error.kind(), error.to_string());
        self.error.get_or_insert(error);
        copy
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use std::path::PathBuf;

    use super::*;
    use crate::synthetic::{SyntheticSpec, synthetic_map};

    fn temp_files(dir: &Path) -> Vec<PathBuf> {
        let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
            .map(|entries| entries.filter_map(|e| e.ok().map(|e| e.path())).collect())
            .unwrap_or_default();
        files.retain(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.contains(".tmp."))
        });
        files.sort();
        files
    }

    #[test]
    fn failed_write_leaves_previous_map_intact_and_no_temp_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("scene.hfmap");
        let old = synthetic_map(&SyntheticSpec::small());
        write_map(&path, &old).unwrap();
        let old_bytes = std::fs::read(&path).unwrap();

        let new = synthetic_map(&SyntheticSpec {
            seed: 99,
            ..SyntheticSpec::small()
        });
        let fault = Fault {
            fail_after: 1000,
            keep_temp: false,
        };
        let err = write_map_with(&path, &new, Some(fault)).unwrap_err();
        assert!(matches!(err, MapError::Io { .. }), "{err}");
        assert!(err.to_string().contains("injected write failure"), "{err}");

        assert_eq!(std::fs::read(&path).unwrap(), old_bytes);
        assert!(Map::open(&path).is_ok());
        assert_eq!(temp_files(dir.path()), Vec::<PathBuf>::new());
    }

    #[test]
    fn interrupted_write_leaves_a_temp_file_without_magic() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("scene.hfmap");
        let data = synthetic_map(&SyntheticSpec::small());
        let fault = Fault {
            fail_after: 4096,
            keep_temp: true,
        };
        assert!(write_map_with(&path, &data, Some(fault)).is_err());

        assert!(
            !path.exists(),
            "the target must not appear before the write completes"
        );
        let temps = temp_files(dir.path());
        assert_eq!(temps.len(), 1);
        let err = Map::open(&temps[0]).unwrap_err();
        assert!(matches!(err, MapError::WrongMagic { .. }), "{err}");
    }

    #[test]
    fn stale_temp_file_is_ignored_and_left_alone() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("scene.hfmap");
        // What a build killed mid-write leaves: a partial payload behind a zeroed header,
        // under the very name this process would pick first.
        let stale = dir.path().join(format!(
            "{}{}.0",
            temp_file_prefix("scene.hfmap"),
            std::process::id()
        ));
        std::fs::write(&stale, vec![0u8; 5000]).unwrap();

        let data = synthetic_map(&SyntheticSpec::small());
        write_map(&path, &data).unwrap();
        let map = Map::open(&path).unwrap();
        assert_eq!(map.view().n_images(), data.images.len());
        assert_eq!(std::fs::read(&stale).unwrap(), vec![0u8; 5000]);
        assert!(matches!(
            Map::open(&stale).unwrap_err(),
            MapError::WrongMagic { .. }
        ));
    }

    #[test]
    fn invalid_data_is_refused_before_touching_the_target() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("scene.hfmap");
        std::fs::write(&path, b"previous contents").unwrap();
        let mut data = synthetic_map(&SyntheticSpec::small());
        data.obs_point[3] = 1_000_000;
        let err = write_map(&path, &data).unwrap_err();
        assert!(
            matches!(
                err,
                MapError::IndexOutOfRange {
                    array: "obs_point",
                    position: 3,
                    ..
                }
            ),
            "{err}"
        );
        assert_eq!(std::fs::read(&path).unwrap(), b"previous contents");
        assert_eq!(temp_files(dir.path()), Vec::<PathBuf>::new());
    }

    #[test]
    fn write_into_missing_directory_reports_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("no-such-dir").join("scene.hfmap");
        let err = write_map(&path, &synthetic_map(&SyntheticSpec::small())).unwrap_err();
        assert!(matches!(err, MapError::Io { .. }), "{err}");
        assert!(err.to_string().contains("no-such-dir"), "{err}");
    }

    #[test]
    fn rewriting_replaces_the_map_while_an_old_mapping_stays_readable() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("scene.hfmap");
        let first = synthetic_map(&SyntheticSpec::small());
        write_map(&path, &first).unwrap();
        let old = Map::open(&path).unwrap();
        let second = synthetic_map(&SyntheticSpec {
            n_images: 5,
            ..SyntheticSpec::small()
        });
        write_map(&path, &second).unwrap();
        assert_eq!(old.view().n_images(), first.images.len());
        assert_eq!(old.view().image_points(2), Some(&first.obs_point[80..120]));
        assert_eq!(Map::open(&path).unwrap().view().n_images(), 5);
    }
}
