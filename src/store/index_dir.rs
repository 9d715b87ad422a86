//! An index directory: the catalog, immutable per-scan segment files, one writer, many readers.
//! The one writer holds an `flock` on the directory itself ([`fs::lock_writer`]).
//!
//! ```text
//! DIR/catalog.sqlite            scans, views, regions, edges, distances, models, generations
//! DIR/vectors/<scan>-g<N>.vec   the vectors of one scan, written by generation N
//! ```
//!
//! A run is a generation. Each scan it encodes is written to a new segment file (fsynced,
//! renamed into place) and recorded in the catalog as soon as it is durable, so a killed run
//! loses at most the scan it was on: the next run finds those rows by content hash and copies
//! them instead of encoding again. Nothing a reader looks at changes until [`Writer::commit`],
//! one SQLite transaction that stores the scans' metadata, maps every scan to its segment and
//! marks the generation committed. Readers ([`IndexReader::snapshot`]) read inside one read
//! transaction, so they see either the previous generation or the new one, never a mix.
//! Old segments are removed after a commit, keeping those of the previous generation for
//! readers still using it.
use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use super::catalog::{Catalog, GenerationScan, NewGeneration, SegmentView};
pub use super::catalog::{Failure, ModelInfo};
use super::error::StoreError;
use super::fs;
use super::vectors::{Dtype, VectorFile, VectorWriter};
use crate::dataset::Scan;
use crate::graph::DistMatrix;
pub use crate::model::ModelLocation;

/// The catalog file inside an index directory.
pub const CATALOG_FILE: &str = "catalog.sqlite";
/// The folder of segment files.
pub const VECTORS_DIR: &str = "vectors";

/// What every vector of an index has in common; fixed by the first generation.
#[derive(Debug, Clone, PartialEq)]
pub struct IndexConfig {
    /// The model.
    pub model: ModelInfo,
    /// How a panorama became vectors (`pano`, `squash`, `crops:K:FOV`).
    pub view_mode: String,
    /// Vectors per view (K for crops, else 1).
    pub vectors_per_view: usize,
    /// Storage type of the rows.
    pub dtype: Dtype,
}

/// A view's vectors for [`Writer::write_scan`].
#[derive(Debug, Clone, PartialEq)]
pub enum ViewVectors {
    /// Freshly encoded: `vectors_per_view * dim` values.
    Encoded(Vec<f32>),
    /// Copied from an earlier segment (bytes in the index's dtype).
    Stored(Vec<u8>),
    /// No vector: the image is missing or unreadable.
    Failed {
        /// The file that failed, if there was one.
        path: Option<PathBuf>,
        /// Why.
        reason: String,
    },
}

/// One view's entry for [`Writer::write_scan`].
#[derive(Debug, Clone, PartialEq)]
pub struct ViewEntry {
    /// sha256 of the view's image files (None without an image).
    pub content_hash: Option<String>,
    /// Its vectors.
    pub vectors: ViewVectors,
}

struct PendingScan {
    scan: Scan,
    distances: DistMatrix,
    segment: i64,
}

/// The single writer of an index directory (holds the directory's lock until dropped).
pub struct Writer {
    root: PathBuf,
    catalog: Catalog,
    _lock: File,
    generation: i64,
    previous: Option<i64>,
    config: IndexConfig,
    fingerprint: [u8; 32],
    pending: Vec<PendingScan>,
    failures: Vec<Failure>,
    open_files: HashMap<String, Option<Arc<VectorFile>>>,
    model_location: Option<ModelLocation>,
    phrase_vectors: Vec<(String, Vec<f32>)>,
}

/// Decodes a hex sha256 fingerprint.
pub fn fingerprint_bytes(hex_digest: &str) -> Result<[u8; 32], StoreError> {
    let bytes = hex::decode(hex_digest).map_err(|e| {
        StoreError::Invalid(format!("model fingerprint {hex_digest:?} is not hex: {e}"))
    })?;
    bytes.try_into().map_err(|_| {
        StoreError::Invalid(format!("model fingerprint {hex_digest:?} is not 32 bytes"))
    })
}

/// What [`Writer::commit`] did.
#[derive(Debug, Clone)]
pub struct Commit {
    /// The generation now live.
    pub generation: i64,
    /// Problems after the commit that did not undo it (for the caller to report).
    pub warnings: Vec<String>,
}

/// What [`Writer::write_scan`] (or a bundle's) did with a scan's vectors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SegmentWrite {
    /// A new segment file was written.
    Written,
    /// An existing segment with the same views and contents was reused; nothing was written.
    Reused,
}

