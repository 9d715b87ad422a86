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
//! Where the code is: this file holds the error, the parameters, the distance, the
//! [`HnswIndex`] type and the queries; `files.rs` the on-disk format (the manifest, saving,
//! loading and checking a graph, [`open_for`], and why loading leaks `hnsw_rs`'s loader);
//! `build.rs` building a graph and its lifetime in `hnsw/` ([`build_for_live`]: carrying a
//! graph over to a new generation, removing old graphs, the writer lock).
use std::path::{Path, PathBuf};

use hnsw_rs::anndists::dist::distances::Distance;
use hnsw_rs::prelude::Hnsw;
use serde::{Deserialize, Serialize};

use super::{Pooling, ScanHit};
use crate::store::StoreError;
use crate::store::index_dir::{ScanSlice, Snapshot};
use crate::store::kernels::dot_f32;

mod build;
mod files;
#[cfg(test)]
mod tests;
pub mod verify;

pub use build::{BuildReport, build_for_live};
pub use files::{
    FORMAT_VERSION, HNSW_DIR, MANIFEST_FILE, check_manifest, generation_dir, open_for,
};

use files::Manifest;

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

impl HnswIndex {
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
