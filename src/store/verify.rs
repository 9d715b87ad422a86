//! `vlloc verify`'s checks of the store: the catalog and every segment file it records,
//! read-only, with every problem found reported as a [`Finding`] that names the file,
//! rather than stopping at the first one. The HNSW graphs are checked by
//! `search::hnsw::verify`, and `index::verify` puts the two together.
//!
//! What is checked:
//! - the catalog: SQLite's `integrity_check` and `foreign_key_check`, the schema version,
//!   `index_config`, the generations' states, and vlloc's own rules: each scan of the live
//!   generation has its metadata, views and distance matrix, and its segment lists exactly
//!   those views; each segment's rows are laid out view after view; each question phrase
//!   vector of the index's model has its dimension, finite values and norm 1;
//! - every segment the catalog records (those of the live generation, of the previous one
//!   kept for readers still using it, and those a killed run left for the next to reuse):
//!   the file exists, its header parses and agrees with the catalog (rows, dim, dtype, model
//!   fingerprint, checksum), and the CRC-32 of its body is the one recorded;
//! - files the catalog does not name in `vectors/` and the index directory: temporary files
//!   of a killed writer, segments no generation records. They are warnings, not problems:
//!   the next commit removes them and readers never look at them.
//!
//! Nothing is written: the catalog is opened with [`Catalog::open_to_verify`], files are
//! only read, and the writer's lock is not taken (so a writer may be running: its temporary
//! files and its `building` generation are then reported as warnings).
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::catalog::inspect::{
    GenerationRow, GenerationScanRow, PhraseVectorRow, SegmentRow, SegmentViewRow,
};
use super::catalog::{Catalog, CatalogError, OLDEST_READABLE, is_unit, norm, schema_version};
use super::error::StoreError;
use super::index_dir::{CATALOG_FILE, VECTORS_DIR};
use super::vectors::{Dtype, Header, VectorFile};
use crate::dataset::ScanObject;

/// How serious a finding is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Severity {
    /// The index is damaged or inconsistent: some command would fail or answer wrongly.
    Problem,
    /// Worth knowing, harmless to readers (leftovers the next run removes).
    Warning,
}

/// What a finding is about: a stable name per kind of check ([`Check::name`]), for scripts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Check {
    /// The catalog cannot be read at all (not a SQLite file, unreadable).
    CatalogOpen,
    /// The catalog's schema version is not the one this vlloc reads.
    CatalogSchema,
    /// `PRAGMA integrity_check` found damage.
    CatalogIntegrity,
    /// `PRAGMA foreign_key_check` found rows referring to missing rows.
    CatalogForeignKeys,
    /// The catalog breaks one of vlloc's own rules.
    CatalogConsistency,
    /// A segment file the catalog records is not there.
    SegmentMissing,
    /// A segment's header cannot be read, or its length is not what the header says.
    SegmentHeader,
    /// A segment's header disagrees with the catalog (rows, dim, dtype, model).
    SegmentCatalog,
    /// A segment's CRC-32 is not the one its header and the catalog recorded.
    SegmentChecksum,
    /// The live generation has no HNSW graph (`--approx` then searches exactly).
    HnswMissing,
    /// An HNSW graph's files are damaged.
    HnswCorrupt,
    /// An HNSW graph was built from other vectors than its generation's.
    HnswStale,
    /// A file no generation uses: a temporary file, an old segment or graph.
    StrayFile,
}

impl Serialize for Check {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(self.name())
    }
}

impl Check {
    /// The name used in the JSON output and the text output.
    pub fn name(self) -> &'static str {
        match self {
            Check::CatalogOpen => "catalog-open",
            Check::CatalogSchema => "catalog-schema",
            Check::CatalogIntegrity => "catalog-integrity",
            Check::CatalogForeignKeys => "catalog-foreign-keys",
            Check::CatalogConsistency => "catalog-consistency",
            Check::SegmentMissing => "segment-missing",
            Check::SegmentHeader => "segment-header",
            Check::SegmentCatalog => "segment-catalog",
            Check::SegmentChecksum => "segment-checksum",
            Check::HnswMissing => "hnsw-missing",
            Check::HnswCorrupt => "hnsw-corrupt",
            Check::HnswStale => "hnsw-stale",
            Check::StrayFile => "stray-file",
        }
    }
}

/// One thing found wrong.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Finding {
    /// Problem or warning.
    pub severity: Severity,
    /// Which check found it.
    pub check: Check,
    /// The file (or directory) concerned.
    pub file: PathBuf,
    /// What is wrong, without the file name.
    pub message: String,
}

/// The findings of a verification, in the order found.
#[derive(Debug, Default)]
pub struct Findings(pub Vec<Finding>);

