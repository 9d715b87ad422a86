//! The cache of a tower in ONNX Runtime's own format (`.ort`), so that a cold start maps the
//! optimised graph instead of parsing and optimising the `.onnx` file again.
//!
//! The first load of a tower creates its session from the `.onnx` file as before (graph
//! optimisation level `All`) and asks ONNX Runtime to save the optimised graph; vlloc appends a
//! trailer (below) and renames the file into place. Later loads map the file and create the
//! session from the mapping with `session.use_ort_model_bytes_directly` and
//! `session.use_ort_model_bytes_for_initializers` (the weights stay in the mapped page cache: no
//! read, no copy) and graph optimisation disabled (it was done before saving). The graph run is
//! the one the first load ran, so embeddings are bit for bit the same.
//!
//! **Where.** [`SessionCache::Auto`] (the default) uses the per-user directory
//! (`$XDG_CACHE_HOME/vlloc/ort`, else `$HOME/.cache/vlloc/ort`), so that a model directory is
//! never written to; only without either variable, `.vlloc-cache/` beside the model's files. When
//! that cannot be written there is no cache (the session is made from the `.onnx` file as
//! always). `VLLOC_ORT_CACHE=off` turns the cache off and `VLLOC_ORT_CACHE=DIR` uses only DIR
//! ([`SessionCache::from_env`]).
//!
//! **Key.** The file is `<tower>-<path hash>-<key>.ort`: the path hash is of the canonical
//! `.onnx` path; the key is a hash of that path, the `.onnx` file's size, modification time,
//! device and inode, the ONNX Runtime version string, the CPU (model name and flags of
//! `/proc/cpuinfo`: an `All`-level graph may hold hardware-specific kernels) and the cache
//! format version. A changed model, another runtime or another CPU is another key, so a
//! stale file is never opened; writing a new entry removes the other entries of the same path.
//!
//! **Trailer.** 64 bytes after the ONNX Runtime bytes: `VLLOCORT`, the format version, the
//! length of the ONNX Runtime bytes, their CRC-32 and the key. A file whose trailer, length, key
//! or checksum does not match, or that ONNX Runtime refuses, is damaged: it is removed and
//! rebuilt from the `.onnx` file. The checksum is verified on every load (about 25 ms for the
//! 250 MB ViT-B/32 text tower), so a flipped weight is caught too; it runs on a second thread
//! while ONNX Runtime builds the session from the same bytes, and a session made from an entry
//! whose checksum fails is dropped before it is used.
//!
//! **Writing** goes to a temporary file in the same directory, then a rename: a reader sees the
//! old entry, no entry or the whole new one. Failing to write (read-only, disk full) never fails
//! the load; it is reported in [`CacheStatus`]. A cache file must not be truncated in place while
//! a process maps it (vlloc only ever replaces entries by rename).

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use memmap2::Mmap;
use sha2::{Digest, Sha256};

/// The environment variable that turns the cache off (`off`) or names its only directory.
pub const CACHE_ENV: &str = "VLLOC_ORT_CACHE";
/// The directory beside a model's files that holds its cache entries.
pub const MODEL_CACHE_DIR: &str = ".vlloc-cache";
/// Version of the cache file layout (trailer and key); a change makes every entry stale.
pub const FORMAT_VERSION: u32 = 1;

const MAGIC: &[u8; 8] = b"VLLOCORT";
/// Bytes of the trailer after the ONNX Runtime bytes.
pub const TRAILER_LEN: usize = 64;

/// Where the sessions' `.ort` cache lives.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum SessionCache {
    /// No cache: every load parses and optimises the `.onnx` file.
    Off,
    /// The per-user cache directory ([`user_cache_dir`]), else `.vlloc-cache/` beside the model.
    #[default]
    Auto,
    /// Only this directory.
    Dir(PathBuf),
}

impl SessionCache {
    /// The policy `VLLOC_ORT_CACHE` asks for: unset or empty is [`SessionCache::Auto`], `off`
    /// (or `0`, `false`, `no`) is [`SessionCache::Off`], anything else a directory.
    pub fn from_env() -> SessionCache {
        match std::env::var_os(CACHE_ENV) {
            None => SessionCache::Auto,
            Some(v) if v.is_empty() => SessionCache::Auto,
            Some(v) => match v.to_str() {
                Some("off" | "0" | "false" | "no") => SessionCache::Off,
                _ => SessionCache::Dir(PathBuf::from(v)),
            },
        }
    }

