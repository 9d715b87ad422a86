//! Approximate search across every scan of an index: an HNSW graph (`hnsw_rs`) over all rows.
//!
//! Exact cross-scan search ([`super::search_all_scans`]) reads every row of the index for
//! every query. For `vlloc locate --approx` (and `"approx": true` in `vlloc serve`) the
//! indexer also builds a Hierarchical Navigable Small World graph over the rows of the live
//! generation, right after it commits; a query then visits a few thousand rows instead of
//! all of them.
//!
//! What it reads and writes:
//!
//! ```text
//! DIR/hnsw/g<N>/manifest.json     what the graph was built from (see below), written last
//! DIR/hnsw/g<N>/graph.hnsw.graph  the graph (hnsw_rs dump)
//! DIR/hnsw/g<N>/graph.hnsw.data   the rows as f32 (hnsw_rs dump)
//! DIR/hnsw/.g<N>.tmp-<pid>/       a graph being written (removed by the next build)
//! ```
//!
//! - **Rows.** Every row of every scan is a point, numbered in snapshot order (scans by id,
//!   views in catalog order, a view's crops in order); the manifest keeps each scan's row
//!   count per view, so a point maps back to (scan, view). f16 stores are converted to f32.
//! - **Distance.** `1 − dot` on the L2-normalised rows (cosine), computed with the store's
//!   own dot product and clamped at 0. `hnsw_rs`'s `DistDot` computes the same but asserts
//!   `dot ≤ 1`, which rounding breaks for a query equal to a stored row (or f16 rows whose
//!   norm is a hair over 1), and it sums sequentially; hence [`CosineDistance`].
//! - **Views with several vectors (crops).** A view's score is the max over its crops
//!   (or the mean, `--pooling mean`). The graph returns rows; [`search_all_scans_approx`]
//!   asks it for at least `k × crops` rows (and `ef_search`), keeps every view among them
//!   as a candidate, rescores each candidate *exactly* from the snapshot's mmapped rows
//!   with the requested pooling, and ranks the candidates. Scores are therefore the exact
//!   scores; only which views are considered is approximate.
//! - **Probabilities.** Exact search normalises over every view of the index (a
//!   log-sum-exp over all of them), which needs the dot product of every row: exactly the
//!   pass `--approx` exists to avoid. Under `--approx` the normaliser is the log-sum-exp
//!   over the candidate views (at least `ef_search` rows' worth), so a probability is the
//!   softmax among the candidates: an upper bound of the exact one, equal to it when the
//!   views the graph did not return hold negligible mass (with CLIP's logit scale of 100 a
//!   cosine 0.05 below the best weighs e⁻⁵ ≈ 0.7 %).
//!
//! Crash safety and lifetime. The graph is derived data: the catalog commit is the only
//! commit point of a generation, and the graph never takes part in it. [`build_for_live`]
//! runs after [`crate::store::index_dir::Writer::commit`], under the index's writer lock,
//! from a fresh snapshot of the live generation. It writes the graph into a temporary
//! directory, fsyncs it, writes the manifest last and renames the directory to `g<N>`, so
//! `g<N>/manifest.json` exists only for a complete graph; then it removes every other entry
//! of `hnsw/` (older generations' graphs, leftovers of killed builds); failing to remove one
//! is a warning. A crash before the rename leaves generation N without a graph:
//! `--approx` then searches exactly and says so in one warning ([`open_for`] reports
//! [`HnswError::Missing`]), and the next `vlloc index` builds it. A rerun that changes
//! nothing (same segments) links the previous graph's files instead of rebuilding.
//! The manifest names the segment files and checksums the graph was built from, and a
//! graph is only used for a snapshot whose scans match it exactly.
//!
//! Why a manifest and not a catalog table: the catalog holds the generations and is the
//! one place a commit happens; a row recording the graph would be a second source of truth
//! that a crash (between the rename and the row) or a hand-deleted directory could make
//! disagree with the files. A manifest inside the directory that is renamed into place
//! cannot disagree with what it describes, and it keeps the HNSW out of the schema.
//!
//! Loading: `hnsw_rs`'s `HnswIo::load_hnsw` returns a graph that borrows the loader
//! (`Hnsw<'b, ..>` from `&'a mut HnswIo` with `'a: 'b`), to support mmapped data. We load
//! without mmap, so the graph owns every vector and the borrow is only formal; the loader
//! (a path, a name and a counter: no file handle, no mapping) is leaked to obtain a
//! `'static` graph, a few dozen bytes per load. Both dump files are checked against the
//! sizes and CRC-32s in the manifest before `hnsw_rs` reads them, because it asserts (and
//! prints to stdout) on malformed input.
use std::fs::{File, OpenOptions};
use std::io::Read;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::time::Instant;

use hnsw_rs::anndists::dist::distances::Distance;
use hnsw_rs::prelude::{AnnT, Hnsw, HnswIo};
use serde::{Deserialize, Serialize};