/// Where the indexer puts encoded scans: a generation of an index ([`Writer`]) or a bundle
/// (`super::bundle::BundleWriter`). Both find vectors already stored by content hash, so a
/// resumed run copies instead of encoding.
pub trait ScanSink {
    /// Content hashes that may have stored vectors for `scan` (see [`Writer::stored_hashes`]).
    fn stored_hashes(&self, scan: &str) -> Result<HashSet<String>, StoreError>;
    /// The stored vectors of an image with this content hash, checked, as encoded bytes.
    fn stored_vectors(&mut self, content_hash: &str) -> Result<Option<Vec<u8>>, StoreError>;
    /// Makes one scan's vectors durable (see [`Writer::write_scan`]).
    fn write_scan(
        &mut self,
        scan: &Scan,
        distances: DistMatrix,
        views: Vec<ViewEntry>,
    ) -> Result<SegmentWrite, StoreError>;
}

impl ScanSink for Writer {
    fn stored_hashes(&self, scan: &str) -> Result<HashSet<String>, StoreError> {
        Writer::stored_hashes(self, scan)
    }
    fn stored_vectors(&mut self, content_hash: &str) -> Result<Option<Vec<u8>>, StoreError> {
        Writer::stored_vectors(self, content_hash)
    }
    fn write_scan(
        &mut self,
        scan: &Scan,
        distances: DistMatrix,
        views: Vec<ViewEntry>,
    ) -> Result<SegmentWrite, StoreError> {
        Writer::write_scan(self, scan, distances, views)
    }
}

impl Writer {
    /// Takes the lock of `root` (creating the directory), checks `config` against the index,
    /// and starts a new generation.
    pub fn begin(root: &Path, config: IndexConfig) -> Result<Writer, StoreError> {
        fs::create_dir_durably(&root.join(VECTORS_DIR))?;
        let lock = fs::lock_writer(root)?;
        let mut catalog = Catalog::open(&root.join(CATALOG_FILE))?;
        if let Some(existing) = read_config(&catalog)? {
            check_config(root, &existing, &config)?;
        }
        let fingerprint = fingerprint_bytes(&config.model.fingerprint)?;
        // A generation left 'building' by a killed run is dead: we hold the lock now.
        let NewGeneration {
            generation,
            previous,
        } = catalog.begin_generation(&config.model)?;
        Ok(Writer {
            root: root.to_path_buf(),
            catalog,
            _lock: lock,
            generation,
            previous,
            config,
            fingerprint,
            pending: Vec::new(),
            failures: Vec::new(),
            open_files: HashMap::new(),
            model_location: None,
            phrase_vectors: Vec::new(),
        })
    }

    /// Records where the model lives (stored at commit).
    pub fn set_model_location(&mut self, location: ModelLocation) {
        self.model_location = Some(location);
    }

    /// Those of `phrases` the index holds no vector of for its model yet.
    pub fn phrases_without_vectors(&self, phrases: &[String]) -> Result<Vec<String>, StoreError> {
        let model = &self.config.model;
        let stored = self
            .catalog
            .phrase_vectors(&model.fingerprint, model.dim, phrases)?;
        Ok(phrases
            .iter()
            .filter(|p| !stored.contains_key(*p))
            .cloned()
            .collect())
    }

    /// Adds question phrases' vectors (phrase, L2-normalised vector from this index's
    /// model), stored by the commit in its transaction.
    pub fn add_phrase_vectors(
        &mut self,
        vectors: impl IntoIterator<Item = (String, Vec<f32>)>,
    ) -> Result<(), StoreError> {
        let dim = self.config.model.dim;
        for (phrase, vector) in vectors {
            if vector.len() != dim {
                return Err(StoreError::Invalid(format!(
                    "the vector of the phrase {phrase:?} has {} values; the index's model has {dim}",
                    vector.len()
                )));
            }
            self.phrase_vectors.push((phrase, vector));
        }
        Ok(())
    }

    /// The generation this run writes.
    pub fn generation(&self) -> i64 {
        self.generation
    }

    /// The index's configuration.
    pub fn config(&self) -> &IndexConfig {
        &self.config
    }

    /// The content hashes that segments of `scan` hold vectors of this index's shape for
    /// (candidates for [`Writer::stored_vectors`], which has the last word: it also finds
    /// other scans' vectors and checks the segment's checksum), so that the indexer can skip
    /// decoding those images. Per scan, so the set stays as small as a scan.
    pub fn stored_hashes(&self, scan: &str) -> Result<HashSet<String>, StoreError> {
        Ok(self
            .catalog
            .stored_hashes(scan, self.config.vectors_per_view)?)
    }

    /// The vectors already stored (by this or an earlier, perhaps killed, run) for an image
    /// with this content hash, as encoded bytes. A segment whose file fails its checksum, is
    /// not the file the catalog recorded, is of another model, dimension or dtype, or lacks
    /// the rows, is never reused: the image is encoded again.
    pub fn stored_vectors(&mut self, content_hash: &str) -> Result<Option<Vec<u8>>, StoreError> {
        let hit = self
            .catalog
            .stored_rows(content_hash, self.config.vectors_per_view)?;
        let Some((file, rows, recorded)) = hit else {
            return Ok(None);
        };
        let (root, config, fingerprint) = (&self.root, &self.config, self.fingerprint);
        let vectors = self.open_files.entry(file.clone()).or_insert_with(|| {
            let f = VectorFile::open(&root.join(&file)).ok()?;
            let h = f.header();
            let ours = h.fingerprint == fingerprint
                && h.dim == config.model.dim
                && h.dtype == config.dtype;
            (ours && verify_once(&f, recorded).is_ok()).then(|| Arc::new(f))
        });
        Ok(vectors
            .as_ref()
            .filter(|f| rows.end <= f.rows())
            .map(|f| f.encoded_rows(rows.start, rows.end).to_vec()))
    }