    /// The directories searched, in order, for the tower `onnx` (the first writable one is
    /// written to).
    pub fn dirs(&self, onnx: &Path) -> Vec<PathBuf> {
        match self {
            SessionCache::Off => Vec::new(),
            SessionCache::Dir(d) => vec![d.clone()],
            // Per user, so that a model directory is never written to (it may be shared,
            // read-only, tracked by git or copied file by file); beside the model only when
            // there is no per-user directory.
            SessionCache::Auto => match user_cache_dir() {
                Some(user) => vec![user],
                None => onnx
                    .parent()
                    .map(|p| vec![p.join(MODEL_CACHE_DIR)])
                    .unwrap_or_default(),
            },
        }
    }
}

/// `$XDG_CACHE_HOME/vlloc/ort`, else `$HOME/.cache/vlloc/ort` (absolute paths only).
pub fn user_cache_dir() -> Option<PathBuf> {
    let abs = |k: &str| {
        std::env::var_os(k)
            .map(PathBuf::from)
            .filter(|p| p.is_absolute())
    };
    abs("XDG_CACHE_HOME")
        .or_else(|| abs("HOME").map(|h| h.join(".cache")))
        .map(|c| c.join("vlloc").join("ort"))
}

/// What the cache did for one session.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CacheStatus {
    /// The cache is off.
    Off,
    /// The session was made from this cache entry.
    Hit(PathBuf),
    /// The session was made from the `.onnx` file and saved into this new entry; `replaced`
    /// says why an entry already there was not used (damaged), if there was one.
    Written {
        /// The new entry.
        path: PathBuf,
        /// Why the entry that was there was rebuilt.
        replaced: Option<String>,
    },
    /// The session was made from the `.onnx` file and no entry could be written: why.
    Unwritten(String),
}

/// A cache entry's name and key for one tower file.
#[derive(Debug, Clone)]
pub struct CacheKey {
    /// The entry's file name.
    pub file_name: String,
    /// The prefix that every entry of this `.onnx` path shares (stale ones are removed).
    pub prefix: String,
    /// The key recorded in the trailer.
    pub key: [u8; 32],
}

impl CacheKey {
    /// The key of `onnx` as it is now, for ONNX Runtime `ort_version`.
    pub fn of(onnx: &Path, ort_version: &str) -> std::io::Result<CacheKey> {
        let canonical = std::fs::canonicalize(onnx)?;
        let meta = std::fs::metadata(&canonical)?;
        let mtime = meta
            .modified()?
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        #[cfg(unix)]
        let (dev, ino) = {
            use std::os::unix::fs::MetadataExt;
            (meta.dev(), meta.ino())
        };
        #[cfg(not(unix))]
        let (dev, ino) = (0u64, 0u64);
        let path_bytes = canonical.to_string_lossy();
        let path_hash = hex::encode(&Sha256::digest(path_bytes.as_bytes())[..6]);
        let mut h = Sha256::new();
        h.update(b"vlloc-ort-cache\0");
        h.update(FORMAT_VERSION.to_le_bytes());
        for part in [
            path_bytes.as_bytes(),
            ort_version.as_bytes(),
            cpu_signature().as_bytes(),
        ] {
            h.update((part.len() as u64).to_le_bytes());
            h.update(part);
        }
        for n in [meta.len() as u128, mtime, u128::from(dev), u128::from(ino)] {
            h.update(n.to_le_bytes());
        }
        let key: [u8; 32] = h.finalize().into();
        let stem = canonical
            .file_stem()
            .map_or_else(|| "model".into(), |s| s.to_string_lossy().into_owned());
        let prefix = format!("{stem}-{path_hash}-");
        Ok(CacheKey {
            file_name: format!("{prefix}{}.ort", hex::encode(&key[..12])),
            prefix,
            key,
        })
    }
}

/// The CPU the optimised graph was made for: `/proc/cpuinfo`'s first model name and flags
/// (Linux), else the architecture.
pub fn cpu_signature() -> String {
    let mut sig = std::env::consts::ARCH.to_string();
    if let Ok(info) = std::fs::read_to_string("/proc/cpuinfo") {
        for field in ["model name", "flags", "Features", "CPU part"] {
            if let Some(line) = info
                .lines()
                .find(|l| l.split(':').next().is_some_and(|k| k.trim() == field))
            {
                sig.push('|');
                sig.push_str(line.split_once(':').map_or("", |(_, v)| v.trim()));
            }
        }
    }
    sig
}