use super::{Pooling, ScanHit};
use crate::store::StoreError;
use crate::store::index_dir::{IndexReader, LOCK_FILE, ScanSlice, Snapshot};
use crate::store::vectors::{dot_f32, sync_dir};

/// The folder of HNSW graphs inside an index directory.
pub const HNSW_DIR: &str = "hnsw";
/// The manifest of one graph directory (written last: its presence marks a complete graph).
pub const MANIFEST_FILE: &str = "manifest.json";
/// Version of the manifest and directory layout this module writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// Base name of the `hnsw_rs` dump files (`graph.hnsw.graph`, `graph.hnsw.data`).
const BASENAME: &str = "graph";
/// Layers of the graph. `hnsw_rs` only dumps graphs created with its maximum (16). A node
/// reaches layer l with probability M^−l, so the top layers stay empty in practice.
const MAX_LAYER: usize = 16;

/// Why a graph could not be built, written or used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum HnswError {
    /// The live generation has no graph (never built, or the build was interrupted).
    #[error(
        "{}: no HNSW graph for generation {generation} (the indexer was interrupted before writing it, or the index predates it); the next `vlloc index` builds it",
        dir.display()
    )]
    Missing {
        /// The directory that would hold it.
        dir: PathBuf,
        /// The generation.
        generation: i64,
    },
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What the operating system said.
        source: std::io::Error,
    },
    /// A graph file is damaged or was written by another version.
    #[error("{}: corrupt HNSW graph: {reason}", path.display())]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The graph was built from other vectors than the snapshot's.
    #[error("{}: the HNSW graph does not match the index: {reason}", path.display())]
    Stale {
        /// The graph directory.
        path: PathBuf,
        /// What differs.
        reason: String,
    },
    /// Parameters out of range, or a snapshot that cannot be indexed.
    #[error("{0}")]
    Invalid(String),
    /// Reading the index failed (or its writer lock is held).
    #[error(transparent)]
    Store(#[from] StoreError),
}

fn io_err(path: &Path, source: std::io::Error) -> HnswError {
    HnswError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Construction and search parameters.
///
/// The defaults were chosen on 10,000 clustered 512-d unit vectors (100 fake scans of
/// 2 rooms × 50 views, `tests/it/hnsw.rs` `measure`) on 2 cores:
/// - `M` = 16 links per node (32 on layer 0): 24 or 32 found the same neighbours at the
///   same `ef_search` and cost more time per query and more memory.
/// - `ef_construction` = 200: with 100, queries needed `ef_search` 96 for the recall that
///   64 gives here, and 1–7 % of queries at low `ef_search` missed their building
///   entirely (clusters poorly linked); 200 costs ~3× the build CPU (~8 s for 10k rows,
///   small next to encoding those views) for a graph that does not strand them.
/// - `ef_search` = 64: recall@10 1.0 there at about half the exact pass's time; 32 gave
///   0.999. A query asks for at least `max(ef_search, k × crops)` rows, so a large `k`
///   widens the search by itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HnswParams {
    /// `M`: links kept per node and layer (twice that on layer 0); 2..=255.
    pub max_nb_connection: usize,
    /// Candidate list size while inserting (≥ 1).
    pub ef_construction: usize,
    /// Candidate list size while searching (≥ 1); also the minimum number of rows asked.
    pub ef_search: usize,
}

impl Default for HnswParams {
    fn default() -> Self {
        HnswParams {
            max_nb_connection: 16,
            ef_construction: 200,
            ef_search: 64,
        }
    }
}

impl HnswParams {
    /// Checks the ranges `hnsw_rs` accepts (it exits the process on `M` > 256).
    pub fn validate(&self) -> Result<(), HnswError> {
        if !(2..=255).contains(&self.max_nb_connection) {
            return Err(HnswError::Invalid(format!(
                "HNSW max_nb_connection (M) must be between 2 and 255, got {}",
                self.max_nb_connection
            )));
        }
        if self.ef_construction == 0 || self.ef_search == 0 {
            return Err(HnswError::Invalid(
                "HNSW ef_construction and ef_search must be at least 1".into(),
            ));
        }
        Ok(())
    }
}

/// `1 − dot(a, b)`, clamped at 0: cosine distance of L2-normalised rows.
#[derive(Debug, Default, Clone, Copy)]
pub struct CosineDistance;

impl Distance<f32> for CosineDistance {
    fn eval(&self, va: &[f32], vb: &[f32]) -> f32 {
        (1.0 - dot_f32(va, vb)).max(0.0)
    }
}

/// A dump file's size and checksum, as recorded in the manifest.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileSum {
    name: String,
    bytes: u64,
    crc32: u32,
}