    /// Writes one scan's vectors (one entry per view, catalog order) to a durable segment.
    /// If the live generation already holds exactly these views with these contents, its
    /// segment is reused and nothing is written.
    pub fn write_scan(
        &mut self,
        scan: &Scan,
        distances: DistMatrix,
        views: Vec<ViewEntry>,
    ) -> Result<SegmentWrite, StoreError> {
        let layout = segment_layout(scan, &views, self.config.vectors_per_view)?;
        for (view, entry) in scan.views.iter().zip(&views) {
            if let ViewVectors::Failed { path, reason } = &entry.vectors {
                self.failures.push(Failure {
                    scan: scan.id.clone(),
                    view: view.id.clone(),
                    path: path.as_ref().map(|p| p.display().to_string()),
                    reason: reason.clone(),
                });
            }
        }
        if let Some(segment) = self.live_segment_with_layout(&scan.id, &layout)? {
            self.pending.push(PendingScan {
                scan: scan.clone(),
                distances,
                segment,
            });
            return Ok(SegmentWrite::Reused);
        }
        let rel = format!("{VECTORS_DIR}/{}-g{}.vec", scan.id, self.generation);
        let path = self.root.join(&rel);
        let header = write_segment(&path, &self.config, self.fingerprint, scan, &views)?;
        let segment = self.catalog.record_segment(
            &scan.id,
            &rel,
            self.generation,
            header.rows,
            header.checksum,
            &layout,
        )?;
        super::failpoint::hit("segment-written");
        self.pending.push(PendingScan {
            scan: scan.clone(),
            distances,
            segment,
        });
        Ok(SegmentWrite::Written)
    }

    fn live_segment_with_layout(
        &self,
        scan: &str,
        layout: &[SegmentView],
    ) -> Result<Option<i64>, StoreError> {
        let Some(previous) = self.previous else {
            return Ok(None);
        };
        let Some(segment) = self.catalog.generation_segment(previous, scan)? else {
            return Ok(None);
        };
        let stored = self.catalog.segment_views(segment)?;
        // Failed views are retried every run, so a layout with failures is never reused.
        let reusable = stored == layout
            && layout
                .iter()
                .all(|v| v.content_hash.is_some() && v.row_count > 0);
        Ok(reusable.then_some(segment))
    }

    /// Commits the generation: one transaction, after which readers see it. Then removes the
    /// files no generation needs; a failure there is a warning in the result (the next run
    /// retries), never an error, since the commit itself has happened.
    pub fn commit(mut self, summary: &serde_json::Value) -> Result<Commit, StoreError> {
        self.catalog.begin_write()?;
        let result = self.commit_inside(summary);
        super::failpoint::hit("inside-commit");
        self.catalog.end_write(result.is_ok())?;
        result?;
        super::failpoint::hit("after-commit");
        let mut warnings = Vec::new();
        if let Err(err) = self.collect_garbage() {
            warnings.push(format!(
                "cleaning up old segments failed (will retry next run): {err}"
            ));
        }
        Ok(Commit {
            generation: self.generation,
            warnings,
        })
    }

    fn commit_inside(&mut self, summary: &serde_json::Value) -> Result<(), StoreError> {
        let generation = self.generation;
        let pending = std::mem::take(&mut self.pending);
        let mut written = BTreeSet::new();
        for p in &pending {
            self.catalog.ingest_scan(&p.scan, &p.distances)?;
            self.catalog
                .set_generation_scan(generation, &p.scan.id, p.segment)?;
            written.insert(p.scan.id.clone());
        }
        let catalog = &self.catalog;
        if let Some(previous) = self.previous {
            let carried = catalog.generation_scans(previous)?;
            for (scan, segment) in carried.into_iter().filter(|(s, _)| !written.contains(s)) {
                catalog.carry_scan(generation, previous, &scan, segment)?;
            }
        }
        for f in &self.failures {
            catalog.record_failure(generation, f)?;
        }
        catalog.store_phrase_vectors(&self.config.model.fingerprint, &self.phrase_vectors)?;
        let c = &self.config;
        for (key, value) in [
            ("model", c.model.fingerprint.clone()),
            ("view_mode", c.view_mode.clone()),
            ("vectors_per_view", c.vectors_per_view.to_string()),
            ("dtype", c.dtype.name().to_string()),
        ] {
            catalog.init_config_value(key, &value)?;
        }
        if let Some(loc) = &self.model_location {
            for (key, value) in [("model_path", &loc.path), ("model_stat", &loc.stat)] {
                catalog.set_config_value(key, value)?;
            }
        }
        catalog.mark_committed(generation, &summary.to_string())?;
        Ok(())
    }