impl Findings {
    /// Records a problem.
    pub fn problem(&mut self, check: Check, file: &Path, message: impl Into<String>) {
        self.push(Severity::Problem, check, file, message);
    }

    /// Records a warning.
    pub fn warning(&mut self, check: Check, file: &Path, message: impl Into<String>) {
        self.push(Severity::Warning, check, file, message);
    }

    /// Records a finding.
    pub fn push(
        &mut self,
        severity: Severity,
        check: Check,
        file: &Path,
        message: impl Into<String>,
    ) {
        self.0.push(Finding {
            severity,
            check,
            file: file.to_path_buf(),
            message: message.into(),
        });
    }
}

/// An error's message without the file name it starts with (a finding names its file apart).
pub fn reason_of(error: &impl std::fmt::Display, file: &Path) -> String {
    let text = error.to_string();
    let prefix = format!("{}: ", file.display());
    text.strip_prefix(&prefix).unwrap_or(&text).to_string()
}

/// Whether `name` is a temporary name ([`super::fs::temp_name`]: `.NAME.tmp-PID`), the name
/// a file or directory has while it is written.
pub fn is_temp_name(name: &str) -> bool {
    name.starts_with('.') && name.contains(".tmp-")
}

/// One scan of the live generation as the catalog records it: what an HNSW graph of the
/// generation must have been built from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LiveScan {
    /// Scan id.
    pub scan: String,
    /// The segment file's name inside `vectors/`.
    pub segment_file: String,
    /// CRC-32 of the segment's body, as the catalog recorded it.
    pub checksum: u32,
    /// Rows per view, catalog order (0: no vector).
    pub rows_per_view: Vec<u32>,
}

/// The live generation as the catalog records it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LiveGeneration {
    /// Its number.
    pub generation: i64,
    /// The model's fingerprint.
    pub model: String,
    /// The embedding dimension.
    pub dim: usize,
    /// Its scans, by id.
    pub scans: Vec<LiveScan>,
}

/// What [`verify_store`] checked and found.
#[derive(Debug, Default)]
pub struct StoreReport {
    /// The number of the live generation, when the catalog could be read far enough to know it.
    pub live_generation: Option<i64>,
    /// The live generation's scans, when its configuration could be read too.
    pub live: Option<LiveGeneration>,
    /// Segments the catalog records, each checked.
    pub segments: usize,
    /// Rows in those whose header could be read.
    pub rows: u64,
    /// Their bytes.
    pub bytes: u64,
    /// What is wrong.
    pub findings: Findings,
}

/// Checks the catalog and every segment file of the index directory `root` (see the module
/// docs). An error only when there is no index to check (no directory, no catalog file);
/// everything found wrong inside one is a finding.
pub fn verify_store(root: &Path) -> Result<StoreReport, StoreError> {
    let catalog_path = root.join(CATALOG_FILE);
    if !catalog_path.is_file() {
        return Err(StoreError::Invalid(format!(
            "{}: not a vlloc index (no {CATALOG_FILE})",
            root.display()
        )));
    }
    let mut report = StoreReport::default();
    let catalog = match Catalog::open_to_verify(&catalog_path) {
        Ok(c) => c,
        Err(e) => {
            report.findings.problem(
                Check::CatalogOpen,
                &catalog_path,
                format!("{}; segments not checked", reason_of(&e, &catalog_path)),
            );
            return Ok(report);
        }
    };
    let mut v = Verifier {
        root,
        catalog: &catalog,
        report: &mut report,
    };
    // One read transaction: a writer committing meanwhile cannot make the tables disagree.
    // Without a readable catalog nothing is known of the segments (every file would look
    // like a stray), so they are checked only when it could be read.
    let read = catalog.read_snapshot(|_| -> Result<(), CatalogError> {
        if let Some(facts) = v.check_catalog() {
            v.check_segments(&facts);
            v.report.live_generation = facts.live_generation;
            v.report.live = facts.live;
            v.check_stray_files(&facts.segment_files);
        }
        Ok(())
    });
    // Ending the read of a damaged catalog can fail too: say so only if nothing else did.
    let said = report
        .findings
        .0
        .iter()
        .any(|f| matches!(f.check, Check::CatalogOpen | Check::CatalogIntegrity));
    if let Err(e) = read
        && !said
    {
        report.findings.problem(
            Check::CatalogOpen,
            &catalog_path,
            reason_of(&e, &catalog_path),
        );
    }
    Ok(report)
}

/// What the catalog says, once read and checked.
struct CatalogFacts {
    /// Every segment, with whether a committed generation uses it.
    segments: Vec<(SegmentRow, bool)>,
    /// Each segment's views, in order.
    views: BTreeMap<i64, Vec<SegmentViewRow>>,
    /// The files of every segment (relative to the index directory).
    segment_files: BTreeSet<String>,
    config: Option<Config>,
    live_generation: Option<i64>,
    live: Option<LiveGeneration>,
}

