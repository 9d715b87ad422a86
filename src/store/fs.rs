//! The filesystem steps every writer of an index directory shares: the writer lock, the
//! temporary name a file is written under, and the rename (then directory fsync) that makes
//! it appear whole. Vector segments ([`super::vectors::VectorWriter`]), the index writer
//! ([`super::index_dir::Writer`]) and the HNSW graphs (`search::hnsw`) all go through here,
//! so they take the same lock and make files durable the same way.
use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};

use super::error::StoreError;

/// The writer's lock file inside an index directory.
pub const LOCK_FILE: &str = "LOCK";

/// Takes the writer lock of the index directory `root` (which must exist): opens, creating
/// it if needed, `root/LOCK` and locks it without waiting. The lock is held until the
/// returned file is dropped. Another holder gives [`StoreError::Locked`].
pub fn lock_writer(root: &Path) -> Result<File, StoreError> {
    let path = root.join(LOCK_FILE);
    let file = OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(|e| StoreError::io(&path, e))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => Err(StoreError::Locked { path }),
        Err(std::fs::TryLockError::Error(e)) => Err(StoreError::io(&path, e)),
    }
}

/// A temporary name next to `path` (same directory, so the rename is atomic):
/// `.NAME.tmp-PID`.
pub fn temp_name(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// fsyncs the directory holding `path`, so a rename in it is durable.
pub fn sync_dir(path: &Path) -> Result<(), StoreError> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| StoreError::io(dir, e))
}

/// Renames `from` (already written and fsynced) to `to` and fsyncs the directory holding
/// `to`, so that after a crash `to` is either absent or complete. Works for directories too.
pub fn rename_durably(from: &Path, to: &Path) -> Result<(), StoreError> {
    std::fs::rename(from, to).map_err(|e| StoreError::io(to, e))?;
    sync_dir(to)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_lock_is_exclusive_until_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let held = lock_writer(dir.path()).unwrap();
        match lock_writer(dir.path()) {
            Err(StoreError::Locked { path }) => assert_eq!(path, dir.path().join(LOCK_FILE)),
            other => panic!("expected Locked, got {other:?}"),
        }
        drop(held);
        lock_writer(dir.path()).unwrap();
    }

    #[test]
    fn a_temporary_file_is_renamed_into_place() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.bin");
        let tmp = temp_name(&path);
        assert_eq!(tmp.parent(), path.parent());
        assert!(
            tmp.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with(".v.bin.tmp-")
        );
        std::fs::write(&tmp, b"x").unwrap();
        rename_durably(&tmp, &path).unwrap();
        assert!(!tmp.exists());
        assert_eq!(std::fs::read(&path).unwrap(), b"x");
        sync_dir(Path::new("relative-name")).unwrap();
    }
}