    /// Ends the run without committing: readers keep the previous generation; segments
    /// already written stay available to the next run.
    pub fn abort(self) -> Result<(), StoreError> {
        self.catalog.mark_aborted(self.generation)?;
        Ok(())
    }

    /// Removes segments that neither the live nor the previous committed generation uses,
    /// and files in `vectors/` that no segment row names (leftovers of killed runs).
    fn collect_garbage(&self) -> Result<(), StoreError> {
        let keep = self.catalog.kept_generations()?;
        let oldest_kept = keep.last().copied().unwrap_or(self.generation);
        self.catalog.forget_generations_before(oldest_kept)?;
        let live = self.catalog.segment_files()?;
        let dir = self.root.join(VECTORS_DIR);
        for entry in std::fs::read_dir(&dir).map_err(|err| StoreError::io(&dir, err))? {
            let entry = entry.map_err(|err| StoreError::io(&dir, err))?;
            let rel = format!("{VECTORS_DIR}/{}", entry.file_name().to_string_lossy());
            if !live.contains(&rel) {
                std::fs::remove_file(entry.path())
                    .map_err(|err| StoreError::io(&entry.path(), err))?;
            }
        }
        Ok(())
    }
}

/// The segment layout of a scan's view entries (one per view, catalog order), after checking
/// there is one entry per view.
pub(crate) fn segment_layout(
    scan: &Scan,
    views: &[ViewEntry],
    vectors_per_view: usize,
) -> Result<Vec<SegmentView>, StoreError> {
    if views.len() != scan.views.len() {
        return Err(StoreError::Invalid(format!(
            "scan {}: {} view entries for {} views",
            scan.id,
            views.len(),
            scan.views.len()
        )));
    }
    Ok(scan
        .views
        .iter()
        .zip(views)
        .map(|(v, e)| SegmentView {
            view: v.id.clone(),
            content_hash: e.content_hash.clone(),
            row_count: match &e.vectors {
                ViewVectors::Failed { .. } => 0,
                _ => vectors_per_view,
            },
        })
        .collect())
}

/// Writes a scan's view entries to a new segment file at `path` (temporary name, fsync,
/// rename): the one place segment bytes are made, so that an index and a bundle written from
/// the same vectors hold the same bytes.
pub(crate) fn write_segment(
    path: &Path,
    config: &IndexConfig,
    fingerprint: [u8; 32],
    scan: &Scan,
    views: &[ViewEntry],
) -> Result<super::vectors::Header, StoreError> {
    let k = config.vectors_per_view;
    let dim = config.model.dim;
    let mut w = VectorWriter::create(path, dim, config.dtype, fingerprint)?;
    for (view, entry) in scan.views.iter().zip(views) {
        let bad = |what: String| {
            StoreError::Invalid(format!("scan {} view {}: {what}", scan.id, view.id))
        };
        match &entry.vectors {
            ViewVectors::Encoded(values) => {
                if values.len() != k * dim {
                    return Err(bad(format!(
                        "{} values, expected {k} x {dim}",
                        values.len()
                    )));
                }
                for row in values.chunks_exact(dim) {
                    w.push(row)?;
                }
            }
            ViewVectors::Stored(bytes) => {
                let width = dim * config.dtype.size();
                if bytes.len() != k * width {
                    return Err(bad(format!(
                        "{} stored bytes, expected {}",
                        bytes.len(),
                        k * width
                    )));
                }
                for row in bytes.chunks_exact(width) {
                    w.push_encoded(row)?;
                }
            }
            ViewVectors::Failed { .. } => {}
        }
    }
    w.finish()
}

fn read_config(catalog: &Catalog) -> Result<Option<IndexConfig>, StoreError> {
    let kv = catalog.config_values()?;
    let Some(fingerprint) = kv.get("model") else {
        return Ok(None);
    };
    let corrupt = |what: &str| {
        StoreError::corrupt(
            catalog.path(),
            format!("index_config: bad or missing {what}"),
        )
    };
    let model = catalog
        .model(fingerprint)?
        .ok_or_else(|| corrupt("model row"))?;
    let dtype = match kv.get("dtype").map(String::as_str) {
        Some("f32") => Dtype::F32,
        Some("f16") => Dtype::F16,
        _ => return Err(corrupt("dtype")),
    };
    Ok(Some(IndexConfig {
        model,
        view_mode: kv
            .get("view_mode")
            .cloned()
            .ok_or_else(|| corrupt("view_mode"))?,
        vectors_per_view: kv
            .get("vectors_per_view")
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| corrupt("vectors_per_view"))?,
        dtype,
    }))
}

