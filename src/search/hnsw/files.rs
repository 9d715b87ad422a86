//! The on-disk format of a graph: the manifest, and saving, loading and checking a graph.
//!
//! Loading: `hnsw_rs`'s `HnswIo::load_hnsw` returns a graph that borrows the loader
//! (`Hnsw<'b, ..>` from `&'a mut HnswIo` with `'a: 'b`), to support mmapped data. We load
//! without mmap, so the graph owns every vector and the borrow is only formal; the loader
//! (a path, a name and a counter: no file handle, no mapping) is leaked to obtain a
//! `'static` graph, a few dozen bytes per load. Both dump files are checked against the
//! sizes and CRC-32s in the manifest before `hnsw_rs` reads them, because it asserts (and
//! prints to stdout) on malformed input.
use std::fs::File;
use std::io::Read;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};

use hnsw_rs::prelude::{AnnT, HnswIo};
use serde::{Deserialize, Serialize};

use super::build::{new_graph, owners_of, scan_layout};
use super::{CosineDistance, HnswError, HnswIndex, HnswParams, io_err};
use crate::dataset::bounded::{BoundedReadError, read_bounded};
use crate::store::fs::sync_dir;
use crate::store::index_dir::Snapshot;

/// The folder of HNSW graphs inside an index directory.
pub const HNSW_DIR: &str = "hnsw";
/// The manifest of one graph directory (written last: its presence marks a complete graph).
pub const MANIFEST_FILE: &str = "manifest.json";
/// Version of the manifest and directory layout this module writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// The largest manifest read: it lists a number per view, a few bytes each.
const MAX_MANIFEST_BYTES: u64 = 64 << 20;
/// Base name of the `hnsw_rs` dump files (`graph.hnsw.graph`, `graph.hnsw.data`).
const BASENAME: &str = "graph";

/// A dump file's size and checksum, as recorded in the manifest.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct FileSum {
    pub(super) name: String,
    pub(super) bytes: u64,
    pub(super) crc32: u32,
}

/// One scan as the graph saw it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct ManifestScan {
    pub(super) scan: String,
    /// The segment file's name (inside `vectors/`).
    pub(super) segment: String,
    /// The segment body's CRC-32 (from its header).
    pub(super) checksum: u32,
    /// Rows per view, catalog order (0: no vector).
    pub(super) views: Vec<u32>,
}

/// `manifest.json`: what the graph was built from, and its dump files.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct Manifest {
    pub(super) format: u32,
    pub(super) generation: i64,
    /// The model fingerprint.
    pub(super) model: String,
    pub(super) dim: usize,
    pub(super) rows: usize,
    pub(super) params: HnswParams,
    pub(super) build_seconds: f64,
    pub(super) files: Vec<FileSum>,
    pub(super) scans: Vec<ManifestScan>,
}

impl HnswIndex {
    /// Writes the graph into `dir` (created if needed; should be empty): the two dump files,
    /// fsynced, then the manifest, then the directory is fsynced.
    pub fn save(&self, dir: &Path) -> Result<(), HnswError> {
        std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
        let mut manifest = self.manifest.clone();
        manifest.files.clear();
        if self.manifest.rows > 0 {
            // `file_dump` panics when it cannot create its files: turn that into an error.
            let dumped = catch_unwind(AssertUnwindSafe(|| self.hnsw.file_dump(dir, BASENAME)));
            match dumped {
                Ok(Ok(name)) if name == BASENAME => {}
                Ok(Ok(name)) => {
                    return Err(HnswError::Invalid(format!(
                        "{}: hnsw_rs dumped under another name ({name}): the directory was not empty",
                        dir.display()
                    )));
                }
                Ok(Err(e)) => {
                    return Err(io_err(dir, std::io::Error::other(format!("{e:#}"))));
                }
                Err(_) => {
                    return Err(io_err(
                        dir,
                        std::io::Error::other("hnsw_rs could not create its dump files"),
                    ));
                }
            }
            for suffix in ["hnsw.graph", "hnsw.data"] {
                let name = format!("{BASENAME}.{suffix}");
                let path = dir.join(&name);
                File::open(&path)
                    .and_then(|f| f.sync_all())
                    .map_err(|e| io_err(&path, e))?;
                let (bytes, crc32) = checksum(&path)?;
                manifest.files.push(FileSum { name, bytes, crc32 });
            }
        }
        write_manifest(dir, &manifest)?;
        sync_dir(&dir.join(MANIFEST_FILE))?;
        Ok(())
    }