/// The trailer of an entry whose ONNX Runtime bytes are `ort`.
pub fn trailer(ort: &[u8], key: &[u8; 32]) -> [u8; TRAILER_LEN] {
    let mut t = [0u8; TRAILER_LEN];
    t[..8].copy_from_slice(MAGIC);
    t[8..12].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
    t[16..24].copy_from_slice(&(ort.len() as u64).to_le_bytes());
    t[24..28].copy_from_slice(&crc32fast::hash(ort).to_le_bytes());
    t[32..64].copy_from_slice(key);
    t
}

/// Whether `bytes` start like an ONNX Runtime format model (the flatbuffer identifier `ORTM`).
pub fn is_ort_format(bytes: &[u8]) -> bool {
    bytes.get(4..8) == Some(b"ORTM")
}

/// The ONNX Runtime bytes of a whole entry, if its trailer, length, key and checksum match.
pub fn check_entry<'a>(bytes: &'a [u8], key: &[u8; 32]) -> Result<&'a [u8], String> {
    let (ort, crc) = check_trailer(bytes, key)?;
    if crc32fast::hash(ort) != crc {
        return Err(DAMAGED.into());
    }
    Ok(ort)
}

/// What a checksum that does not match says.
pub const DAMAGED: &str = "checksum mismatch (damaged)";

/// The ONNX Runtime bytes of a whole entry and the checksum they must have, if its trailer,
/// length and key match (the checksum itself not yet computed).
fn check_trailer<'a>(bytes: &'a [u8], key: &[u8; 32]) -> Result<(&'a [u8], u32), String> {
    if bytes.len() < TRAILER_LEN {
        return Err(format!(
            "{} bytes, shorter than its trailer (truncated)",
            bytes.len()
        ));
    }
    let (ort, t) = bytes.split_at(bytes.len() - TRAILER_LEN);
    if &t[..8] != MAGIC {
        return Err("no vlloc trailer (truncated or not a vlloc cache file)".into());
    }
    let u32_at = |i: usize| u32::from_le_bytes(t[i..i + 4].try_into().unwrap_or([0; 4]));
    if u32_at(8) != FORMAT_VERSION {
        return Err(format!("cache format {}, not {FORMAT_VERSION}", u32_at(8)));
    }
    let len = u64::from_le_bytes(t[16..24].try_into().unwrap_or([0; 8]));
    if len != ort.len() as u64 {
        return Err(format!(
            "its trailer says {len} bytes of model, it has {}",
            ort.len()
        ));
    }
    if &t[32..64] != key {
        return Err("made for another model file, runtime or CPU".into());
    }
    if !is_ort_format(ort) {
        return Err("not in ONNX Runtime's format".into());
    }
    Ok((ort, u32_at(24)))
}

/// An entry, mapped, whose trailer, length and key match: the bytes to give ONNX Runtime are
/// [`Entry::ort_bytes`], once [`Entry::is_intact`] (the checksum, left for the caller to
/// compute beside the session's creation: it reads all 254 MB of a ViT-B/32 text tower).
#[derive(Debug)]
pub struct Entry {
    map: Mmap,
    ort_len: usize,
    crc: u32,
}

impl Entry {
    /// Map the entry at `path` and check its trailer (`Ok(None)` when there is none).
    pub fn open(path: &Path, key: &[u8; 32]) -> Result<Option<Entry>, String> {
        let file = match File::open(path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e.to_string()),
        };
        if !file.metadata().map_err(|e| e.to_string())?.is_file() {
            return Err("not a regular file".into());
        }
        // SAFETY: entries are only ever replaced by rename, never written in place, so the
        // mapped bytes do not change while mapped (see the module docs).
        let map = unsafe { Mmap::map(&file) }.map_err(|e| e.to_string())?;
        let (ort, crc) = check_trailer(&map, key)?;
        let ort_len = ort.len();
        Ok(Some(Entry { map, ort_len, crc }))
    }

    /// Whether the ONNX Runtime bytes have the checksum the trailer recorded.
    pub fn is_intact(&self) -> bool {
        crc32fast::hash(self.ort_bytes()) == self.crc
    }

    /// The ONNX Runtime bytes.
    pub fn ort_bytes(&self) -> &[u8] {
        &self.map[..self.ort_len]
    }
}

