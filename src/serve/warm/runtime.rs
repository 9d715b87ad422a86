//! Where a warm process's socket lives, and whether a socket file may be trusted.
//!
//! **The directory.** `$VLLOC_RUNTIME_DIR` when set (tests use it); else `$XDG_RUNTIME_DIR/vlloc`
//! when `$XDG_RUNTIME_DIR` is an absolute directory owned by this user; else `/tmp/vlloc-<uid>`.
//! Whichever it is, it is created with mode 0700 if missing and then checked: a directory, not
//! a symbolic link, owned by this user, with no permission for group or others. A directory
//! that fails the check is not used (another user could have made `/tmp/vlloc-<uid>` first).
//! The index directory is never used: it may be shared, read-only or on a network filesystem.
//!
//! **The files.** Per (canonical index path, canonical `--model` path or none) a key, the first
//! 32 hex digits of a SHA-256 of both: `<key>.sock` (the socket, mode 0600), `<key>.lock` (the
//! start lock) and `<key>.log` (the process's standard error, rewritten at each start).
//!
//! **Trust.** A socket file is used only when it is a socket, owned by this user and has no
//! permission for group or others ([`check_socket`]); the peer's credentials (`SO_PEERCRED`)
//! are checked after connecting, by the client and by the server.
use std::os::unix::fs::{DirBuilderExt, FileTypeExt, MetadataExt};
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

/// The environment variable naming the runtime directory outright.
pub const RUNTIME_ENV: &str = "VLLOC_RUNTIME_DIR";

/// The longest socket path the kernel takes (`sun_path` is 108 bytes, one of them the NUL).
const MAX_SOCKET_PATH: usize = 107;

/// This process's user id.
pub fn uid() -> u32 {
    // SAFETY: getuid takes nothing and cannot fail.
    unsafe { libc::getuid() }
}

/// The runtime directory (created if missing), or why there is none to use.
pub fn runtime_dir() -> Result<PathBuf, String> {
    let var = |k: &str| {
        std::env::var_os(k)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    };
    if let Some(dir) = var(RUNTIME_ENV) {
        if !dir.is_absolute() {
            return Err(format!(
                "{RUNTIME_ENV}={}: not an absolute path",
                dir.display()
            ));
        }
        return private_dir(&dir);
    }
    if let Some(xdg) = var("XDG_RUNTIME_DIR").filter(|p| p.is_absolute())
        && std::fs::symlink_metadata(&xdg).is_ok_and(|m| m.is_dir() && m.uid() == uid())
    {
        return private_dir(&xdg.join("vlloc"));
    }
    private_dir(&std::env::temp_dir().join(format!("vlloc-{}", uid())))
}

/// `dir`, created 0700 if missing, checked to be a private directory of this user.
fn private_dir(dir: &Path) -> Result<PathBuf, String> {
    match std::fs::DirBuilder::new().mode(0o700).create(dir) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(format!("{}: cannot create: {e}", dir.display())),
    }
    let meta = std::fs::symlink_metadata(dir)
        .map_err(|e| format!("{}: cannot read: {e}", dir.display()))?;
    if meta.file_type().is_symlink() {
        return Err(format!(
            "{}: a symbolic link, not a directory",
            dir.display()
        ));
    }
    if !meta.is_dir() {
        return Err(format!("{}: not a directory", dir.display()));
    }
    if meta.uid() != uid() {
        return Err(format!(
            "{}: owned by uid {}, not by you (uid {})",
            dir.display(),
            meta.uid(),
            uid()
        ));
    }
    if meta.mode() & 0o077 != 0 {
        return Err(format!(
            "{}: mode {:o} lets others in (chmod 700 it)",
            dir.display(),
            meta.mode() & 0o777
        ));
    }
    Ok(dir.to_path_buf())
}

/// The files of one warm process.
#[derive(Debug, Clone)]
pub struct Paths {
    /// The socket.
    pub socket: PathBuf,
    /// The start lock.
    pub lock: PathBuf,
    /// The process's standard error.
    pub log: PathBuf,
}