/// The parts of `index_config` the segments are checked against.
struct Config {
    model: String,
    dim: usize,
    dtype: Dtype,
    vectors_per_view: usize,
}

/// One verification: the index directory, its catalog, and the report being filled.
struct Verifier<'a> {
    root: &'a Path,
    catalog: &'a Catalog,
    report: &'a mut StoreReport,
}

impl Verifier<'_> {
    /// A problem of the catalog file.
    fn problem(&mut self, check: Check, message: impl Into<String>) {
        let path = self.catalog.path().to_path_buf();
        self.report.findings.problem(check, &path, message);
    }

    /// A broken rule of vlloc's, in the catalog.
    fn consistency(&mut self, message: impl Into<String>) {
        self.problem(Check::CatalogConsistency, message);
    }

    /// Something odd but harmless in the catalog.
    fn consistency_warning(&mut self, message: impl Into<String>) {
        let path = self.catalog.path().to_path_buf();
        self.report
            .findings
            .warning(Check::CatalogConsistency, &path, message);
    }

    /// The result of a catalog query, or `None` with a finding saying what could not be
    /// done (`what`: "read table segments").
    fn read<T>(&mut self, what: &str, result: Result<T, CatalogError>) -> Option<T> {
        match result {
            Ok(value) => Some(value),
            Err(e) => {
                let reason = reason_of(&e, self.catalog.path());
                self.problem(Check::CatalogIntegrity, format!("cannot {what}: {reason}"));
                None
            }
        }
    }

    /// SQLite's checks and vlloc's rules on the catalog; `None` when it cannot be read far
    /// enough for the segments to be checked against it.
    fn check_catalog(&mut self) -> Option<CatalogFacts> {
        let catalog = self.catalog;
        if !self.check_sqlite() {
            return None;
        }
        let generations = self.read("read table generations", catalog.all_generations())?;
        let segments = self.read("read table segments", catalog.all_segments())?;
        let segment_views = self.read("read table segment_views", catalog.all_segment_views())?;
        let mappings = self.read(
            "read table generation_scans",
            catalog.all_generation_scans(),
        )?;
        let committed = generations.iter().any(|g| g.state == "committed");
        let config = self.check_config(committed)?;
        if let Some(c) = &config {
            let rows = self.read("read table phrase_vectors", catalog.all_phrase_vectors())?;
            self.check_phrase_vectors(&rows, c);
        }
        let half = self.read("read table objects", catalog.half_stored_boxes())?;
        if let Some((scan, ord)) = half.first() {
            self.consistency(format!(
                "{} object(s) have part of their box radii or axes stored, the rest NULL (first: \
                 scan {scan}, object {ord}), which vlloc never writes; they are read as no box \
                 or a building-aligned one",
                half.len()
            ));
        }
        let live_generation = self.check_generations(&generations, config.as_ref());
        let mut views: BTreeMap<i64, Vec<SegmentViewRow>> = BTreeMap::new();
        for v in segment_views {
            views.entry(v.segment).or_default().push(v);
        }
        let by_id: BTreeMap<i64, &SegmentRow> = segments.iter().map(|s| (s.segment, s)).collect();
        let used = self.check_mappings(&mappings, &generations, &by_id);
        let live = live_generation.and_then(|generation| {
            let mapped: Vec<&GenerationScanRow> = mappings
                .iter()
                .filter(|m| m.generation == generation)
                .collect();
            let scans = self.check_live_scans(generation, &mapped, &by_id, &views);
            config.as_ref().map(|c| LiveGeneration {
                generation,
                model: c.model.clone(),
                dim: c.dim,
                scans,
            })
        });
        let segment_files = segments.iter().map(|s| s.file.clone()).collect();
        Some(CatalogFacts {
            segments: segments
                .into_iter()
                .map(|s| {
                    let in_use = used.contains(&s.segment);
                    (s, in_use)
                })
                .collect(),
            views,
            segment_files,
            config,
            live_generation,
            live,
        })
    }

    /// The schema version, `PRAGMA integrity_check` and `PRAGMA foreign_key_check`; false
    /// when the catalog cannot be read at all or is not of this vlloc's schema.
    fn check_sqlite(&mut self) -> bool {
        let catalog = self.catalog;
        let version = match catalog.user_version() {
            Ok(v) => v,
            Err(e) => {
                let reason = reason_of(&e, self.catalog.path());
                self.problem(
                    Check::CatalogOpen,
                    format!("{reason}; segments not checked"),
                );
                return false;
            }
        };
        let supported = schema_version();
        if (OLDEST_READABLE..supported).contains(&version) {
            let path = self.catalog.path().to_path_buf();
            self.report.findings.warning(
                Check::CatalogSchema,
                &path,
                format!(
                    "schema version {version}, older than this vlloc's ({supported}): readers \
                     read it as it is; a `vlloc index` run upgrades it"
                ),
            );
        } else if version != supported {
            let what = if version == 0 {
                "no vlloc schema: not a vlloc catalog".to_string()
            } else if version > supported {
                format!(
                    "schema version {version}, newer than this vlloc's ({supported}): upgrade vlloc to check it"
                )
            } else {
                format!(
                    "schema version {version}, older than this vlloc's ({supported}): a `vlloc index` run upgrades it"
                )
            };
            self.problem(
                Check::CatalogSchema,
                format!("{what}; segments not checked"),
            );
            return false;
        }
        const SHOWN: usize = 5;
        if let Some(lines) = self.read("run SQLite's integrity check", catalog.integrity_check())
            && lines != ["ok"]
        {
            let message = format!("SQLite's integrity check: {}", first_few(&lines, SHOWN));
            self.problem(Check::CatalogIntegrity, message);
        }
        let Some(violations) = self.read(
            "run SQLite's foreign key check",
            catalog.foreign_key_check(),
        ) else {
            return true;
        };
        // One finding per (table, missing parent): deleting one segment row orphans every
        // one of its views.
        let mut by_table: BTreeMap<(String, String), Vec<Option<i64>>> = BTreeMap::new();
        for f in violations {
            by_table
                .entry((f.table, f.parent))
                .or_default()
                .push(f.rowid);
        }
        for ((table, parent), rows) in by_table {
            let mut ids: Vec<String> = rows
                .iter()
                .take(SHOWN)
                .map(|r| r.map_or("?".to_string(), |r| r.to_string()))
                .collect();
            if rows.len() > SHOWN {
                ids.push("...".into());
            }
            let message = if rows.len() == 1 {
                format!(
                    "row {} of {table} refers to a missing row of {parent}",
                    ids[0]
                )
            } else {
                format!(
                    "{} rows of {table} ({}) refer to missing rows of {parent}",
                    rows.len(),
                    ids.join(", ")
                )
            };
            self.problem(Check::CatalogForeignKeys, message);
        }
        true
    }

    /// `generation_scans`: only committed generations map scans, each to a segment of that
    /// scan. Returns the segments some committed generation uses.
    fn check_mappings(
        &mut self,
        mappings: &[GenerationScanRow],
        generations: &[GenerationRow],
        segments: &BTreeMap<i64, &SegmentRow>,
    ) -> BTreeSet<i64> {
        let state: BTreeMap<i64, &str> = generations
            .iter()
            .map(|g| (g.generation, g.state.as_str()))
            .collect();
        let mut used = BTreeSet::new();
        for m in mappings {
            match state.get(&m.generation) {
                Some(&"committed") => {}
                Some(other) => self.consistency(format!(
                    "generation {} is {other} but maps scan {} to a segment",
                    m.generation, m.scan
                )),
                // A missing generation is a foreign-key finding already.
                None => {}
            }
            match segments.get(&m.segment) {
                Some(seg) if seg.scan != m.scan => self.consistency(format!(
                    "generation {} maps scan {} to segment {} ({}), which holds scan {}",
                    m.generation, m.scan, seg.segment, seg.file, seg.scan
                )),
                Some(_) => {
                    used.insert(m.segment);
                }
                // A missing segment is a foreign-key finding already.
                None => {}
            }
        }
        used
    }

    /// The scans of the live generation (each checked with [`Self::check_live_scan`]), as an
    /// HNSW graph of it must have been built from; and a warning for scans with metadata
    /// that the generation does not have.
    fn check_live_scans(
        &mut self,
        live: i64,
        mapped: &[&GenerationScanRow],
        segments: &BTreeMap<i64, &SegmentRow>,
        views: &BTreeMap<i64, Vec<SegmentViewRow>>,
    ) -> Vec<LiveScan> {
        let mut scans = Vec::new();
        for m in mapped {
            let Some(seg) = segments.get(&m.segment) else {
                continue;
            };
            let seg_views = views.get(&seg.segment).map_or(&[][..], Vec::as_slice);
            self.check_live_scan(live, &m.scan, seg, seg_views);
            scans.push(LiveScan {
                scan: m.scan.clone(),
                segment_file: Path::new(&seg.file)
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default(),
                checksum: seg.checksum as u32,
                rows_per_view: seg_views.iter().map(|v| v.row_count as u32).collect(),
            });
        }
        if let Some(ids) = self.read("read table scans", self.catalog.scan_ids()) {
            for id in ids
                .iter()
                .filter(|id| !mapped.iter().any(|m| &&m.scan == id))
            {
                self.consistency_warning(format!(
                    "scan {id} has metadata but is in no segment of generation {live}"
                ));
            }
        }
        scans
    }

    /// `index_config` and its model row: `Some(None)` when they are incomplete, or absent
    /// before the first commit (which writes them); `None` when they cannot be read.
    fn check_config(&mut self, committed: bool) -> Option<Option<Config>> {
        let catalog = self.catalog;
        let kv = self.read("read table index_config", catalog.config_values())?;
        if kv.is_empty() && !committed {
            return Some(None);
        }
        let mut missing = Vec::new();
        let model = kv.get("model").cloned();
        let dtype = kv.get("dtype").and_then(|d| d.parse::<Dtype>().ok());
        let vectors_per_view = kv
            .get("vectors_per_view")
            .and_then(|v| v.parse::<usize>().ok())
            .filter(|&k| k > 0);
        if model.is_none() {
            missing.push("model");
        }
        if dtype.is_none() {
            missing.push("dtype (f32 or f16)");
        }
        if vectors_per_view.is_none() {
            missing.push("vectors_per_view (a whole number above 0)");
        }
        if !kv.contains_key("view_mode") {
            missing.push("view_mode");
        }
        if !missing.is_empty() {
            self.consistency(format!("index_config lacks {}", missing.join(", ")));
        }
        let (Some(model), Some(dtype), Some(vectors_per_view)) = (model, dtype, vectors_per_view)
        else {
            return Some(None);
        };
        let Some(info) = self.read("read table models", catalog.model(&model))? else {
            self.consistency(format!(
                "index_config names model {model}, which has no row in models"
            ));
            return Some(None);
        };
        Some(Some(Config {
            model,
            dim: info.dim,
            dtype,
            vectors_per_view,
        }))
    }

    /// The question phrases' vectors of the index's model: `dim` finite floats of norm 1
    /// each (readers pass over a damaged one and encode its phrase). Rows of another model
    /// are not checked: no reader of this index uses them.
    fn check_phrase_vectors(&mut self, rows: &[PhraseVectorRow], config: &Config) {
        const SHOWN: usize = 5;
        let bad: Vec<String> = rows
            .iter()
            .filter(|r| r.model == config.model)
            .filter_map(|r| {
                let why = if r.vector.len() != config.dim {
                    format!("{} values, not {}", r.vector.len(), config.dim)
                } else if r.vector.iter().any(|x| !x.is_finite()) {
                    "a value that is not finite".to_string()
                } else if is_unit(&r.vector) {
                    return None;
                } else {
                    format!("norm {:.4}, not 1", norm(&r.vector))
                };
                Some(format!("{:?}: {why}", r.phrase))
            })
            .collect();
        if !bad.is_empty() {
            let shown = first_few(&bad, SHOWN);
            self.consistency(format!(
                "{} phrase vector(s) of the index's model are damaged ({shown}); suggestions \
                 encode those phrases instead, and indexing a building that asks about them replaces them",
                bad.len()
            ));
        }
    }

    /// The generations' states and models; returns the live (last committed) one.
    fn check_generations(
        &mut self,
        generations: &[GenerationRow],
        config: Option<&Config>,
    ) -> Option<i64> {
        for g in generations {
            match g.state.as_str() {
                "committed" | "aborted" => {}
                "building" => self.consistency_warning(format!(
                        "generation {} is still 'building': a `vlloc index` is running, or was killed (the next run marks it aborted)",
                        g.generation
                    )),
                other => self.consistency(format!(
                    "generation {} has the unknown state {other:?}",
                    g.generation
                )),
            }
            if let (Some(c), Some(model)) = (config, &g.model)
                && *model != c.model
            {
                self.consistency(format!(
                    "generation {} was built with model {model}, index_config names {}",
                    g.generation, c.model
                ));
            }
        }
        let live = generations
            .iter()
            .filter(|g| g.state == "committed")
            .map(|g| g.generation)
            .max();
        if live.is_none() {
            self.consistency(
                "no committed generation: there is nothing to locate in (a first `vlloc index` run has not finished)",
            );
        }
        live
    }

    /// A scan of the live generation: its metadata, its views against its segment's, its
    /// distance matrix.
    fn check_live_scan(
        &mut self,
        live: i64,
        scan_id: &str,
        seg: &SegmentRow,
        seg_views: &[SegmentViewRow],
    ) {
        let catalog = self.catalog;
        let Some(loaded) = self.read(&format!("read scan {scan_id}"), catalog.load_scan(scan_id))
        else {
            return;
        };
        let Some(scan) = loaded else {
            self.consistency(format!(
                "generation {live} maps scan {scan_id} to {}, but the scan has no row in scans",
                seg.file
            ));
            return;
        };
        let catalog_views: Vec<&str> = scan.views.iter().map(|v| v.id.as_str()).collect();
        let segment_views: Vec<&str> = seg_views.iter().map(|v| v.view.as_str()).collect();
        if catalog_views != segment_views {
            let at = catalog_views
                .iter()
                .zip(&segment_views)
                .position(|(a, b)| a != b)
                .unwrap_or(catalog_views.len().min(segment_views.len()));
            self.consistency(format!(
                "segment {} lists {} views, scan {scan_id} has {} in views; they first differ at ord {at} ({} in the segment, {} in views)",
                seg.file,
                segment_views.len(),
                catalog_views.len(),
                segment_views.get(at).unwrap_or(&"none"),
                catalog_views.get(at).unwrap_or(&"none"),
            ));
        }
        let n = scan.views.len();
        let joins = |a: usize, b: usize| a != b && a < n && b < n;
        if let Some(e) = scan.edges.iter().find(|e| !joins(e.a, e.b)) {
            self.consistency(format!(
                "scan {scan_id}: edge {}-{} does not join two of its {n} views",
                e.a, e.b
            ));
        }
        if let Some((a, b)) = scan.sight.iter().find(|(a, b)| !joins(*a, *b)) {
            self.consistency(format!(
                "scan {scan_id}: line of sight {a}-{b} does not join two of its {n} views"
            ));
        }
        for check in ScanObject::BOX_CHECKS {
            if let Some((k, why)) =
                (scan.objects.iter().enumerate()).find_map(|(k, o)| check(o).map(|why| (k, why)))
            {
                self.consistency(format!("scan {scan_id}: object {k} has {why}"));
            }
        }
        if let Some(missing) = scan.missing_visibility_data() {
            self.consistency_warning(format!(
                "scan {scan_id} has annotated objects but {missing}: stored before schema 5, or \
                 its files have none; questions and denials about it weigh less than they could \
                 (`vlloc index` stores them)"
            ));
        }
        match catalog.distances(scan_id) {
            Ok(Some(d)) if d.len() == scan.views.len() => {}
            Ok(Some(d)) => self.consistency(format!(
                "scan {scan_id}: the distance matrix is {0} x {0}, the scan has {1} views",
                d.len(),
                scan.views.len()
            )),
            Ok(None) => self.consistency(format!("scan {scan_id} has no distance matrix")),
            Err(e) => {
                let reason = reason_of(&e, self.catalog.path());
                self.consistency(reason);
            }
        }
    }

    /// Every segment the catalog records: its view layout in the catalog, then its file.
    fn check_segments(&mut self, facts: &CatalogFacts) {
        for (seg, in_use) in &facts.segments {
            let views = facts.views.get(&seg.segment).map_or(&[][..], Vec::as_slice);
            self.check_layout(seg, views, facts.config.as_ref());
            self.check_segment_file(seg, *in_use, facts.config.as_ref());
        }
    }

    /// A segment's views: ords 0, 1, 2 ..., each view's rows right after the previous
    /// view's, `vectors_per_view` rows or none, as many rows in all as the segment has.
    fn check_layout(
        &mut self,
        seg: &SegmentRow,
        views: &[SegmentViewRow],
        config: Option<&Config>,
    ) {
        let mut next_row = 0i64;
        for (i, v) in views.iter().enumerate() {
            let bad = if v.ord != i as i64 {
                Some(format!("ord {} where {i} was expected", v.ord))
            } else if v.row_start != next_row {
                Some(format!(
                    "view {} starts at row {}, after {next_row} rows",
                    v.view, v.row_start
                ))
            } else if config
                .is_some_and(|c| v.row_count != 0 && v.row_count != c.vectors_per_view as i64)
            {
                Some(format!(
                    "view {} has {} rows, the index {} per view",
                    v.view,
                    v.row_count,
                    config.map_or(0, |c| c.vectors_per_view)
                ))
            } else {
                None
            };
            if let Some(what) = bad {
                self.consistency(format!("segment {} ({}): {what}", seg.segment, seg.file));
                return;
            }
            next_row += v.row_count;
        }
        if next_row != seg.rows {
            self.consistency(format!(
                "segment {} ({}) has {} rows, its views {next_row}",
                seg.segment, seg.file, seg.rows
            ));
        }
    }

    /// A segment file: present, a header that parses and agrees with the catalog, and a
    /// body whose CRC-32 is the one recorded. A segment no committed generation uses (left
    /// by a killed run for the next to reuse) gets warnings instead of problems: no reader
    /// looks at it, and a writer verifies it before reusing it.
    fn check_segment_file(&mut self, seg: &SegmentRow, in_use: bool, config: Option<&Config>) {
        let (severity, unused_note) = if in_use {
            (Severity::Problem, String::new())
        } else {
            (
                Severity::Warning,
                format!(
                    " (segment {} of generation {}, which no committed generation uses: the next run re-encodes instead of reusing it)",
                    seg.segment, seg.generation
                ),
            )
        };
        let rel = Path::new(&seg.file);
        let inside_vectors = rel.parent() == Some(Path::new(VECTORS_DIR))
            && rel.file_name().is_some_and(|n| !n.is_empty());
        if !inside_vectors {
            self.consistency(format!(
                "segment {} names the file {:?}, which is not inside {VECTORS_DIR}/",
                seg.segment, seg.file
            ));
            return;
        }
        let path = self.root.join(rel);
        self.report.segments += 1;
        let findings = &mut self.report.findings;
        if !path.is_file() {
            findings.push(
                severity,
                Check::SegmentMissing,
                &path,
                format!(
                    "missing: the catalog records it as segment {} of scan {}{unused_note}",
                    seg.segment, seg.scan
                ),
            );
            return;
        }
        let file = match VectorFile::open(&path) {
            Ok(f) => f,
            Err(e) => {
                findings.push(
                    severity,
                    Check::SegmentHeader,
                    &path,
                    format!("{}{unused_note}", reason_of(&e, &path)),
                );
                return;
            }
        };
        self.report.rows += file.rows() as u64;
        self.report.bytes += std::fs::metadata(&path).map_or(0, |m| m.len());
        let findings = &mut self.report.findings;
        let differ = header_mismatches(file.header(), seg, config);
        if !differ.is_empty() {
            findings.push(
                severity,
                Check::SegmentCatalog,
                &path,
                format!(
                    "the header disagrees with the catalog: {}{unused_note}",
                    differ.join(", ")
                ),
            );
        }
        let body = crc32fast::hash(file.encoded_rows(0, file.rows()));
        let message = checksum_mismatch(body, file.header().checksum, seg.checksum);
        if let Some(message) = message {
            findings.push(
                severity,
                Check::SegmentChecksum,
                &path,
                format!("{message}{unused_note}"),
            );
        }
    }

    /// Files in `vectors/` that the catalog does not record, and temporary files in the index
    /// directory: warnings (the next commit removes them).
    fn check_stray_files(&mut self, segment_files: &BTreeSet<String>) {
        let root = self.root;
        let findings = &mut self.report.findings;
        let vectors = root.join(VECTORS_DIR);
        for (path, name) in entries(&vectors) {
            let rel = format!("{VECTORS_DIR}/{name}");
            if segment_files.contains(&rel) {
                continue;
            }
            let what = if is_temp_name(&name) {
                "a temporary file of a `vlloc index` that was killed (or is running now); the next commit removes it"
            } else {
                "no segment the catalog records: readers never use it, and the next commit removes it"
            };
            findings.warning(Check::StrayFile, &path, what);
        }
        for (path, name) in entries(root) {
            if is_temp_name(&name) {
                findings.warning(
                    Check::StrayFile,
                    &path,
                    "a temporary file of a writer that was killed (or is running now)",
                );
            }
        }
    }
}