/// One scan as the graph saw it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ManifestScan {
    scan: String,
    /// The segment file's name (inside `vectors/`).
    segment: String,
    /// The segment body's CRC-32 (from its header).
    checksum: u32,
    /// Rows per view, catalog order (0: no vector).
    views: Vec<u32>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Manifest {
    format: u32,
    generation: i64,
    /// The model fingerprint.
    model: String,
    dim: usize,
    rows: usize,
    params: HnswParams,
    build_seconds: f64,
    files: Vec<FileSum>,
    scans: Vec<ManifestScan>,
}

/// An HNSW graph over every row of one snapshot, with the map from rows back to views.
pub struct HnswIndex {
    hnsw: Hnsw<'static, f32, CosineDistance>,
    manifest: Manifest,
    scan_names: Vec<String>,
    /// Per row: (scan index in `scan_names`, view index in the scan).
    owners: Vec<(u32, u32)>,
    /// Most rows any view has (crops), ≥ 1.
    max_rows_per_view: usize,
}

fn scan_layout(snapshot: &Snapshot) -> Result<Vec<ManifestScan>, HnswError> {
    snapshot
        .scans
        .iter()
        .map(|(id, slice)| {
            let mut expected = 0;
            let mut views = Vec::with_capacity(slice.rows.len());
            for r in &slice.rows {
                // Rows of a segment are contiguous in view order (failed views have none).
                if r.start != expected && !r.is_empty() {
                    return Err(HnswError::Invalid(format!(
                        "scan {id}: rows of {} are not in view order",
                        slice.vectors.path().display()
                    )));
                }
                expected = r.end.max(expected);
                views.push(r.len() as u32);
            }
            Ok(ManifestScan {
                scan: id.clone(),
                segment: slice
                    .vectors
                    .path()
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default(),
                checksum: slice.vectors.header().checksum,
                views,
            })
        })
        .collect()
}

fn owners_of(scans: &[ManifestScan]) -> (Vec<(u32, u32)>, usize) {
    let mut owners = Vec::new();
    let mut max_rows = 1;
    for (si, s) in scans.iter().enumerate() {
        for (vi, &n) in s.views.iter().enumerate() {
            max_rows = max_rows.max(n as usize);
            owners.extend(std::iter::repeat_n((si as u32, vi as u32), n as usize));
        }
    }
    (owners, max_rows)
}

fn new_graph(params: &HnswParams, rows: usize) -> Hnsw<'static, f32, CosineDistance> {
    Hnsw::new(
        params.max_nb_connection,
        rows.max(1),
        MAX_LAYER,
        params.ef_construction,
        CosineDistance,
    )
}

impl HnswIndex {
    /// Builds the graph over every row of `snapshot` (which must hold every scan of its
    /// generation), inserting in parallel on rayon's pool.
    pub fn build(snapshot: &Snapshot, params: &HnswParams) -> Result<HnswIndex, HnswError> {
        params.validate()?;
        if snapshot.scans.len() != snapshot.all_scans.len() {
            return Err(HnswError::Invalid(format!(
                "an HNSW graph covers every scan: the snapshot has {} of generation {}'s {} scans",
                snapshot.scans.len(),
                snapshot.generation,
                snapshot.all_scans.len()
            )));
        }
        let started = Instant::now();
        let dim = snapshot.config.model.dim;
        let scans = scan_layout(snapshot)?;
        let (owners, max_rows_per_view) = owners_of(&scans);
        let rows = owners.len();
        // The rows as f32: borrowed from the map for f32 stores, converted for f16. Each
        // scan's rows are contiguous from 0 (checked by `scan_layout`).
        let slices: Vec<&ScanSlice> = snapshot.scans.values().collect();
        let ends: Vec<usize> = slices.iter().map(|s| s.row_end).collect();
        let converted: Vec<Option<Vec<f32>>> = slices
            .iter()
            .zip(&ends)
            .map(|(s, &end)| {
                s.vectors
                    .f16_rows(0, end)
                    .map(|h| h.iter().map(|x| x.to_f32()).collect())
            })
            .collect();
        let mut parts: Vec<&[f32]> = Vec::with_capacity(slices.len());
        for ((slice, &end), conv) in slices.iter().zip(&ends).zip(&converted) {
            let part = conv
                .as_deref()
                .or_else(|| slice.vectors.f32_rows(0, end))
                .ok_or_else(|| {
                    HnswError::Invalid(format!(
                        "{}: rows are not readable as f32 or f16",
                        slice.vectors.path().display()
                    ))
                })?;
            parts.push(part);
        }
        let mut points: Vec<(&[f32], usize)> = Vec::with_capacity(rows);
        for part in parts {
            for row in part.chunks_exact(dim) {
                points.push((row, points.len()));
            }
        }
        if points.len() != rows {
            return Err(HnswError::Invalid(format!(
                "generation {}: {} rows in the segments, {} listed by the catalog",
                snapshot.generation,
                points.len(),
                rows
            )));
        }
        let mut hnsw = new_graph(params, rows);
        if !points.is_empty() {
            hnsw.parallel_insert_slice(&points);
        }
        hnsw.set_searching_mode(true);
        let scan_names = scans.iter().map(|s| s.scan.clone()).collect();
        Ok(HnswIndex {
            hnsw,
            manifest: Manifest {
                format: FORMAT_VERSION,
                generation: snapshot.generation,
                model: snapshot.config.model.fingerprint.clone(),
                dim,
                rows,
                params: *params,
                build_seconds: started.elapsed().as_secs_f64(),
                files: Vec::new(),
                scans,
            },
            scan_names,
            owners,
            max_rows_per_view,
        })
    }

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
        manifest
            .params
            .validate()
            .map_err(|e| corrupt(e.to_string()))?;
        let (owners, max_rows_per_view) = owners_of(&manifest.scans);
        if owners.len() != manifest.rows {
            return Err(corrupt(format!(
                "{} rows listed per view, {} in total",
                owners.len(),
                manifest.rows
            )));
        }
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