fn check_config(
    root: &Path,
    existing: &IndexConfig,
    given: &IndexConfig,
) -> Result<(), StoreError> {
    if existing.model.fingerprint != given.model.fingerprint {
        return Err(StoreError::ModelMismatch {
            path: root.to_path_buf(),
            index_model: existing.model.name.clone(),
            index_fingerprint: existing.model.fingerprint.clone(),
            given_model: given.model.name.clone(),
            given_fingerprint: given.model.fingerprint.clone(),
        });
    }
    let differ = |what: &str, a: String, b: String| {
        StoreError::Invalid(format!(
            "{}: this index stores {what} {a}, the run asks for {b}; use the same setting or another --index",
            root.display()
        ))
    };
    if existing.view_mode != given.view_mode || existing.vectors_per_view != given.vectors_per_view
    {
        return Err(differ(
            "view mode",
            existing.view_mode.clone(),
            given.view_mode.clone(),
        ));
    }
    if existing.dtype != given.dtype {
        return Err(differ(
            "dtype",
            existing.dtype.name().into(),
            given.dtype.name().into(),
        ));
    }
    // The same fingerprint with another shape is a damaged record (a bundle's, say): its rows
    // would be unreadable beside the index's, its scores scaled otherwise.
    if existing.model.dim != given.model.dim {
        return Err(differ(
            "model dimension",
            existing.model.dim.to_string(),
            given.model.dim.to_string(),
        ));
    }
    if existing.model.logit_scale != given.model.logit_scale {
        return Err(differ(
            "model logit scale",
            existing.model.logit_scale.to_string(),
            given.model.logit_scale.to_string(),
        ));
    }
    Ok(())
}

/// Checks a segment before its rows are first used in this process: the body against the
/// header's CRC-32, and the header's CRC against the one the catalog recorded when the
/// segment was written, so that a damaged or swapped vector file is an error naming it, never
/// a silent wrong answer. Segment files are immutable, so each is read once per process (a
/// CRC-32 runs at several GB/s: a few milliseconds for 10,000 views).
fn verify_once(vectors: &VectorFile, recorded: u32) -> Result<(), StoreError> {
    static VERIFIED: Mutex<BTreeSet<(PathBuf, u32)>> = Mutex::new(BTreeSet::new());
    let key = (vectors.path().to_path_buf(), vectors.header().checksum);
    if VERIFIED
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .contains(&key)
    {
        return Ok(());
    }
    if vectors.header().checksum != recorded {
        return Err(StoreError::corrupt(
            vectors.path(),
            format!(
                "header checksum {:08x} is not the {recorded:08x} the catalog recorded for this segment",
                vectors.header().checksum
            ),
        ));
    }
    vectors.verify()?;
    VERIFIED
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .insert(key);
    Ok(())
}

/// A scan as a snapshot sees it: metadata, distances and its slice of vectors.
pub struct ScanSlice {
    /// Views in catalog order, edges, regions.
    pub scan: Scan,
    /// All-pairs graph distances in catalog order.
    pub distances: DistMatrix,
    /// The scan's segment file.
    pub vectors: Arc<VectorFile>,
    /// Per view, its rows in `vectors` as `start..end` (empty: no vector).
    pub rows: Vec<std::ops::Range<usize>>,
    /// The end of the last row any view uses: a query scores rows `0..row_end`.
    pub row_end: usize,
    /// Whether view `i` is row `i` and nothing else (one vector per view, none missing): the
    /// rows' dot products are then the views' scores as they are.
    pub one_row_per_view: bool,
}

impl Snapshot {
    /// Views of every loaded scan, with or without a vector.
    pub fn views(&self) -> usize {
        self.scans.values().map(|s| s.scan.views.len()).sum()
    }
}

impl ScanSlice {
    /// Views that have at least one vector.
    pub fn views_with_vectors(&self) -> usize {
        self.rows.iter().filter(|r| !r.is_empty()).count()
    }
}

/// One committed generation, as read in a single read transaction.
pub struct Snapshot {
    /// The generation number.
    pub generation: i64,
    /// The index configuration.
    pub config: IndexConfig,
    /// The scans loaded, by id.
    pub scans: BTreeMap<String, ScanSlice>,
    /// Views without a vector in this generation.
    pub failures: Vec<Failure>,
    /// Every scan in the generation (loaded or not).
    pub all_scans: Vec<String>,
    /// Where the model was when the index was last built.
    pub model_location: Option<ModelLocation>,
}

/// Read access to an index directory.
pub struct IndexReader {
    root: PathBuf,
    catalog: Catalog,
}

impl IndexReader {
    /// Opens an existing index.
    pub fn open(root: &Path) -> Result<IndexReader, StoreError> {
        let path = root.join(CATALOG_FILE);
        if !path.is_file() {
            return Err(StoreError::Invalid(format!(
                "{}: not a vlloc index (no {CATALOG_FILE}); build one with `vlloc index --index {}`",
                root.display(),
                root.display()
            )));
        }
        Ok(IndexReader {
            root: root.to_path_buf(),
            catalog: Catalog::open_read_only(&path)?,
        })
    }