/// What a segment's header says that the catalog does not: rows, dim, dtype, model.
/// The first `shown` of `items`, "; "-separated, then how many more there are.
fn first_few(items: &[String], shown: usize) -> String {
    let mut text = items[..items.len().min(shown)].join("; ");
    if items.len() > shown {
        text.push_str(&format!("; and {} more", items.len() - shown));
    }
    text
}

fn header_mismatches(header: &Header, seg: &SegmentRow, config: Option<&Config>) -> Vec<String> {
    let mut differ = Vec::new();
    if header.rows as i64 != seg.rows {
        differ.push(format!("{} rows (the catalog: {})", header.rows, seg.rows));
    }
    if let Some(c) = config {
        if header.dim != c.dim {
            differ.push(format!("dim {} (the model's: {})", header.dim, c.dim));
        }
        if header.dtype != c.dtype {
            differ.push(format!(
                "dtype {} (index_config: {})",
                header.dtype, c.dtype
            ));
        }
        let fingerprint = hex::encode(header.fingerprint);
        if fingerprint != c.model {
            differ.push(format!(
                "model fingerprint {fingerprint} (index_config: {})",
                c.model
            ));
        }
    }
    differ
}

/// What is wrong with a segment's three checksums (its body's CRC-32, its header's, the
/// catalog's), said so that it tells which part is damaged; `None` when they agree.
fn checksum_mismatch(body: u32, header: u32, recorded: i64) -> Option<String> {
    let (head_ok, body_ok) = (i64::from(header) == recorded, i64::from(body) == recorded);
    let message = match (body == header, head_ok, body_ok) {
        (true, true, _) => return None,
        (true, false, _) => format!(
            "CRC-32 {body:08x} (header and body agree) is not the {recorded:08x} the catalog recorded: another file in its place"
        ),
        (false, true, _) => format!(
            "the body's CRC-32 is {body:08x}, its header and the catalog say {header:08x}: the data is damaged"
        ),
        (false, false, true) => format!(
            "the header's checksum {header:08x} is damaged: the body's CRC-32 {body:08x} is the one the catalog recorded"
        ),
        (false, false, false) => format!(
            "the body's CRC-32 {body:08x}, the header's {header:08x} and the catalog's {recorded:08x} all differ"
        ),
    };
    Some(message)
}