impl Paths {
    /// The files in `dir` of the warm process for `index` and `model` (both canonical).
    pub fn new(dir: &Path, index: &Path, model: Option<&Path>) -> Result<Paths, String> {
        let mut hash = Sha256::new();
        hash.update(b"vlloc warm 1\0");
        hash.update(index.as_os_str().as_encoded_bytes());
        hash.update(b"\0");
        if let Some(model) = model {
            hash.update(model.as_os_str().as_encoded_bytes());
        }
        let key = &hex::encode(hash.finalize())[..32];
        let paths = Paths {
            socket: dir.join(format!("{key}.sock")),
            lock: dir.join(format!("{key}.lock")),
            log: dir.join(format!("{key}.log")),
        };
        // The temporary name the server binds first is a little longer.
        if paths.socket.as_os_str().len() + 24 > MAX_SOCKET_PATH {
            return Err(format!(
                "{}: too long for a Unix socket (at most {} bytes): use a shorter {RUNTIME_ENV}",
                paths.socket.display(),
                MAX_SOCKET_PATH - 24
            ));
        }
        Ok(paths)
    }
}

/// What a socket file is.
#[derive(Debug, PartialEq, Eq)]
pub enum SocketFile {
    /// No file.
    Absent,
    /// A socket of this user that only this user may use.
    Usable,
    /// Something that must not be used, and why.
    Refused(String),
}

/// Whether the socket file at `path` may be connected to (see the module's "Trust").
pub fn check_socket(path: &Path) -> SocketFile {
    let meta = match std::fs::symlink_metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return SocketFile::Absent,
        Err(e) => return SocketFile::Refused(format!("{}: cannot read: {e}", path.display())),
    };
    if !meta.file_type().is_socket() {
        return SocketFile::Refused(format!("{}: not a socket", path.display()));
    }
    if meta.uid() != uid() {
        return SocketFile::Refused(format!(
            "{}: owned by uid {}, not by you (uid {})",
            path.display(),
            meta.uid(),
            uid()
        ));
    }
    if meta.mode() & 0o077 != 0 {
        return SocketFile::Refused(format!(
            "{}: mode {:o} lets others use it (a warm socket is 0600)",
            path.display(),
            meta.mode() & 0o777
        ));
    }
    SocketFile::Usable
}

/// The (device, inode) of `path` itself, if it exists.
pub fn file_id(path: &Path) -> Option<(u64, u64)> {
    std::fs::symlink_metadata(path)
        .ok()
        .map(|m| (m.dev(), m.ino()))
}

/// The uid and pid of the process at the other end of a Unix socket (`SO_PEERCRED`; the pid
/// is 0 for a peer in another PID namespace).
pub fn peer(stream: &std::os::unix::net::UnixStream) -> std::io::Result<(u32, u32)> {
    use std::os::fd::AsRawFd;
    let mut cred = libc::ucred {
        pid: 0,
        uid: 0,
        gid: 0,
    };
    let size = std::mem::size_of::<libc::ucred>();
    let mut len = size as libc::socklen_t;
    // SAFETY: the kernel writes at most `len` bytes into `cred`, which lives through the call
    // and has that size; any bytes are a valid ucred of plain integers.
    let done = unsafe {
        libc::getsockopt(
            stream.as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_PEERCRED,
            (&raw mut cred).cast(),
            &mut len,
        )
    };
    if done != 0 {
        return Err(std::io::Error::last_os_error());
    }
    if len as usize != size {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("SO_PEERCRED gave {len} bytes, not {size}"),
        ));
    }
    Ok((cred.uid, cred.pid as u32))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn the_peer_of_a_socket_pair_is_this_process() {
        let (a, _b) = std::os::unix::net::UnixStream::pair().unwrap();
        assert_eq!(peer(&a).unwrap(), (uid(), std::process::id()));
    }

    #[test]
    fn a_private_dir_is_made_0700_and_a_loose_or_linked_one_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("run");
        assert_eq!(private_dir(&dir).unwrap(), dir);
        let mode = std::fs::metadata(&dir).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o700);
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
        assert!(private_dir(&dir).unwrap_err().contains("lets others in"));
        let link = tmp.path().join("link");
        std::os::unix::fs::symlink(tmp.path(), &link).unwrap();
        assert!(private_dir(&link).unwrap_err().contains("symbolic link"));
    }

    #[test]
    fn one_key_per_index_and_model() {
        let dir = Path::new("/run/x");
        let a = Paths::new(dir, Path::new("/i"), None).unwrap();
        let b = Paths::new(dir, Path::new("/i"), Some(Path::new("/m"))).unwrap();
        let c = Paths::new(dir, Path::new("/j"), None).unwrap();
        assert_ne!(a.socket, b.socket);
        assert_ne!(a.socket, c.socket);
        assert_eq!(
            a.socket,
            Paths::new(dir, Path::new("/i"), None).unwrap().socket
        );
        let long = PathBuf::from(format!("/{}", "d".repeat(80)));
        assert!(Paths::new(&long, Path::new("/i"), None).is_err());
    }
}
