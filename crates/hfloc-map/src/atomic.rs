//! The one atomic file writer of the workspace: maps, poses, reports and tables all go through
//! it, so every output has the same durability.
//!
//! The bytes go to a fresh temporary file beside the target (`.<name>.tmp.<pid>.<n>`, created
//! with `create_new`, so a stale file from a killed process is never reused); [`AtomicFile::commit`]
//! fsyncs it, renames it over the target and fsyncs the directory, so after a crash the target
//! holds either the old or the new contents, never a part. A temporary file that is dropped
//! without a commit is removed.

use std::fs::{File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// An I/O failure while writing `path` (the target, or the temporary file beside it).
#[derive(Debug, thiserror::Error)]
#[error("{}: {source}", path.display())]
pub struct AtomicWriteError {
    pub path: PathBuf,
    #[source]
    pub source: io::Error,
}

impl AtomicWriteError {
    fn new(path: &Path, source: io::Error) -> Self {
        Self {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// Prefix of the temporary files written beside `target_file_name`, `.<name>.tmp.`; a crash
/// can leave one behind, and they are safe to delete.
pub fn temp_file_prefix(target_file_name: &str) -> String {
    format!(".{target_file_name}.tmp.")
}

/// A temporary file that becomes `target` on [`AtomicFile::commit`].
#[derive(Debug)]
pub struct AtomicFile {
    target: PathBuf,
    dir: PathBuf,
    temp: PathBuf,
    file: Option<File>,
}

impl AtomicFile {
    /// Creates the temporary file in `target`'s folder (which must exist).
    pub fn create(target: impl AsRef<Path>) -> Result<Self, AtomicWriteError> {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let target = target.as_ref();
        let dir = match target.parent() {
            Some(parent) if !parent.as_os_str().is_empty() => parent.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let name = target.file_name().and_then(|n| n.to_str()).ok_or_else(|| {
            AtomicWriteError::new(
                target,
                io::Error::new(io::ErrorKind::InvalidInput, "needs a UTF-8 file name"),
            )
        })?;
        let prefix = temp_file_prefix(name);
        loop {
            let n = COUNTER.fetch_add(1, Ordering::Relaxed);
            let temp = dir.join(format!("{prefix}{}.{n}", std::process::id()));
            match OpenOptions::new()
                .read(true)
                .write(true)
                .create_new(true)
                .open(&temp)
            {
                Ok(file) => {
                    return Ok(Self {
                        target: target.to_path_buf(),
                        dir,
                        temp,
                        file: Some(file),
                    });
                }
                Err(e) if e.kind() == io::ErrorKind::AlreadyExists => continue,
                Err(source) => return Err(AtomicWriteError::new(&temp, source)),
            }
        }
    }

    /// The temporary file, open for reading and writing.
    pub fn file(&mut self) -> Result<&mut File, AtomicWriteError> {
        let temp = &self.temp;
        self.file.as_mut().ok_or_else(|| {
            AtomicWriteError::new(temp, io::Error::other("the temporary file is closed"))
        })
    }

    /// Where the bytes are until the commit (to re-open and check them before they replace
    /// the target).
    pub fn temp_path(&self) -> &Path {
        &self.temp
    }

    /// fsync the file, rename it over the target, fsync the folder.
    pub fn commit(mut self) -> Result<(), AtomicWriteError> {
        if let Some(file) = self.file.take() {
            file.sync_all()
                .map_err(|e| AtomicWriteError::new(&self.temp, e))?;
        }
        std::fs::rename(&self.temp, &self.target)
            .map_err(|e| AtomicWriteError::new(&self.target, e))?;
        // The rename happened: nothing is left to remove, whatever the folder's fsync says.
        self.temp = PathBuf::new();
        sync_dir(&self.dir)
    }

    /// Leaves the temporary file behind, as a killed process would (tests of what readers
    /// make of it).
    #[doc(hidden)]
    pub fn abandon(mut self) {
        self.file = None;
        self.temp = PathBuf::new();
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        self.file = None;
        if !self.temp.as_os_str().is_empty()
            && let Err(error) = std::fs::remove_file(&self.temp)
        {
            log::warn!(
                "could not remove temporary file {}: {error}",
                self.temp.display()
            );
        }
    }
}

/// Writes `bytes` to `path` atomically (see the module docs).
pub fn write_atomically(path: impl AsRef<Path>, bytes: &[u8]) -> Result<(), AtomicWriteError> {
    let mut file = AtomicFile::create(path)?;
    let temp = file.temp_path().to_path_buf();
    file.file()?
        .write_all(bytes)
        .map_err(|e| AtomicWriteError::new(&temp, e))?;
    file.commit()
}

#[cfg(unix)]
fn sync_dir(dir: &Path) -> Result<(), AtomicWriteError> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| AtomicWriteError::new(dir, e))
}

#[cfg(not(unix))]
fn sync_dir(_dir: &Path) -> Result<(), AtomicWriteError> {
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    fn names(dir: &Path) -> Vec<String> {
        let mut names: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    }

    #[test]
    fn write_replaces_the_target_and_leaves_no_temporary_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("poses.txt");
        std::fs::write(&path, "old").unwrap();
        write_atomically(&path, b"new").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new");
        assert_eq!(names(dir.path()), ["poses.txt"]);
    }

    #[test]
    fn uncommitted_file_is_removed_and_the_target_untouched() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("poses.txt");
        std::fs::write(&path, "old").unwrap();
        let mut file = AtomicFile::create(&path).unwrap();
        file.file().unwrap().write_all(b"partial").unwrap();
        drop(file);
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        assert_eq!(names(dir.path()), ["poses.txt"]);
    }

    #[test]
    fn missing_folder_is_reported_with_its_path() {
        let dir = tempfile::tempdir().unwrap();
        let error = write_atomically(dir.path().join("no-such-dir/out.txt"), b"x").unwrap_err();
        assert!(error.to_string().contains("no-such-dir"), "{error}");
    }
}