/// The entries of `dir` with their names, sorted; none if it cannot be read.
pub fn entries(dir: &Path) -> Vec<(PathBuf, String)> {
    let mut out: Vec<(PathBuf, String)> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .map(|e| (e.path(), e.file_name().to_string_lossy().into_owned()))
                .collect()
        })
        .unwrap_or_default();
    out.sort();
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::DistMatrix;
    use crate::store::index_dir::{IndexConfig, ModelInfo, ViewEntry, ViewVectors, Writer};
    use crate::store::synthetic::chain_scan;

    fn write_scan(w: &mut Writer, id: &str, salt: f32) {
        let scan = chain_scan(id, 3, 1.5, |i| format!("{id}v{i}"));
        let entries = (0..3)
            .map(|i| ViewEntry {
                content_hash: Some(format!("{id}-{i}-{salt}")),
                vectors: ViewVectors::Encoded(vec![i as f32 + salt, 1.0, 0.0, 0.5]),
            })
            .collect();
        let d = DistMatrix::shortest_paths(3, &scan.edges);
        w.write_scan(&scan, d, entries).unwrap();
    }

    fn config() -> IndexConfig {
        IndexConfig {
            model: ModelInfo {
                name: "m".into(),
                fingerprint: hex::encode([3u8; 32]),
                dim: 4,
                logit_scale: 100.0,
            },
            view_mode: "pano".into(),
            vectors_per_view: 1,
            dtype: Dtype::F32,
        }
    }

    #[test]
    fn a_killed_runs_segment_is_checked_but_only_warned_about() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let mut w = Writer::begin(root, config()).unwrap();
        write_scan(&mut w, "A", 0.0);
        w.commit(&serde_json::json!({})).unwrap();
        let clean = verify_store(root).unwrap();
        assert!(clean.findings.0.is_empty(), "{:?}", clean.findings);
        assert_eq!((clean.segments, clean.rows), (1, 3));
        let live = clean.live.unwrap();
        assert_eq!((live.generation, live.dim), (1, 4));
        assert_eq!(live.scans[0].rows_per_view, vec![1, 1, 1]);
        // A second run writes scan A again and dies before committing: its segment stays
        // recorded (the next run reuses its rows) and its generation stays 'building'.
        let mut w = Writer::begin(root, config()).unwrap();
        write_scan(&mut w, "A", 5.0);
        drop(w);
        let seg = root.join(VECTORS_DIR).join("A-g2.vec");
        let mut bytes = std::fs::read(&seg).unwrap();
        bytes[crate::store::vectors::HEADER_LEN + 3] ^= 0x40;
        std::fs::write(&seg, bytes).unwrap();
        let report = verify_store(root).unwrap();
        let found: Vec<(Severity, Check)> = report
            .findings
            .0
            .iter()
            .map(|f| (f.severity, f.check))
            .collect();
        assert_eq!(
            found,
            vec![
                (Severity::Warning, Check::CatalogConsistency),
                (Severity::Warning, Check::SegmentChecksum),
            ],
            "{:#?}",
            report.findings
        );
        assert!(
            report.findings.0[0]
                .message
                .contains("generation 2 is still 'building'")
        );
        let damaged = &report.findings.0[1];
        assert_eq!(damaged.file, seg);
        assert!(
            damaged.message.contains("no committed generation uses"),
            "{}",
            damaged.message
        );
        assert_eq!(report.live_generation, Some(1));
    }

    #[test]
    fn the_checksum_message_says_which_part_is_damaged() {
        assert_eq!(checksum_mismatch(7, 7, 7), None);
        let says = |b, h, c: i64| checksum_mismatch(b, h, c).unwrap();
        assert!(says(1, 7, 7).contains("the data is damaged"));
        assert!(says(7, 1, 7).contains("the header's checksum 00000001 is damaged"));
        assert!(says(1, 1, 7).contains("another file in its place"));
        assert!(says(1, 2, 3).contains("all differ"));
    }

    #[test]
    fn check_names_are_kebab_case_and_serialised_as_such() {
        let json = serde_json::to_string(&Check::SegmentChecksum).unwrap();
        assert_eq!(json, "\"segment-checksum\"");
        assert!(is_temp_name(".A-g1.vec.tmp-77"));
        assert!(!is_temp_name("A-g1.vec"));
    }
}