    /// The generation the graph was built (or carried over) for.
    pub fn generation(&self) -> i64 {
        self.manifest.generation
    }

    /// Rows (points) in the graph.
    pub fn rows(&self) -> usize {
        self.manifest.rows
    }

    /// Embedding dimension.
    pub fn dim(&self) -> usize {
        self.manifest.dim
    }

    /// The parameters it was built with (and searches with by default).
    pub fn params(&self) -> &HnswParams {
        &self.manifest.params
    }

    /// Seconds the build took.
    pub fn build_seconds(&self) -> f64 {
        self.manifest.build_seconds
    }

    /// The scans, in row order.
    pub fn scans(&self) -> &[String] {
        &self.scan_names
    }

    /// The graph's nearest rows: (row, cosine) best first, at least `n` rows asked with a
    /// candidate list of `max(ef, n)`. Empty for a query of the wrong dimension.
    pub fn search_rows(&self, query: &[f32], n: usize, ef: usize) -> Vec<(usize, f32)> {
        debug_assert_eq!(query.len(), self.manifest.dim);
        if query.len() != self.manifest.dim || self.manifest.rows == 0 || n == 0 {
            return Vec::new();
        }
        let n = n.min(self.manifest.rows);
        let mut found: Vec<(usize, f32)> = self
            .hnsw
            .search(query, n, ef.max(n))
            .into_iter()
            .filter(|nb| nb.d_id < self.owners.len())
            .map(|nb| (nb.d_id, 1.0 - nb.distance))
            .collect();
        found.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        found
    }

    /// The `k` best views by the graph alone (max over a view's crops, cosines computed on
    /// the graph's f32 copy of the rows), with the default `ef_search`.
    pub fn search(&self, query: &[f32], k: usize) -> Vec<ScanHit> {
        self.search_with_ef(query, k, self.manifest.params.ef_search)
    }

    /// [`HnswIndex::search`] with another `ef_search`.
    pub fn search_with_ef(&self, query: &[f32], k: usize, ef: usize) -> Vec<ScanHit> {
        let n = k.saturating_mul(self.max_rows_per_view).max(ef);
        let mut seen = std::collections::HashSet::new();
        let mut hits = Vec::with_capacity(k);
        for (row, score) in self.search_rows(query, n, ef) {
            let (si, vi) = self.owners[row];
            if hits.len() < k && seen.insert((si, vi)) {
                hits.push(ScanHit {
                    scan: self.scan_names[si as usize].clone(),
                    view: vi as usize,
                    score,
                });
            }
        }
        hits
    }

    /// Candidate views for a query: every view among the graph's nearest rows.
    fn candidates(&self, query: &[f32], k: usize, ef: usize) -> Vec<(u32, u32)> {
        let n = k.saturating_mul(self.max_rows_per_view).max(ef);
        let mut views: Vec<(u32, u32)> = self
            .search_rows(query, n, ef)
            .into_iter()
            .map(|(row, _)| self.owners[row])
            .collect();
        views.sort_unstable();
        views.dedup();
        views
    }
}

/// Cross-scan search through the graph, with the same output as
/// [`super::search_all_scans`]: the `k` best views (best first, ties by scan then view
/// order) with exact pooled scores, and the log-sum-exp of `logit_scale * score` over the
/// candidate views (see the module docs on what that makes of probabilities).
/// `index` must have been checked against `snapshot` ([`HnswIndex::check`]; [`open_for`]
/// does it).
pub fn search_all_scans_approx(
    snapshot: &Snapshot,
    index: &HnswIndex,
    query: &[f32],
    k: usize,
    pooling: Pooling,
    logit_scale: f32,
) -> Result<(Vec<ScanHit>, f32), HnswError> {
    search_all_scans_approx_ef(
        snapshot,
        index,
        query,
        k,
        pooling,
        logit_scale,
        index.params().ef_search,
    )
}