    /// The index directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The catalog.
    pub fn catalog(&self) -> &Catalog {
        &self.catalog
    }

    /// The number of the live (last committed) generation, if any: one small query, for
    /// readers that poll for new commits.
    pub fn live_generation(&self) -> Result<Option<i64>, StoreError> {
        Ok(self.catalog.live_generation()?)
    }

    /// Reads the live generation; `scans` limits which scans are loaded (None = all).
    /// Retries once if a segment file vanished (garbage-collected between reading the
    /// catalog and opening it).
    pub fn snapshot(&self, scans: Option<&[String]>) -> Result<Snapshot, StoreError> {
        match self.try_snapshot(scans) {
            Err(StoreError::Io { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => {
                self.try_snapshot(scans)
            }
            other => other,
        }
    }

    fn try_snapshot(&self, wanted: Option<&[String]>) -> Result<Snapshot, StoreError> {
        self.catalog.read_snapshot(|catalog| {
            let generation = catalog.live_generation()?.ok_or_else(|| {
                StoreError::Invalid(format!(
                    "{}: the index has no committed generation yet",
                    self.root.display()
                ))
            })?;
            let config = read_config(catalog)?
                .ok_or_else(|| StoreError::corrupt(catalog.path(), "no index_config"))?;
            let entries = catalog.generation_segment_files(generation)?;
            let all_scans: Vec<String> = entries.iter().map(|g| g.scan.clone()).collect();
            if let Some(wanted) = wanted
                && let Some(missing) = wanted.iter().find(|w| !all_scans.contains(w))
            {
                return Err(StoreError::Invalid(format!(
                    "scan {missing} is not in the index {} (it has {} scans; `vlloc info --index` lists them)",
                    self.root.display(),
                    all_scans.len()
                )));
            }
            let mut scans = BTreeMap::new();
            for GenerationScan {
                scan: scan_id,
                segment,
                file,
                checksum,
            } in entries
            {
                if wanted.is_some_and(|w| !w.contains(&scan_id)) {
                    continue;
                }
                let scan = catalog.load_scan(&scan_id)?.ok_or_else(|| {
                    StoreError::corrupt(
                        catalog.path(),
                        format!("generation {generation} names scan {scan_id}, which has no rows"),
                    )
                })?;
                let distances = catalog.distances(&scan_id)?.ok_or_else(|| {
                    StoreError::corrupt(
                        catalog.path(),
                        format!("scan {scan_id} has no distance matrix"),
                    )
                })?;
                let rows = catalog.segment_rows(segment)?;
                let same_views = rows.len() == scan.views.len()
                    && rows.iter().zip(&scan.views).all(|(r, v)| r.0 == v.id);
                if !same_views {
                    return Err(StoreError::corrupt(
                        catalog.path(),
                        format!("segment {file} does not list the views of scan {scan_id}"),
                    ));
                }
                let vectors = VectorFile::open(&self.root.join(&file))?;
                verify_once(&vectors, checksum)?;
                let rows: Vec<_> = rows.into_iter().map(|(_, r)| r).collect();
                let row_end = rows.iter().map(|r| r.end).max().unwrap_or(0);
                if row_end > vectors.rows() || vectors.dim() != config.model.dim {
                    return Err(StoreError::corrupt(
                        vectors.path(),
                        "rows or dimension do not match the catalog",
                    ));
                }
                let one_row_per_view = rows.iter().enumerate().all(|(i, r)| *r == (i..i + 1));
                scans.insert(
                    scan_id,
                    ScanSlice {
                        scan,
                        distances,
                        vectors: Arc::new(vectors),
                        rows,
                        row_end,
                        one_row_per_view,
                    },
                );
            }
            let failures = catalog.failures(generation)?;
            let model_location = match (
                catalog.config_value("model_path")?,
                catalog.config_value("model_stat")?,
            ) {
                (Some(path), Some(stat)) => Some(ModelLocation { path, stat }),
                _ => None,
            };
            Ok(Snapshot {
                generation,
                config,
                scans,
                failures,
                all_scans,
                model_location,
            })
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scan(id: &str, n: usize) -> Scan {
        crate::store::synthetic::chain_scan(id, n, 1.5, |i| format!("{id}v{i}"))
    }

    fn config(fp: u8) -> IndexConfig {
        IndexConfig {
            model: ModelInfo {
                name: format!("m{fp}"),
                fingerprint: hex::encode([fp; 32]),
                dim: 4,
                logit_scale: 100.0,
            },
            view_mode: "pano".into(),
            vectors_per_view: 1,
            dtype: Dtype::F32,
        }
    }

    fn entries(s: &Scan, salt: f32) -> Vec<ViewEntry> {
        (0..s.views.len())
            .map(|i| ViewEntry {
                content_hash: Some(format!("{}-{i}-{salt}", s.id)),
                vectors: ViewVectors::Encoded(vec![i as f32 + salt, 1.0, 0.0, 0.5]),
            })
            .collect()
    }

    fn write(w: &mut Writer, s: &Scan, salt: f32) {
        let d = DistMatrix::shortest_paths(s.views.len(), &s.edges);
        w.write_scan(s, d, entries(s, salt)).unwrap();
    }

    fn vec_files(root: &Path) -> Vec<String> {
        let mut v: Vec<_> = std::fs::read_dir(root.join(VECTORS_DIR))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn commit_then_snapshot() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let (a, b) = (scan("A", 3), scan("B", 2));
        let mut w = Writer::begin(root, config(1)).unwrap();
        write(&mut w, &a, 0.0);
        write(&mut w, &b, 0.0);
        let g = w
            .commit(&serde_json::json!({"ok": true}))
            .unwrap()
            .generation;
        let r = IndexReader::open(root).unwrap();
        let snap = r.snapshot(None).unwrap();
        assert_eq!(snap.generation, g);
        assert_eq!(snap.all_scans, vec!["A", "B"]);
        let sa = &snap.scans["A"];
        assert_eq!(sa.scan, a);
        assert_eq!(sa.rows, vec![0..1, 1..2, 2..3]);
        assert_eq!(sa.vectors.row(2), vec![2.0, 1.0, 0.0, 0.5]);
        assert_eq!(sa.distances.get(0, 2), Some(2.0));
        let only_b = r.snapshot(Some(&["B".to_string()])).unwrap();
        assert_eq!(only_b.scans.len(), 1);
        let e = r
            .snapshot(Some(&["C".to_string()]))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("scan C is not in the index"), "{e}");
    }

    #[test]
    fn an_uncommitted_run_is_invisible_and_its_work_is_reused() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let a = scan("A", 3);
        let mut w = Writer::begin(root, config(1)).unwrap();
        write(&mut w, &a, 0.0);
        let g1 = w.commit(&serde_json::json!({})).unwrap().generation;
        // A second run writes a changed scan, then dies before committing.
        let mut w = Writer::begin(root, config(1)).unwrap();
        write(&mut w, &a, 10.0);
        drop(w);
        let snap = IndexReader::open(root).unwrap().snapshot(None).unwrap();
        assert_eq!(snap.generation, g1);
        assert_eq!(
            snap.scans["A"].vectors.row(0)[0],
            0.0,
            "readers keep the committed generation"
        );
        // The next run finds the dead run's rows by content hash.
        let mut w = Writer::begin(root, config(1)).unwrap();
        let stored = w.stored_vectors("A-1-10").unwrap().unwrap();
        assert_eq!(
            bytemuck::cast_slice::<u8, f32>(&stored),
            &[11.0, 1.0, 0.0, 0.5]
        );
        assert!(w.stored_vectors("nope").unwrap().is_none());
        write(&mut w, &a, 10.0);
        let g3 = w.commit(&serde_json::json!({})).unwrap().generation;
        let snap = IndexReader::open(root).unwrap().snapshot(None).unwrap();
        assert_eq!(snap.generation, g3);
        assert_eq!(snap.scans["A"].vectors.row(0)[0], 10.0);
        let gens = Catalog::open(&root.join(CATALOG_FILE))
            .unwrap()
            .generation_states()
            .unwrap();
        assert_eq!(
            gens,
            vec![
                (1, "committed".into()),
                (2, "aborted".into()),
                (3, "committed".into())
            ]
        );
        // GC keeps the live and previous generations' segments only.
        assert_eq!(vec_files(root), vec!["A-g1.vec", "A-g3.vec"]);
    }

    #[test]
    fn unchanged_scans_reuse_their_segment_and_others_carry_over() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let (a, b) = (scan("A", 3), scan("B", 2));
        let mut w = Writer::begin(root, config(1)).unwrap();
        write(&mut w, &a, 0.0);
        write(&mut w, &b, 0.0);
        w.commit(&serde_json::json!({})).unwrap();
        let mut w = Writer::begin(root, config(1)).unwrap();
        write(&mut w, &a, 0.0);
        w.commit(&serde_json::json!({})).unwrap();
        assert_eq!(
            vec_files(root),
            vec!["A-g1.vec", "B-g1.vec"],
            "nothing rewritten"
        );
        let snap = IndexReader::open(root).unwrap().snapshot(None).unwrap();
        assert_eq!(snap.all_scans, vec!["A", "B"], "B carried over");
    }

    #[test]
    fn failures_are_recorded_and_carried() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let a = scan("A", 2);
        let mut w = Writer::begin(root, config(1)).unwrap();
        let mut e = entries(&a, 0.0);
        e[1] = ViewEntry {
            content_hash: None,
            vectors: ViewVectors::Failed {
                path: Some("x.jpg".into()),
                reason: "truncated".into(),
            },
        };
        w.write_scan(&a, DistMatrix::shortest_paths(2, &a.edges), e)
            .unwrap();
        w.commit(&serde_json::json!({})).unwrap();
        let b = scan("B", 1);
        let mut w = Writer::begin(root, config(1)).unwrap();
        write(&mut w, &b, 0.0);
        w.commit(&serde_json::json!({})).unwrap();
        let snap = IndexReader::open(root).unwrap().snapshot(None).unwrap();
        assert_eq!(snap.failures.len(), 1);
        assert_eq!(snap.failures[0].reason, "truncated");
        assert_eq!(snap.scans["A"].rows, vec![0..1, 1..1]);
        assert_eq!(snap.scans["A"].views_with_vectors(), 1);
    }

    #[test]
    fn another_model_and_a_second_writer_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let a = scan("A", 2);
        let mut w = Writer::begin(root, config(1)).unwrap();
        let e = Writer::begin(root, config(1)).err().unwrap().to_string();
        assert!(e.contains("another `vlloc index` is writing"), "{e}");
        write(&mut w, &a, 0.0);
        w.commit(&serde_json::json!({})).unwrap();
        let e = Writer::begin(root, config(2)).err().unwrap().to_string();
        assert!(
            e.contains("built with model m1") && e.contains("the model given is m2"),
            "{e}"
        );
        let mut other_mode = config(1);
        other_mode.view_mode = "squash".into();
        let e = Writer::begin(root, other_mode).err().unwrap().to_string();
        assert!(e.contains("view mode pano"), "{e}");
        // The same fingerprint with another shape or scale: a damaged record, refused.
        let mut other_dim = config(1);
        other_dim.model.dim += 1;
        let e = Writer::begin(root, other_dim).err().unwrap().to_string();
        assert!(e.contains("model dimension"), "{e}");
        let mut other_scale = config(1);
        other_scale.model.logit_scale *= 2.0;
        let e = Writer::begin(root, other_scale).err().unwrap().to_string();
        assert!(e.contains("model logit scale"), "{e}");
    }