/// A temporary file in `dir` for a new entry, created (with the directory) to prove the
/// directory writable.
pub fn temp_entry(dir: &Path, key: &CacheKey) -> std::io::Result<PathBuf> {
    std::fs::create_dir_all(dir)?;
    let nonce = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    // Ending in `.ort` as well as the session option: ONNX Runtime picks the format by it.
    let tmp = dir.join(format!(
        ".{}-tmp-{}-{nonce:08x}.ort",
        key.file_name.trim_end_matches(".ort"),
        std::process::id()
    ));
    File::options().write(true).create_new(true).open(&tmp)?;
    Ok(tmp)
}

/// Finish an entry that ONNX Runtime saved to `tmp`: append the trailer, sync, rename to its
/// name in `dir`, and remove the other (stale) entries of the same `.onnx` path.
pub fn finish_entry(dir: &Path, tmp: &Path, key: &CacheKey) -> std::io::Result<PathBuf> {
    let ort = std::fs::read(tmp)?;
    if !is_ort_format(&ort) {
        return Err(std::io::Error::other(
            "ONNX Runtime did not save its own format (no ORTM identifier)",
        ));
    }
    let mut file = File::options().append(true).open(tmp)?;
    file.write_all(&trailer(&ort, &key.key))?;
    file.sync_all()?;
    drop(file);
    let dest = dir.join(&key.file_name);
    std::fs::rename(tmp, &dest)?;
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let name = e.file_name();
            let name = name.to_string_lossy();
            if name.starts_with(&key.prefix) && name.ends_with(".ort") && *name != key.file_name {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
    Ok(dest)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trailer_round_trips_and_catches_damage() {
        let key = [7u8; 32];
        let ort = b"\x14\0\0\0ORTM model bytes".to_vec();
        let mut file = ort.clone();
        file.extend_from_slice(&trailer(&ort, &key));
        assert_eq!(check_entry(&file, &key).unwrap(), &ort[..]);
        assert!(
            check_entry(&file, &[8u8; 32])
                .unwrap_err()
                .contains("another")
        );
        assert!(check_entry(&file[..file.len() - 1], &key).is_err());
        assert!(
            check_entry(&file[..10], &key)
                .unwrap_err()
                .contains("truncated")
        );
        let mut flipped = file.clone();
        flipped[3] ^= 1;
        assert!(
            check_entry(&flipped, &key)
                .unwrap_err()
                .contains("checksum")
        );
        let mut longer = ort.clone();
        longer.push(0);
        longer.extend_from_slice(&trailer(&ort, &key));
        assert!(
            check_entry(&longer, &key)
                .unwrap_err()
                .contains("trailer says")
        );
    }

    #[test]
    fn policy_from_the_environment_value() {
        assert_eq!(SessionCache::default(), SessionCache::Auto);
        let onnx = Path::new("/m/text_model.onnx");
        assert!(SessionCache::Off.dirs(onnx).is_empty());
        assert_eq!(
            SessionCache::Dir("/c".into()).dirs(onnx),
            vec![PathBuf::from("/c")]
        );
        let auto = SessionCache::Auto.dirs(onnx);
        assert_eq!(auto.len(), 1);
        match user_cache_dir() {
            Some(user) => assert_eq!(auto[0], user),
            None => assert_eq!(auto[0], PathBuf::from("/m/.vlloc-cache")),
        }
    }

    #[test]
    fn key_changes_with_the_file_and_the_runtime() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("text_model.onnx");
        std::fs::write(&p, b"one").unwrap();
        let a = CacheKey::of(&p, "1.31.1").unwrap();
        assert!(a.file_name.starts_with("text_model-") && a.file_name.ends_with(".ort"));
        assert_eq!(a.key, CacheKey::of(&p, "1.31.1").unwrap().key);
        assert_ne!(a.key, CacheKey::of(&p, "1.31.0").unwrap().key);
        std::fs::write(&p, b"four").unwrap();
        let b = CacheKey::of(&p, "1.31.1").unwrap();
        assert_ne!(a.key, b.key);
        assert_eq!(a.prefix, b.prefix);
        assert_ne!(a.file_name, b.file_name);
    }
}