/// [`search_all_scans_approx`] with another `ef_search`.
pub fn search_all_scans_approx_ef(
    snapshot: &Snapshot,
    index: &HnswIndex,
    query: &[f32],
    k: usize,
    pooling: Pooling,
    logit_scale: f32,
    ef: usize,
) -> Result<(Vec<ScanHit>, f32), HnswError> {
    let slices: Vec<&ScanSlice> = snapshot.scans.values().collect();
    if slices.len() != index.scan_names.len()
        || snapshot
            .scans
            .keys()
            .zip(&index.scan_names)
            .any(|(a, b)| a != b)
    {
        return Err(HnswError::Stale {
            path: PathBuf::from(HNSW_DIR),
            reason: format!(
                "the graph covers {} scans, the snapshot of generation {} has {}",
                index.scan_names.len(),
                snapshot.generation,
                slices.len()
            ),
        });
    }
    let mut scored: Vec<(f32, u32, u32)> = Vec::new();
    let mut dots = Vec::new();
    for (si, vi) in index.candidates(query, k, ef) {
        let Some(rows) = slices[si as usize].rows.get(vi as usize) else {
            continue;
        };
        if rows.is_empty() || query.len() != slices[si as usize].vectors.dim() {
            continue;
        }
        dots.resize(rows.len(), 0.0);
        slices[si as usize]
            .vectors
            .dot_rows(rows.start, rows.end, query, &mut dots);
        let score = match pooling {
            Pooling::Max => dots.iter().copied().fold(f32::NEG_INFINITY, f32::max),
            Pooling::Mean => dots.iter().sum::<f32>() / dots.len() as f32,
        };
        scored.push((score, si, vi));
    }
    scored.sort_by(|a, b| b.0.total_cmp(&a.0).then((a.1, a.2).cmp(&(b.1, b.2))));
    let max = scored
        .first()
        .map_or(f32::NEG_INFINITY, |s| s.0 * logit_scale);
    let sum: f64 = scored
        .iter()
        .map(|s| ((s.0 * logit_scale - max) as f64).exp())
        .sum();
    let log_norm = max + (sum.ln() as f32);
    scored.truncate(k);
    let hits = scored
        .into_iter()
        .map(|(score, si, vi)| ScanHit {
            scan: index.scan_names[si as usize].clone(),
            view: vi as usize,
            score,
        })
        .collect();
    Ok((hits, log_norm))
}