    #[test]
    fn a_segment_file_swapped_for_another_is_never_reused() {
        let dir = tempfile::tempdir().unwrap();
        let (root, other) = (dir.path().join("index"), dir.path().join("other"));
        let mut w = Writer::begin(&root, config(1)).unwrap();
        write(&mut w, &scan("A", 3), 0.0);
        w.commit(&serde_json::json!({})).unwrap();
        let mut w = Writer::begin(&other, config(1)).unwrap();
        write(&mut w, &scan("A", 1), 5.0);
        w.commit(&serde_json::json!({})).unwrap();
        assert!(
            Writer::begin(&root, config(1))
                .unwrap()
                .stored_vectors("A-2-0")
                .unwrap()
                .is_some()
        );
        // A valid segment of one row in place of the three-row one: its own CRC holds, but
        // it is not the file the catalog recorded, and lacks row 2 (reading it panicked).
        let file = vec_files(&root).pop().unwrap();
        std::fs::copy(
            other
                .join(VECTORS_DIR)
                .join(vec_files(&other).pop().unwrap()),
            root.join(VECTORS_DIR).join(file),
        )
        .unwrap();
        let mut w = Writer::begin(&root, config(1)).unwrap();
        assert!(w.stored_vectors("A-2-0").unwrap().is_none());
        assert!(w.stored_vectors("A-0-0").unwrap().is_none());
    }

