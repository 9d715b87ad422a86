//! The filesystem steps every writer of an index directory shares: the writer lock, the
//! temporary name a file is written under, and the rename (then directory fsync) that makes
//! it appear whole. Vector segments ([`super::vectors::VectorWriter`]), the index writer
//! ([`super::index_dir::Writer`]) and the HNSW graphs (`search::hnsw`) all go through here,
//! so they take the same lock and make files durable the same way.
use std::fs::File;
use std::path::{Path, PathBuf};

use super::error::StoreError;

/// Takes the writer lock of the index directory `root` (which must exist): an exclusive
/// `flock` on the directory itself, taken without waiting and held until the returned handle
/// is dropped (or the process dies). The lock is on the directory's inode rather than on a
/// `LOCK` file because a file can be deleted under a running writer, after which a second
/// writer would create a new file and lock that; the directory cannot vanish while it holds
/// the index. Another holder gives [`StoreError::Locked`].
pub fn lock_writer(root: &Path) -> Result<File, StoreError> {
    let dir = File::open(root).map_err(|e| StoreError::io(root, e))?;
    match dir.try_lock() {
        Ok(()) => Ok(dir),
        Err(std::fs::TryLockError::WouldBlock) => Err(StoreError::Locked {
            path: root.to_path_buf(),
        }),
        Err(std::fs::TryLockError::Error(e)) => Err(StoreError::io(root, e)),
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

/// Writes `bytes` to `path` so that it appears whole or not at all: a temporary file next to
/// it (unique to this call, so concurrent writers of one path do not share it), fsynced,
/// then renamed over `path`; the temporary file is removed when a step fails. Durable across
/// a crash only after [`sync_dir`].
pub fn write_file_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    use std::sync::atomic::{AtomicU64, Ordering};
    static WRITES: AtomicU64 = AtomicU64::new(0);
    let n = WRITES.fetch_add(1, Ordering::Relaxed);
    let temp = PathBuf::from(format!("{}-{n}", temp_name(path).display()));
    let written = (|| {
        let mut file = File::create(&temp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        std::fs::rename(&temp, path)
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&temp);
    }
    written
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

/// Creates `path` and any missing parents, and fsyncs the directory holding each one it
/// made, so that after a power loss a new index or bundle directory is still there with
/// whatever was committed in it.
pub fn create_dir_durably(path: &Path) -> Result<(), StoreError> {
    let missing: Vec<&Path> = path.ancestors().take_while(|p| !p.exists()).collect();
    std::fs::create_dir_all(path).map_err(|e| StoreError::io(path, e))?;
    // Outermost first: each new directory's entry in the one above it.
    for dir in missing.iter().rev() {
        sync_dir(dir)?;
    }
    Ok(())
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
    fn a_durable_directory_is_made_with_its_parents_and_again_is_a_no_op() {
        let tmp = tempfile::tempdir().unwrap();
        let deep = tmp.path().join("a/b/c");
        create_dir_durably(&deep).unwrap();
        assert!(deep.is_dir());
        create_dir_durably(&deep).unwrap();
        // Under a file: an error naming the path.
        std::fs::write(tmp.path().join("f"), b"").unwrap();
        let e = create_dir_durably(&tmp.path().join("f/x"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("f/x"), "{e}");
    }

    #[test]
    fn an_atomic_write_replaces_the_file_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.json");
        write_file_atomically(&path, b"one").unwrap();
        write_file_atomically(&path, b"two").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"two");
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().flatten().collect();
        assert_eq!(names.len(), 1, "no temporary left behind");
        let missing = dir.path().join("no/such/dir/f.json");
        assert!(write_file_atomically(&missing, b"x").is_err());
    }

    #[test]
    fn the_lock_is_exclusive_until_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let held = lock_writer(dir.path()).unwrap();
        match lock_writer(dir.path()) {
            Err(StoreError::Locked { path }) => assert_eq!(path, dir.path()),
            other => panic!("expected Locked, got {other:?}"),
        }
        drop(held);
        lock_writer(dir.path()).unwrap();
    }

    #[test]
    fn the_lock_survives_files_being_deleted_around_it() {
        // Issue 20 item 7: deleting a LOCK file let a second writer in.
        let dir = tempfile::tempdir().unwrap();
        let _held = lock_writer(dir.path()).unwrap();
        for entry in std::fs::read_dir(dir.path()).unwrap() {
            std::fs::remove_file(entry.unwrap().path()).unwrap();
        }
        assert!(matches!(
            lock_writer(dir.path()),
            Err(StoreError::Locked { .. })
        ));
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