fn checksum(path: &Path) -> Result<(u64, u32), HnswError> {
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

fn write_manifest(dir: &Path, manifest: &Manifest) -> Result<(), HnswError> {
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

fn read_manifest(dir: &Path) -> Result<Manifest, HnswError> {
    let path = dir.join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| io_err(&path, e))?;
    let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| HnswError::Corrupt {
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

/// What [`build_for_live`] did.
#[derive(Debug, Clone, Serialize)]
pub struct BuildReport {
    /// The generation the graph serves.
    pub generation: i64,
    /// Its directory.
    pub dir: PathBuf,
    /// Rows in the graph.
    pub rows: usize,
    /// How it came to be: `built`, `linked` (the previous graph covers the same vectors)
    /// or `present` (already there).
    pub action: &'static str,
    /// Seconds spent (building, or linking).
    pub seconds: f64,
    /// Non-fatal problems (old graphs that could not be removed).
    pub warnings: Vec<String>,
}

/// Takes the index's writer lock (the same `LOCK` file [`crate::store::index_dir::Writer`]
/// holds), so only one process writes `hnsw/` at a time.
fn lock(root: &Path) -> Result<File, HnswError> {
    let path = root.join(LOCK_FILE);
    let file = OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(|e| io_err(&path, e))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => Err(StoreError::Locked { path }.into()),
        Err(std::fs::TryLockError::Error(e)) => Err(io_err(&path, e)),
    }
}

/// Builds (or carries over) the graph of the index's live generation and makes it the only
/// one in `DIR/hnsw/`. Called by `vlloc index` after each commit; safe to call any time.
pub fn build_for_live(root: &Path, params: &HnswParams) -> Result<BuildReport, HnswError> {
    params.validate()?;
    let _lock = lock(root)?;
    let snapshot = IndexReader::open(root)?.snapshot(None)?;
    let generation = snapshot.generation;
    let hdir = root.join(HNSW_DIR);
    std::fs::create_dir_all(&hdir).map_err(|e| io_err(&hdir, e))?;
    let target = generation_dir(root, generation);
    let started = Instant::now();
    let mut warnings = Vec::new();
    let present = target.join(MANIFEST_FILE).is_file()
        && read_manifest(&target).is_ok_and(|m| m.params == *params)
        && HnswIndex::load(&target).is_ok_and(|h| h.check(&snapshot, &target).is_ok());
    let (action, rows) = if present {
        ("present", snapshot_rows(&snapshot))
    } else {
        if target.exists() {
            std::fs::remove_dir_all(&target).map_err(|e| io_err(&target, e))?;
        }
        let tmp = hdir.join(format!(".g{generation}.tmp-{}", std::process::id()));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(|e| io_err(&tmp, e))?;
        }
        let layout = scan_layout(&snapshot)?;
        let linked = reusable(&hdir, &snapshot, &layout, params)
            .is_some_and(|(src, manifest)| link_graph(&src, &tmp, manifest, generation).is_ok());
        let action = if linked {
            "linked"
        } else {
            // No graph of the same vectors, or its files fail their checksums: build.
            if tmp.exists() {
                std::fs::remove_dir_all(&tmp).map_err(|e| io_err(&tmp, e))?;
            }
            HnswIndex::build(&snapshot, params)?.save(&tmp)?;
            "built"
        };
        crate::store::failpoint::hit("hnsw-written");
        std::fs::rename(&tmp, &target).map_err(|e| io_err(&target, e))?;
        sync_dir(&target)?;
        (action, snapshot_rows(&snapshot))
    };
    // Only the live generation's graph is kept; readers hold theirs in memory.
    let keep = target.file_name().map(|n| n.to_os_string());
    let entries = std::fs::read_dir(&hdir).map_err(|e| io_err(&hdir, e))?;
    for entry in entries.flatten() {
        if Some(entry.file_name()) == keep {
            continue;
        }
        let path = entry.path();
        let removed = if path.is_dir() {
            std::fs::remove_dir_all(&path)
        } else {
            std::fs::remove_file(&path)
        };
        if let Err(e) = removed {
            warnings.push(format!(
                "cannot remove the old HNSW graph {} (will retry next run): {e}",
                path.display()
            ));
        }
    }
    Ok(BuildReport {
        generation,
        dir: target,
        rows,
        action,
        seconds: started.elapsed().as_secs_f64(),
        warnings,
    })
}

fn snapshot_rows(snapshot: &Snapshot) -> usize {
    snapshot
        .scans
        .values()
        .flat_map(|s| s.rows.iter().map(|r| r.len()))
        .sum()
}

/// Another generation's graph built from exactly these vectors with these parameters.
fn reusable(
    hdir: &Path,
    snapshot: &Snapshot,
    layout: &[ManifestScan],
    params: &HnswParams,
) -> Option<(PathBuf, Manifest)> {
    let entries = std::fs::read_dir(hdir).ok()?;
    entries.flatten().find_map(|entry| {
        let name = entry.file_name().to_string_lossy().into_owned();
        if !name.starts_with('g') {
            return None;
        }
        let dir = entry.path();
        let m = read_manifest(&dir).ok()?;
        (m.params == *params
            && m.model == snapshot.config.model.fingerprint
            && m.dim == snapshot.config.model.dim
            && m.scans == layout)
            .then_some((dir, m))
    })
}

/// Hard-links (or copies) `src`'s dump files into `dst` and writes a manifest for `generation`.
fn link_graph(
    src: &Path,
    dst: &Path,
    mut manifest: Manifest,
    generation: i64,
) -> Result<(), HnswError> {
    std::fs::create_dir_all(dst).map_err(|e| io_err(dst, e))?;
    for f in &manifest.files {
        let (from, to) = (src.join(&f.name), dst.join(&f.name));
        if std::fs::hard_link(&from, &to).is_err() {
            std::fs::copy(&from, &to).map_err(|e| io_err(&from, e))?;
            File::open(&to)
                .and_then(|f| f.sync_all())
                .map_err(|e| io_err(&to, e))?;
        }
        let (bytes, crc32) = checksum(&to)?;
        if (bytes, crc32) != (f.bytes, f.crc32) {
            return Err(HnswError::Corrupt {
                path: from,
                reason: "does not match its manifest".into(),
            });
        }
    }
    manifest.generation = generation;
    write_manifest(dst, &manifest)?;
    sync_dir(&dst.join(MANIFEST_FILE))
        .map_err(HnswError::from)
        .map(|_| ())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{Edge, Scan, View};
    use crate::graph::DistMatrix;
    use crate::search::search_all_scans;
    use crate::store::index_dir::{IndexConfig, ModelInfo, ViewEntry, ViewVectors, Writer};
    use crate::store::synthetic::{Spec, normalize, write_store};
    use crate::store::vectors::Dtype;

    fn small(dtype: Dtype, crops: usize) -> Spec {
        Spec {
            scans: 4,
            views_per_scan: 30,
            rooms_per_scan: 3,
            dim: 16,
            vectors_per_view: crops,
            dtype,
            uniform: false,
            seed: 3,
            model: None,
        }
    }

    fn snapshot(root: &Path) -> Snapshot {
        IndexReader::open(root).unwrap().snapshot(None).unwrap()
    }

    #[test]
    fn parameters_out_of_range_are_errors_not_exits() {
        for bad in [
            HnswParams {
                max_nb_connection: 300,
                ..HnswParams::default()
            },
            HnswParams {
                max_nb_connection: 1,
                ..HnswParams::default()
            },
            HnswParams {
                ef_search: 0,
                ..HnswParams::default()
            },
        ] {
            assert!(matches!(bad.validate(), Err(HnswError::Invalid(_))));
        }
        HnswParams::default().validate().unwrap();
    }

    #[test]
    fn the_distance_never_goes_negative() {
        let mut v: Vec<f32> = (0..512).map(|i| ((i * 37 % 101) as f32).sin()).collect();
        normalize(&mut v);
        assert_eq!(CosineDistance.eval(&v, &v), 0.0);
        let (a, b) = ([1.0, 0.0], [0.0, 1.0]);
        assert_eq!(CosineDistance.eval(&a, &b), 1.0);
        assert_eq!(CosineDistance.eval(&a, &[-1.0, 0.0]), 2.0);
    }

    #[test]
    fn build_save_load_search_round_trip_with_crops_and_f16() {
        for (dtype, crops) in [(Dtype::F32, 1), (Dtype::F16, 1), (Dtype::F32, 3)] {
            let dir = tempfile::tempdir().unwrap();
            write_store(dir.path(), &small(dtype, crops)).unwrap();
            let snap = snapshot(dir.path());
            let built = HnswIndex::build(&snap, &HnswParams::default()).unwrap();
            assert_eq!(built.rows(), 4 * 30 * crops);
            let gdir = dir.path().join("g");
            built.save(&gdir).unwrap();
            let loaded = HnswIndex::load(&gdir).unwrap();
            loaded.check(&snap, &gdir).unwrap();
            assert_eq!(loaded.scans(), built.scans());
            for (si, (scan, slice)) in snap.scans.iter().enumerate().take(2) {
                let q = slice.vectors.row(slice.rows[7].start);
                // A stored row finds its own view first, before and after the reload.
                for graph in [&built, &loaded] {
                    let hits = graph.search(&q, 5);
                    assert_eq!((hits[0].scan.as_str(), hits[0].view), (scan.as_str(), 7));
                    assert!(hits.len() == 5 && hits.windows(2).all(|w| w[0].score >= w[1].score));
                }
                let (exact, exact_norm) = search_all_scans(&snap, &q, 10, Pooling::Max, 100.0);
                let (approx, norm) =
                    search_all_scans_approx(&snap, &loaded, &q, 10, Pooling::Max, 100.0).unwrap();
                // 120 views, ef_search 64 rows: the graph finds the exact top 10.
                assert_eq!(approx, exact, "{dtype:?} crops {crops} scan {si}");
                assert!(norm <= exact_norm + 1e-4);
                let (mean, _) =
                    search_all_scans_approx(&snap, &loaded, &q, 3, Pooling::Mean, 100.0).unwrap();
                let (exact_mean, _) = search_all_scans(&snap, &q, 3, Pooling::Mean, 100.0);
                assert_eq!(mean, exact_mean, "mean pooling rescored exactly");
            }
        }
    }

    fn chain(id: &str, n: usize) -> Scan {
        Scan {
            id: id.into(),
            records: n,
            views: (0..n)
                .map(|i| View {
                    id: format!("{id}{i}"),
                    record: i,
                    position: [i as f64, 0.0, 0.0],
                    height: None,
                    region: None,
                })
                .collect(),
            edges: (1..n)
                .map(|i| Edge {
                    a: i - 1,
                    b: i,
                    length: 1.0,
                })
                .collect(),
            levels: vec![],
            regions: vec![],
            region_source: None,
        }
    }

    /// One scan of `n` views, `failed` of which have no vector.
    fn write_with_failures(root: &Path, n: usize, failed: &[usize]) {
        let config = IndexConfig {
            model: ModelInfo {
                name: "t".into(),
                fingerprint: hex::encode([1u8; 32]),
                dim: 4,
                logit_scale: 100.0,
            },
            view_mode: "pano".into(),
            vectors_per_view: 1,
            dtype: Dtype::F32,
        };
        let scan = chain("S", n);
        let mut w = Writer::begin(root, config).unwrap();
        let entries = (0..n)
            .map(|i| ViewEntry {
                content_hash: Some(format!("h{i}")),
                vectors: if failed.contains(&i) {
                    ViewVectors::Failed {
                        path: None,
                        reason: "missing".into(),
                    }
                } else {
                    let mut v = vec![1.0, i as f32, (i * i) as f32 * 0.1, 0.5];
                    normalize(&mut v);
                    ViewVectors::Encoded(v)
                },
            })
            .collect();
        w.write_scan(&scan, DistMatrix::shortest_paths(n, &scan.edges), entries)
            .unwrap();
        w.commit(&serde_json::json!({})).unwrap();
    }

    #[test]
    fn views_without_vectors_map_rows_back_and_an_empty_index_works() {
        let dir = tempfile::tempdir().unwrap();
        write_with_failures(dir.path(), 6, &[0, 3]);
        let snap = snapshot(dir.path());
        let graph = HnswIndex::build(&snap, &HnswParams::default()).unwrap();
        assert_eq!(graph.rows(), 4);
        let q = snap.scans["S"].vectors.row(snap.scans["S"].rows[4].start);
        let (hits, _) =
            search_all_scans_approx(&snap, &graph, &q, 10, Pooling::Max, 100.0).unwrap();
        let views: Vec<usize> = hits.iter().map(|h| h.view).collect();
        assert_eq!(views[0], 4);
        let mut sorted = views.clone();
        sorted.sort();
        assert_eq!(sorted, vec![1, 2, 4, 5], "failed views are never answers");

        let dir = tempfile::tempdir().unwrap();
        write_with_failures(dir.path(), 2, &[0, 1]);
        let report = build_for_live(dir.path(), &HnswParams::default()).unwrap();
        assert_eq!((report.rows, report.action), (0, "built"));
        let snap = snapshot(dir.path());
        let graph = open_for(dir.path(), &snap).unwrap();
        assert!(graph.search(&[1.0, 0.0, 0.0, 0.0], 3).is_empty());
        let (hits, _) =
            search_all_scans_approx(&snap, &graph, &[1.0, 0.0, 0.0, 0.0], 3, Pooling::Max, 1.0)
                .unwrap();
        assert!(hits.is_empty());
    }

    #[test]
    fn build_for_live_writes_once_cleans_up_and_respects_the_writer_lock() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        write_store(root, &small(Dtype::F32, 1)).unwrap();
        let hdir = root.join(HNSW_DIR);
        std::fs::create_dir_all(hdir.join(".g1.tmp-99999")).unwrap();
        std::fs::create_dir_all(hdir.join("g0")).unwrap();
        let first = build_for_live(root, &HnswParams::default()).unwrap();
        assert_eq!((first.generation, first.action), (1, "built"));
        let names = |d: &Path| {
            let mut v: Vec<String> = std::fs::read_dir(d)
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect();
            v.sort();
            v
        };
        assert_eq!(names(&hdir), vec!["g1"]);
        assert_eq!(
            names(&hdir.join("g1")),
            vec!["graph.hnsw.data", "graph.hnsw.graph", "manifest.json"]
        );
        let again = build_for_live(root, &HnswParams::default()).unwrap();
        assert_eq!(again.action, "present");
        // Other parameters: rebuilt, not kept.
        let other = HnswParams {
            max_nb_connection: 8,
            ..HnswParams::default()
        };
        assert_eq!(build_for_live(root, &other).unwrap().action, "built");
        let snap = snapshot(root);
        assert_eq!(open_for(root, &snap).unwrap().params(), &other);
        // A writer holds the lock: refused, nothing touched.
        let writer = Writer::begin(root, snap.config.clone()).unwrap();
        let e = build_for_live(root, &HnswParams::default()).err().unwrap();
        assert!(e.to_string().contains("another `vlloc index`"), "{e}");
        drop(writer);
    }

    #[test]
    fn damaged_or_foreign_graphs_are_errors_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        write_store(root, &small(Dtype::F32, 1)).unwrap();
        build_for_live(root, &HnswParams::default()).unwrap();
        let snap = snapshot(root);
        let g1 = generation_dir(root, 1);
        // Truncated graph file.
        let graph_file = g1.join("graph.hnsw.graph");
        let bytes = std::fs::read(&graph_file).unwrap();
        std::fs::write(&graph_file, &bytes[..bytes.len() / 2]).unwrap();
        let e = open_for(root, &snap).err().unwrap().to_string();
        assert!(
            e.contains("graph.hnsw.graph") && e.contains("corrupt"),
            "{e}"
        );
        std::fs::write(&graph_file, &bytes).unwrap();
        open_for(root, &snap).unwrap();
        // A manifest from the future, or not JSON.
        let manifest = g1.join(MANIFEST_FILE);
        let text = std::fs::read_to_string(&manifest).unwrap();
        std::fs::write(&manifest, text.replace("\"format\": 1", "\"format\": 9")).unwrap();
        let e = open_for(root, &snap).err().unwrap().to_string();
        assert!(e.contains("manifest.json") && e.contains("format 9"), "{e}");
        std::fs::write(&manifest, "{").unwrap();
        let e = open_for(root, &snap).err().unwrap().to_string();
        assert!(e.contains("not JSON"), "{e}");
        std::fs::write(&manifest, &text).unwrap();
        // A graph of other vectors (a generation whose scan changed) is stale.
        let other = tempfile::tempdir().unwrap();
        write_store(
            other.path(),
            &Spec {
                seed: 4,
                ..small(Dtype::F32, 1)
            },
        )
        .unwrap();
        let foreign = snapshot(other.path());
        let e = HnswIndex::load(&g1)
            .unwrap()
            .check(&foreign, &g1)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("does not match the index"), "{e}");
        // No graph at all.
        std::fs::remove_dir_all(&g1).unwrap();
        assert!(matches!(
            open_for(root, &snap),
            Err(HnswError::Missing { generation: 1, .. })
        ));
    }
}
