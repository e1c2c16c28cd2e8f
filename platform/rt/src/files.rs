//! Files a process leaves for others: private run-time directories, and files that appear
//! whole or not at all.
//!
//! A calibration file or a recording is written into a temporary file beside its final
//! path, synced to the disk, then renamed over the final path (one atomic step on a POSIX
//! filesystem): a reader, a crash or a full disk never leaves a half-written file under the
//! final name, and an earlier file of that name stays intact until the new one is complete.

use std::fs::{DirBuilder, File};
use std::io::{self, Seek, SeekFrom, Write};
use std::os::unix::fs::{DirBuilderExt as _, MetadataExt as _};
use std::path::{Path, PathBuf};

/// Creates `dir` (and its missing parents) readable and writable by this user alone
/// (mode 0700). An existing directory is accepted as it is when this user owns it (its
/// owner chose its mode), or when it is a sticky shared directory such as `/tmp`, where
/// nobody can remove another's files.
///
/// # Errors
/// The creation's error, or `PermissionDenied` for a directory another user owns and
/// others may write into: whoever made it could replace the files written there.
pub fn create_private_dir(dir: &Path) -> io::Result<()> {
    DirBuilder::new().recursive(true).mode(0o700).create(dir)?;
    let metadata = std::fs::metadata(dir)?;
    // SAFETY: geteuid has no preconditions and cannot fail.
    let me = unsafe { libc::geteuid() };
    let mode = metadata.mode();
    if metadata.uid() == me {
        return Ok(());
    }
    let shared_sticky = mode & libc::S_ISVTX != 0;
    if mode & 0o022 != 0 && !shared_sticky {
        return Err(io::Error::new(
            io::ErrorKind::PermissionDenied,
            format!(
                "{} belongs to uid {} and others may write into it (mode {:o}): refusing to \
                 place files there",
                dir.display(),
                metadata.uid(),
                mode & 0o7777
            ),
        ));
    }
    Ok(())
}

/// Writes `contents` to `path` atomically (see the module's documentation).
///
/// # Errors
/// Creating, writing, syncing or renaming the file failed; `path` is then untouched.
pub fn write_atomically(path: &Path, contents: &[u8]) -> io::Result<()> {
    let mut file = PendingFile::create(path)?;
    file.write_all(contents)?;
    file.commit()
}

/// A file being written under a temporary name beside its final `path`
/// (`<name>.partial`), which [`commit`](Self::commit) syncs and renames into place. Dropped
/// without a commit, the partial file stays (what it holds may be worth recovering, as a
/// recording cut short is).
#[derive(Debug)]
pub struct PendingFile {
    file: File,
    partial: PathBuf,
    path: PathBuf,
}

impl PendingFile {
    /// Creates (truncates) `<path>.partial`.
    ///
    /// # Errors
    /// The file cannot be created.
    pub fn create(path: &Path) -> io::Result<Self> {
        let partial = partial_path(path);
        let file = File::create(&partial)?;
        Ok(Self {
            file,
            partial,
            path: path.to_path_buf(),
        })
    }

    /// The temporary path being written.
    pub fn partial_path(&self) -> &Path {
        &self.partial
    }

    /// Syncs the data to the disk, renames the file to its final path and syncs the folder
    /// (so the rename survives a power loss too).
    ///
    /// # Errors
    /// Syncing or renaming failed: the data stays in the partial file.
    pub fn commit(self) -> io::Result<()> {
        self.file.sync_all()?;
        std::fs::rename(&self.partial, &self.path)?;
        let folder = self
            .path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        File::open(folder)?.sync_all()
    }
}

/// `<path>.partial`: where a [`PendingFile`] for `path` is written.
pub fn partial_path(path: &Path) -> PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(".partial");
    PathBuf::from(name)
}

impl Write for PendingFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.file.write(buf)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.file.flush()
    }
}

impl Seek for PendingFile {
    fn seek(&mut self, position: SeekFrom) -> io::Result<u64> {
        self.file.seek(position)
    }
}

#[cfg(test)]
mod tests {
    use std::os::unix::fs::PermissionsExt as _;

    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("posebus-rt-files-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    #[test]
    fn a_private_dir_is_created_0700_and_an_existing_own_one_is_left_as_it_is() {
        let dir = scratch("private");
        let nested = dir.join("a/b");
        create_private_dir(&nested).unwrap();
        for d in [&dir, &dir.join("a"), &nested] {
            assert_eq!(
                std::fs::metadata(d).unwrap().mode() & 0o777,
                0o700,
                "{}",
                d.display()
            );
        }
        std::fs::set_permissions(&nested, std::fs::Permissions::from_mode(0o750)).unwrap();
        create_private_dir(&nested).unwrap();
        assert_eq!(std::fs::metadata(&nested).unwrap().mode() & 0o777, 0o750);
        // The shared sticky /tmp is accepted as a parent.
        create_private_dir(&std::env::temp_dir()).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn an_atomic_write_replaces_the_old_file_whole_and_leaves_no_partial_file() {
        let dir = scratch("atomic");
        create_private_dir(&dir).unwrap();
        let path = dir.join("calibration.toml");
        write_atomically(&path, b"old").unwrap();
        write_atomically(&path, b"new contents").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new contents");
        assert!(!partial_path(&path).exists());

        // Not committed: the old file is untouched, the partial one holds what was written.
        let mut pending = PendingFile::create(&path).unwrap();
        pending.write_all(b"half").unwrap();
        drop(pending);
        assert_eq!(std::fs::read(&path).unwrap(), b"new contents");
        assert_eq!(std::fs::read(partial_path(&path)).unwrap(), b"half");

        // A folder that does not exist: an error, nothing written.
        assert!(write_atomically(&dir.join("missing/x.toml"), b"x").is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