    /// Loads a graph written by [`HnswIndex::save`], checking the dump files' sizes and
    /// checksums first.
    pub fn load(dir: &Path) -> Result<HnswIndex, HnswError> {
        let manifest = read_manifest(dir)?;
        let mpath = dir.join(MANIFEST_FILE);
        let corrupt = |reason: String| HnswError::Corrupt {
            path: mpath.clone(),
            reason,
        };
        check_rows(&manifest, &mpath)?;
        let hnsw = if manifest.rows == 0 {
            new_graph(&manifest.params, 0)
        } else {
            for suffix in ["hnsw.graph", "hnsw.data"] {
                let name = format!("{BASENAME}.{suffix}");
                let expected = manifest
                    .files
                    .iter()
                    .find(|f| f.name == name)
                    .ok_or_else(|| corrupt(format!("no entry for {name}")))?;
                let path = dir.join(&name);
                if !path.is_file() {
                    return Err(HnswError::Corrupt {
                        path,
                        reason: "missing".into(),
                    });
                }
                let (bytes, crc32) = checksum(&path)?;
                if (bytes, crc32) != (expected.bytes, expected.crc32) {
                    return Err(HnswError::Corrupt {
                        path,
                        reason: format!(
                            "{bytes} bytes with CRC-32 {crc32:08x}, the manifest says {} bytes with {:08x}",
                            expected.bytes, expected.crc32
                        ),
                    });
                }
            }
            // Leaked on purpose: see the module docs (the graph's lifetime is tied to it).
            let loader: &'static mut HnswIo = Box::leak(Box::new(HnswIo::new(dir, BASENAME)));
            let loaded = catch_unwind(AssertUnwindSafe(move || {
                let loader = loader;
                loader.load_hnsw::<f32, CosineDistance>()
            }));
            match loaded {
                Ok(Ok(h)) => h,
                Ok(Err(e)) => return Err(corrupt(format!("hnsw_rs cannot load it: {e:#}"))),
                Err(_) => return Err(corrupt("hnsw_rs failed while loading it".into())),
            }
        };
        if hnsw.get_nb_point() != manifest.rows {
            return Err(corrupt(format!(
                "the graph has {} points, the manifest {} rows",
                hnsw.get_nb_point(),
                manifest.rows
            )));
        }
        // Only now, with `rows` the number of points really loaded: the owner table has one
        // entry per row, and a manifest alone must not decide how large it is.
        let (owners, max_rows_per_view) = owners_of(&manifest.scans);
        let scan_names = manifest.scans.iter().map(|s| s.scan.clone()).collect();
        Ok(HnswIndex {
            hnsw,
            manifest,
            scan_names,
            owners,
            max_rows_per_view,
        })
    }

    /// Checks that the graph was built from exactly `snapshot`'s vectors (same model, scans,
    /// segment files, checksums and rows per view).
    pub fn check(&self, snapshot: &Snapshot, dir: &Path) -> Result<(), HnswError> {
        let stale = |reason: String| HnswError::Stale {
            path: dir.to_path_buf(),
            reason,
        };
        if self.manifest.model != snapshot.config.model.fingerprint
            || self.manifest.dim != snapshot.config.model.dim
        {
            return Err(stale("built with another model".into()));
        }
        if snapshot.scans.len() != snapshot.all_scans.len() {
            return Err(stale("the snapshot holds only some scans".into()));
        }
        let layout = scan_layout(snapshot)?;
        if layout.len() != self.manifest.scans.len() {
            return Err(stale(format!(
                "{} scans in the graph, {} in generation {}",
                self.manifest.scans.len(),
                layout.len(),
                snapshot.generation
            )));
        }
        if let Some((a, b)) = self
            .manifest
            .scans
            .iter()
            .zip(&layout)
            .find(|(a, b)| a != b)
        {
            return Err(stale(format!(
                "scan {} was built from {} ({:08x}), generation {} has {} ({:08x}) for scan {}",
                a.scan, a.segment, a.checksum, snapshot.generation, b.segment, b.checksum, b.scan
            )));
        }
        Ok(())
    }
}

/// A file's size and CRC-32.
pub(super) fn checksum(path: &Path) -> Result<(u64, u32), HnswError> {
    let mut file = File::open(path).map_err(|e| io_err(path, e))?;
    let mut hasher = crc32fast::Hasher::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut bytes = 0u64;
    loop {
        let n = file.read(&mut buf).map_err(|e| io_err(path, e))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
        bytes += n as u64;
    }
    Ok((bytes, hasher.finalize()))
}