    #[test]
    fn rows_a_damaged_catalog_gives_as_no_range_are_an_error_not_a_panic() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let mut w = Writer::begin(root, config(1)).unwrap();
        write(&mut w, &scan("A", 3), 0.0);
        w.commit(&serde_json::json!({})).unwrap();
        let db = rusqlite::Connection::open(root.join(CATALOG_FILE)).unwrap();
        for (start, count) in [(-5, 1), (0, -1), (i64::MAX, 1)] {
            db.execute(
                "UPDATE segment_views SET row_start = ?1, row_count = ?2 WHERE ord = 1",
                [start, count],
            )
            .unwrap();
            let e = IndexReader::open(root)
                .unwrap()
                .snapshot(None)
                .err()
                .unwrap()
                .to_string();
            assert!(
                e.contains("not a range") || e.contains("rows"),
                "{start} {count}: {e}"
            );
        }
    }

    #[test]
    fn orphan_files_are_removed_after_a_commit() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let a = scan("A", 2);
        std::fs::create_dir_all(root.join(VECTORS_DIR)).unwrap();
        std::fs::write(
            root.join(VECTORS_DIR).join(".A-g9.vec.tmp-1234"),
            b"partial",
        )
        .unwrap();
        let mut w = Writer::begin(root, config(1)).unwrap();
        write(&mut w, &a, 0.0);
        w.commit(&serde_json::json!({})).unwrap();
        assert_eq!(vec_files(root), vec!["A-g1.vec"]);
    }
}