/// Writes `dir`'s manifest and fsyncs the file (not the directory).
pub(super) fn write_manifest(dir: &Path, manifest: &Manifest) -> Result<(), HnswError> {
    let path = dir.join(MANIFEST_FILE);
    let text = serde_json::to_string_pretty(manifest)
        .map_err(|e| io_err(&path, std::io::Error::other(e)))?;
    let write = || -> std::io::Result<()> {
        use std::io::Write;
        let mut f = File::create(&path)?;
        f.write_all(text.as_bytes())?;
        f.write_all(b"\n")?;
        f.sync_all()
    };
    write().map_err(|e| io_err(&path, e))
}

/// The checks [`HnswIndex::load`] makes on a manifest before it reads the dump files, on
/// the manifest's text alone; `path` only names the file in errors.
pub fn check_manifest(text: &str, path: &Path) -> Result<(), HnswError> {
    check_rows(&parse_manifest(text, path)?, path)
}

/// The parameters are in range and the rows listed per view add up to the manifest's
/// `rows`. Counted, not expanded: a view may claim up to `u32::MAX` rows.
fn check_rows(manifest: &Manifest, path: &Path) -> Result<(), HnswError> {
    let corrupt = |reason: String| HnswError::Corrupt {
        path: path.to_path_buf(),
        reason,
    };
    manifest
        .params
        .validate()
        .map_err(|e| corrupt(e.to_string()))?;
    let listed: u128 = manifest
        .scans
        .iter()
        .flat_map(|s| &s.views)
        .map(|&n| u128::from(n))
        .sum();
    if listed != manifest.rows as u128 {
        return Err(corrupt(format!(
            "{listed} rows listed per view, {} in total",
            manifest.rows
        )));
    }
    Ok(())
}

/// Reads `dir`'s manifest; one of another format is [`HnswError::Corrupt`].
pub(super) fn read_manifest(dir: &Path) -> Result<Manifest, HnswError> {
    let path = dir.join(MANIFEST_FILE);
    let corrupt = |reason: String| HnswError::Corrupt {
        path: path.clone(),
        reason,
    };
    let bytes = read_bounded(&path, MAX_MANIFEST_BYTES).map_err(|e| match e {
        BoundedReadError::Io(e) => io_err(&path, e),
        BoundedReadError::NotRegular => corrupt("not a regular file".into()),
        BoundedReadError::TooLarge { bytes } => corrupt(format!(
            "{bytes} bytes, over the {} MiB a manifest may have",
            MAX_MANIFEST_BYTES >> 20
        )),
    })?;
    let text = String::from_utf8(bytes).map_err(|e| corrupt(format!("not UTF-8: {e}")))?;
    parse_manifest(&text, &path)
}

/// Parses a manifest's text; `path` only names the file in errors.
fn parse_manifest(text: &str, path: &Path) -> Result<Manifest, HnswError> {
    let path = path.to_path_buf();
    let value: serde_json::Value = serde_json::from_str(text).map_err(|e| HnswError::Corrupt {
        path: path.clone(),
        reason: format!("not JSON: {e}"),
    })?;
    let format = value.get("format").and_then(|f| f.as_u64());
    if format != Some(FORMAT_VERSION as u64) {
        return Err(HnswError::Corrupt {
            path,
            reason: format!(
                "format {}, this vlloc reads format {FORMAT_VERSION} (the next `vlloc index` rebuilds it)",
                format.map_or("missing".to_string(), |f| f.to_string())
            ),
        });
    }
    serde_json::from_value(value).map_err(|e| HnswError::Corrupt {
        path,
        reason: e.to_string(),
    })
}

/// Where the graph of `generation` lives.
pub fn generation_dir(root: &Path, generation: i64) -> PathBuf {
    root.join(HNSW_DIR).join(format!("g{generation}"))
}

/// Loads the graph of `snapshot`'s generation from the index directory `root` and checks
/// it against the snapshot. [`HnswError::Missing`] when there is none.
pub fn open_for(root: &Path, snapshot: &Snapshot) -> Result<HnswIndex, HnswError> {
    let dir = generation_dir(root, snapshot.generation);
    if !dir.join(MANIFEST_FILE).is_file() {
        return Err(HnswError::Missing {
            dir,
            generation: snapshot.generation,
        });
    }
    let index = HnswIndex::load(&dir)?;
    index.check(snapshot, &dir)?;
    Ok(index)
}
