//! A bundle: what one shard of a sharded `vlloc index --bundle DIR` writes instead of a
//! generation, self-contained and immutable, for `vlloc merge` to commit into an index.
//!
//! ```text
//! DIR/manifest.json          written last: DIR is a bundle if and only if it exists
//! DIR/vectors/<scan>.vec     the scan's segment (the vector file format, the same bytes
//!                            an index would hold)
//! DIR/distances/<scan>.f32   its all-pairs distances: n*n little-endian f32, row-major in
//!                            catalog order, +inf = unreachable
//! DIR/partial/<scan>.json    only while unfinished: a written scan's manifest entry, read
//!                            by a rerun to resume; removed once the manifest is durable
//! ```
//!
//! Each scan's files are written under temporary names, fsynced and renamed, then its entry
//! in `partial/`; the manifest (model, view mode, dtype, shard, and per scan its metadata,
//! view layout and content hashes, failures, and the size and sha256 of its two files) is
//! written last, fsynced, and the directory fsynced. A killed run therefore leaves no bundle
//! (no manifest: a rerun resumes from `partial/`) or a whole one. The manifest is JSON; its
//! last member, `sha256`, is the hex sha256 of the compact serialisation of the rest (members
//! in file order), so a damaged manifest is refused even when it still parses.
use std::collections::{BTreeSet, HashMap, HashSet};
use std::fs::File;
use std::io::Read;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::catalog::{SegmentView, content_hash, is_unit_within, le_floats, norm};
use super::error::StoreError;
use super::fs;
use super::index_dir::{
    IndexConfig, ModelInfo, ScanSink, SegmentWrite, ViewEntry, ViewVectors, fingerprint_bytes,
    segment_layout, write_segment,
};
use super::vectors::{Dtype, Header, VectorFile};
use crate::dataset::{Edge, Scan, ScanObject, View, house};
use crate::graph::DistMatrix;
use crate::model::ModelLocation;

/// The manifest's file name; its presence is what makes a directory a bundle.
pub const MANIFEST_FILE: &str = "manifest.json";
/// The `format` member of every manifest.
pub const FORMAT: &str = "vlloc-bundle";
/// The manifest version this vlloc writes and reads.
pub const VERSION: u32 = 1;
/// The largest manifest read (about 50 KiB a scan of 100 views with its objects: a shard of
/// 10,000 such scans fits many times over; a larger file is refused, not read into memory).
pub const MAX_MANIFEST_BYTES: u64 = 1 << 30;
/// The largest partial entry read while resuming.
const MAX_ENTRY_BYTES: u64 = 64 << 20;
/// The most vectors a view may have (`--view-mode crops:K` allows K up to 64).
const MAX_VECTORS_PER_VIEW: usize = 64;
/// The largest embedding dimension a manifest may declare.
const MAX_DIM: usize = 1 << 16;

/// The most views a bundle's scan may have: its distance matrix is read whole (256 MiB at
/// this bound). A connectivity file within its 64 MiB bound holds fewer than 4,000 views, since
/// each record lists every other view's line of sight.
pub const MAX_VIEWS_PER_SCAN: usize = 8192;
const VECTORS: &str = "vectors";
const DISTANCES: &str = "distances";
const PARTIAL: &str = "partial";

/// The most shards a job may be split into (one per building of a very large portfolio; far
/// more than there are machines to run them), on the command line and in a manifest.
pub const MAX_SHARDS: u32 = 65_536;

/// Which of `count` shards a bundle holds (0-based `index`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Shard {
    /// This shard, `0..count`.
    pub index: u32,
    /// How many shards the scans were split into.
    pub count: u32,
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// A bundle's manifest, as stored (see the module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Always [`FORMAT`].
    pub format: String,
    /// [`VERSION`].
    pub version: u32,
    /// The model every vector comes from.
    pub model: ModelRecord,
    /// Where the model was when the shard ran (merge records it as `vlloc index` does).
    pub model_location: Option<LocationRecord>,
    /// How panoramas became vectors (`pano`, `squash`, `crops:K:FOV`).
    pub view_mode: String,
    /// Vectors per view.
    pub vectors_per_view: usize,
    /// `f32` or `f16`.
    pub dtype: String,
    /// The shard, when the scans were chosen with `--shard`.
    pub shard: Option<Shard>,
    /// The scans, in the order they were indexed.
    pub scans: Vec<ScanEntry>,
}

/// The model of a bundle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelRecord {
    /// Its name.
    pub name: String,
    /// Hex sha256 fingerprint of its files.
    pub fingerprint: String,
    /// Embedding dimension.
    pub dim: usize,
    /// Softmax multiplier.
    pub logit_scale: f32,
}

/// Where the model was.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LocationRecord {
    /// The model directory, absolute.
    pub path: String,
    /// The signature of its files' metadata.
    pub stat: String,
}

/// One scan of a bundle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScanEntry {
    /// Everything the catalog stores about the scan.
    pub scan: ScanRecord,
    /// The catalog's content hash of that metadata (`catalog::content_hash`).
    pub content_hash: String,
    /// Per view in catalog order: its image content hash and its rows in the segment.
    pub views: Vec<LayoutView>,
    /// The views without a vector, with why.
    pub failures: Vec<FailureRecord>,
    /// The segment file.
    pub vectors: FileRecord,
    /// Rows in the segment.
    pub rows: usize,
    /// CRC-32 of the segment's body, as in its header.
    pub crc32: u32,
    /// The distance matrix file.
    pub distances: FileRecord,
}

/// One view's place in a bundle's segment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LayoutView {
    /// View id.
    pub view: String,
    /// sha256 of its image files (None: no image read).
    pub content_hash: Option<String>,
    /// Its rows in the segment (0: no vector), consecutive in view order.
    pub rows: usize,
}

/// A view without a vector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FailureRecord {
    /// View id.
    pub view: String,
    /// The image file concerned, if any.
    pub path: Option<String>,
    /// What went wrong.
    pub reason: String,
}

/// A file of a bundle, with what it must hold.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileRecord {
    /// Relative to the bundle directory.
    pub file: String,
    /// Its length.
    pub bytes: u64,
    /// Hex sha256 of its bytes.
    pub sha256: String,
}

/// A scan's metadata as a manifest stores it (the fields of [`Scan`], spelled out so the
/// manifest's format does not follow the dataset types by accident).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScanRecord {
    /// Scan id.
    pub id: String,
    /// Connectivity records, included or not.
    pub records: usize,
    /// Included views, catalog order.
    pub views: Vec<ViewRecord>,
    /// Navigable edges as `[a, b, length]` (view indices, metres).
    pub edges: Vec<(usize, usize, f64)>,
    /// Levels as `[index, label]`.
    pub levels: Vec<(i64, Option<String>)>,
    /// Regions.
    pub regions: Vec<RegionRecord>,
    /// Annotated objects.
    pub objects: Vec<ObjectRecord>,
    /// Lines of sight as `[a, b]` view indices, `a < b` (absent in bundles from before them).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sight: Vec<(usize, usize)>,
    /// The region file read, if any.
    pub region_source: Option<String>,
}

/// A view of a [`ScanRecord`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewRecord {
    /// View id.
    pub id: String,
    /// Its connectivity record.
    pub record: usize,
    /// Camera centre, metres.
    pub position: [f64; 3],
    /// Camera height above the floor.
    pub height: Option<f64>,
    /// Index into the scan's regions.
    pub region: Option<usize>,
}

/// A region of a [`ScanRecord`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegionRecord {
    /// `region_index`.
    pub index: i64,
    /// Its level.
    pub level: Option<i64>,
    /// One-character label code.
    pub code: String,
    /// Centre.
    pub position: [f64; 3],
    /// Bounding box, low then high corner.
    pub bbox: [f64; 6],
}

/// An object of a [`ScanRecord`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectRecord {
    /// Index into the scan's regions.
    pub region: Option<usize>,
    /// Category name.
    pub name: Option<String>,
    /// mpcat40 category.
    pub mpcat40: Option<String>,
    /// Centre.
    pub position: [f64; 3],
    /// Box radii, where the `.house` record had them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub half_extents: Option<[f64; 3]>,
    /// Box axes (the first two, unit vectors), where the `.house` record had them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axes: Option<[[f64; 3]; 2]>,
}

impl ScanRecord {
    /// The record of a scan.
    pub fn of(scan: &Scan) -> ScanRecord {
        ScanRecord {
            id: scan.id.clone(),
            records: scan.records,
            views: scan
                .views
                .iter()
                .map(|v| ViewRecord {
                    id: v.id.clone(),
                    record: v.record,
                    position: v.position,
                    height: v.height,
                    region: v.region,
                })
                .collect(),
            edges: scan.edges.iter().map(|e| (e.a, e.b, e.length)).collect(),
            levels: scan
                .levels
                .iter()
                .map(|l| (l.index, l.label.clone()))
                .collect(),
            regions: scan
                .regions
                .iter()
                .map(|r| RegionRecord {
                    index: r.index,
                    level: r.level,
                    code: r.code.to_string(),
                    position: r.position,
                    bbox: r.bbox,
                })
                .collect(),
            objects: scan
                .objects
                .iter()
                .map(|o| ObjectRecord {
                    region: o.region,
                    name: o.name.clone(),
                    mpcat40: o.mpcat40.clone(),
                    position: o.position,
                    half_extents: o.half_extents,
                    axes: o.axes,
                })
                .collect(),
            sight: scan.sight.clone(),
            region_source: scan.region_source.as_ref().map(|p| p.display().to_string()),
        }
    }

    /// The scan back, its indices checked.
    pub fn to_scan(&self) -> Result<Scan, String> {
        let regions = self.regions.len();
        let views = self.views.len();
        let region_ok = |r: Option<usize>| r.is_none_or(|r| r < regions);
        if let Some(v) = self.views.iter().find(|v| !region_ok(v.region)) {
            return Err(format!("view {} names a region that does not exist", v.id));
        }
        if let Some(o) = self.objects.iter().find(|o| !region_ok(o.region)) {
            return Err(format!(
                "an object names region {:?}, which does not exist",
                o.region
            ));
        }
        if let Some(p) = self.sight.iter().find(|p| p.0 >= p.1 || p.1 >= views) {
            return Err(format!(
                "line of sight {}-{} does not join two of the scan's {views} views",
                p.0, p.1
            ));
        }
        // Sorted and each once, as a scan's are: its content hash is over them in order.
        if let Some(w) = self.sight.windows(2).find(|w| w[0] >= w[1]) {
            return Err(format!(
                "lines of sight are not in order, each once: {}-{} before {}-{}",
                w[0].0, w[0].1, w[1].0, w[1].1
            ));
        }
        if let Some(e) = self.edges.iter().find(|e| e.0 >= views || e.1 >= views) {
            return Err(format!(
                "edge {}-{} names a view that does not exist",
                e.0, e.1
            ));
        }
        if let Some(e) = self.edges.iter().find(|e| !(e.2.is_finite() && e.2 >= 0.0)) {
            return Err(format!(
                "edge {}-{} has length {}, not a distance",
                e.0, e.1, e.2
            ));
        }
        let mut code = Vec::with_capacity(regions);
        for r in &self.regions {
            let mut chars = r.code.chars();
            match (chars.next(), chars.next()) {
                (Some(c), None) => code.push(c),
                _ => {
                    return Err(format!(
                        "region {} has label code {:?}, not one character",
                        r.index, r.code
                    ));
                }
            }
        }
        let scan = Scan {
            id: self.id.clone(),
            records: self.records,
            views: self
                .views
                .iter()
                .map(|v| View {
                    id: v.id.clone(),
                    record: v.record,
                    position: v.position,
                    height: v.height,
                    region: v.region,
                })
                .collect(),
            edges: self
                .edges
                .iter()
                .map(|&(a, b, length)| Edge { a, b, length })
                .collect(),
            levels: self
                .levels
                .iter()
                .map(|(index, label)| house::Level {
                    index: *index,
                    label: label.clone(),
                })
                .collect(),
            regions: self
                .regions
                .iter()
                .zip(code)
                .map(|(r, code)| house::Region {
                    index: r.index,
                    level: r.level,
                    code,
                    position: r.position,
                    bbox: r.bbox,
                })
                .collect(),
            objects: self
                .objects
                .iter()
                .map(|o| ScanObject {
                    region: o.region,
                    name: o.name.clone(),
                    mpcat40: o.mpcat40.clone(),
                    position: o.position,
                    half_extents: o.half_extents,
                    axes: o.axes,
                })
                .collect(),
            sight: self.sight.clone(),
            region_source: self.region_source.as_ref().map(PathBuf::from),
        };
        for check in ScanObject::BOX_CHECKS {
            if let Some(why) = scan.objects.iter().find_map(check) {
                return Err(format!("an object has {why}"));
            }
        }
        Ok(scan)
    }
}

impl Manifest {
    /// The index configuration the bundle's vectors have.
    pub fn config(&self) -> Result<IndexConfig, String> {
        Ok(IndexConfig {
            model: ModelInfo {
                name: self.model.name.clone(),
                fingerprint: self.model.fingerprint.clone(),
                dim: self.model.dim,
                logit_scale: self.model.logit_scale,
            },
            view_mode: self.view_mode.clone(),
            vectors_per_view: self.vectors_per_view,
            dtype: self.dtype.parse::<Dtype>()?,
        })
    }

    fn new(
        config: &IndexConfig,
        location: Option<&ModelLocation>,
        shard: Option<Shard>,
        scans: Vec<ScanEntry>,
    ) -> Manifest {
        Manifest {
            format: FORMAT.into(),
            version: VERSION,
            model: ModelRecord {
                name: config.model.name.clone(),
                fingerprint: config.model.fingerprint.clone(),
                dim: config.model.dim,
                logit_scale: config.model.logit_scale,
            },
            model_location: location.map(|l| LocationRecord {
                path: l.path.clone(),
                stat: l.stat.clone(),
            }),
            view_mode: config.view_mode.clone(),
            vectors_per_view: config.vectors_per_view,
            dtype: config.dtype.name().into(),
            shard,
            scans,
        }
    }

    /// The model location recorded, if any.
    pub fn model_location(&self) -> Option<ModelLocation> {
        self.model_location.as_ref().map(|l| ModelLocation {
            path: l.path.clone(),
            stat: l.stat.clone(),
        })
    }
}

/// The manifest's bytes: compact JSON whose last member `sha256` covers the rest.
fn manifest_bytes(manifest: &Manifest) -> Result<Vec<u8>, String> {
    let mut value = serde_json::to_value(manifest).map_err(|e| e.to_string())?;
    let body = serde_json::to_vec(&value).map_err(|e| e.to_string())?;
    let sum = hex::encode(Sha256::digest(&body));
    if let Some(object) = value.as_object_mut() {
        object.insert("sha256".into(), sum.into());
    }
    let mut bytes = serde_json::to_vec(&value).map_err(|e| e.to_string())?;
    bytes.push(b'\n');
    Ok(bytes)
}

/// A scan id as a file name of a bundle: it names `vectors/<id>.vec`, so nothing that could
/// leave the directory or hide a file.
fn check_scan_id(id: &str) -> Result<(), String> {
    let ok = !id.is_empty()
        && id.len() <= 200
        && !id.starts_with('.')
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    if ok {
        Ok(())
    } else {
        Err(format!(
            "scan id {id:?} cannot name a bundle file: 1 to 200 ASCII letters, digits, '-', '_' or '.', not starting with '.'"
        ))
    }
}

fn vectors_rel(scan: &str) -> String {
    format!("{VECTORS}/{scan}.vec")
}

fn distances_rel(scan: &str) -> String {
    format!("{DISTANCES}/{scan}.f32")
}

fn distances_bytes(d: &DistMatrix) -> Vec<u8> {
    d.as_slice().iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The length and hex sha256 of a file, streamed.
fn sha256_file(path: &Path) -> Result<(u64, String), StoreError> {
    let mut file = File::open(path).map_err(|e| StoreError::io(path, e))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut len = 0u64;
    loop {
        let n = file.read(&mut buf).map_err(|e| StoreError::io(path, e))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
        len += n as u64;
    }
    Ok((len, hex::encode(h.finalize())))
}

fn bundle_error(path: &Path, reason: impl Into<String>) -> StoreError {
    StoreError::Bundle {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Reads at most `max` bytes of `path`; a longer file is an error naming it.
fn read_bounded(path: &Path, max: u64) -> Result<Vec<u8>, StoreError> {
    let file = File::open(path).map_err(|e| StoreError::io(path, e))?;
    let mut bytes = Vec::new();
    file.take(max + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| StoreError::io(path, e))?;
    if bytes.len() as u64 > max {
        return Err(bundle_error(
            path,
            format!("larger than the {max} bytes a bundle file of this kind may have"),
        ));
    }
    Ok(bytes)
}

/// Parses and checks a manifest's bytes (its checksum, format, version and every entry);
/// errors say what is wrong, the caller names the file.
fn parse_manifest(bytes: &[u8]) -> Result<Manifest, String> {
    let mut value: serde_json::Value =
        serde_json::from_slice(bytes).map_err(|e| format!("not JSON ({e})"))?;
    let object = value.as_object_mut().ok_or("not a JSON object")?;
    let recorded = match object.shift_remove("sha256") {
        Some(serde_json::Value::String(s)) => s,
        _ => return Err("no sha256 member".into()),
    };
    let body = serde_json::to_vec(&value).map_err(|e| e.to_string())?;
    let computed = hex::encode(Sha256::digest(&body));
    if computed != recorded {
        return Err(format!(
            "its content does not match its checksum (sha256 {recorded} recorded, {computed} computed)"
        ));
    }
    if value.get("format").and_then(|f| f.as_str()) != Some(FORMAT) {
        return Err(format!("not a {FORMAT} manifest"));
    }
    match value.get("version").and_then(|v| v.as_u64()) {
        Some(v) if v == u64::from(VERSION) => {}
        other => {
            return Err(format!(
                "manifest version {other:?}; this vlloc reads version {VERSION}"
            ));
        }
    }
    let manifest: Manifest = serde_json::from_value(value).map_err(|e| e.to_string())?;
    check_manifest(&manifest)?;
    Ok(manifest)
}

/// Everything a manifest promises that can be checked without its files.
fn check_manifest(m: &Manifest) -> Result<(), String> {
    let config = m.config()?;
    fingerprint_bytes(&config.model.fingerprint).map_err(|e| e.to_string())?;
    if !(1..=MAX_VECTORS_PER_VIEW).contains(&m.vectors_per_view) {
        return Err(format!(
            "vectors_per_view {} is out of range: 1 to {MAX_VECTORS_PER_VIEW}",
            m.vectors_per_view
        ));
    }
    if !(1..=MAX_DIM).contains(&m.model.dim) {
        return Err(format!(
            "dim {} is out of range: 1 to {MAX_DIM}",
            m.model.dim
        ));
    }
    if !(m.model.logit_scale.is_finite() && m.model.logit_scale > 0.0) {
        return Err(format!(
            "logit_scale {} is not a positive number",
            m.model.logit_scale
        ));
    }
    if let Some(s) = m.shard
        && (!(1..=MAX_SHARDS).contains(&s.count) || s.index >= s.count)
    {
        return Err(format!("shard {s} is not a shard of 1 to {MAX_SHARDS}"));
    }
    let mut seen = HashSet::new();
    for e in &m.scans {
        let id = &e.scan.id;
        let bad = |what: String| format!("scan {id}: {what}");
        check_scan_id(id)?;
        if e.scan.views.len() > MAX_VIEWS_PER_SCAN {
            return Err(bad(format!(
                "{} views, over the {MAX_VIEWS_PER_SCAN} a scan may have",
                e.scan.views.len()
            )));
        }
        if !seen.insert(id.clone()) {
            return Err(bad("listed twice".into()));
        }
        if e.vectors.file != vectors_rel(id) || e.distances.file != distances_rel(id) {
            return Err(bad("its files are not named after it".into()));
        }
        let scan = e.scan.to_scan().map_err(&bad)?;
        if content_hash(&scan) != e.content_hash {
            return Err(bad("its metadata does not match its content hash".into()));
        }
        let same_views = e.views.len() == scan.views.len()
            && e.views.iter().zip(&scan.views).all(|(l, v)| l.view == v.id);
        if !same_views {
            return Err(bad("the view layout does not list its views".into()));
        }
        if let Some(l) = e
            .views
            .iter()
            .find(|l| l.rows != 0 && l.rows != m.vectors_per_view)
        {
            return Err(bad(format!("view {} has {} rows", l.view, l.rows)));
        }
        let failed: BTreeSet<&str> = e.failures.iter().map(|f| f.view.as_str()).collect();
        let empty: BTreeSet<&str> = e
            .views
            .iter()
            .filter(|l| l.rows == 0)
            .map(|l| l.view.as_str())
            .collect();
        if failed != empty || failed.len() != e.failures.len() {
            return Err(bad("its failures are not its views without rows".into()));
        }
        if e.views.iter().map(|l| l.rows).sum::<usize>() != e.rows {
            return Err(bad(
                "the layout's rows do not add up to the segment's".into()
            ));
        }
        let n = scan.views.len() as u64;
        if e.distances.bytes != n * n * 4 {
            return Err(bad(format!(
                "a distance matrix of {} bytes for {n} views",
                e.distances.bytes
            )));
        }
        // Bounded above: rows, dim and the value size all are.
        let segment =
            super::vectors::HEADER_LEN as u64 + (e.rows * m.model.dim * config.dtype.size()) as u64;
        if e.vectors.bytes != segment {
            return Err(bad(format!(
                "a segment of {} bytes for {} rows of {} values ({segment} bytes)",
                e.vectors.bytes, e.rows, m.model.dim
            )));
        }
    }
    Ok(())
}

/// A scan read back from a bundle, its files checked: what `Writer::write_scan` takes.
pub struct LoadedScan {
    /// The scan's metadata.
    pub scan: Scan,
    /// Its distances.
    pub distances: DistMatrix,
    /// One entry per view: stored vectors or a failure.
    pub views: Vec<ViewEntry>,
}

/// A finished bundle, opened for reading: its manifest checked.
#[derive(Debug)]
pub struct Bundle {
    root: PathBuf,
    manifest: Manifest,
    config: IndexConfig,
}

impl Bundle {
    /// Opens the bundle at `root`, reading and checking its manifest (not yet its files: see
    /// [`Bundle::verify_scan`]). A directory without a manifest is an unfinished bundle.
    pub fn open(root: &Path) -> Result<Bundle, StoreError> {
        let path = root.join(MANIFEST_FILE);
        if !path.is_file() {
            let why = if root.is_dir() {
                "not a finished bundle: no manifest.json (its `vlloc index --bundle` was stopped or is still running; rerun it to finish)"
            } else {
                "no such bundle directory"
            };
            return Err(bundle_error(root, why));
        }
        let bytes = read_bounded(&path, MAX_MANIFEST_BYTES)?;
        let manifest = parse_manifest(&bytes)
            .map_err(|e| bundle_error(&path, format!("damaged bundle manifest: {e}")))?;
        let config = manifest
            .config()
            .map_err(|e| bundle_error(&path, format!("damaged bundle manifest: {e}")))?;
        Ok(Bundle {
            root: root.to_path_buf(),
            manifest,
            config,
        })
    }

    /// The bundle directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Its manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The configuration of its vectors.
    pub fn config(&self) -> &IndexConfig {
        &self.config
    }

    fn check_file(&self, record: &FileRecord) -> Result<(), StoreError> {
        let path = self.root.join(&record.file);
        let (len, sum) = sha256_file(&path)?;
        check_record(&path, record, len, &sum)
    }

    /// Checks scan `i`'s two files against the manifest: length and sha256.
    pub fn verify_scan(&self, i: usize) -> Result<(), StoreError> {
        let e = &self.manifest.scans[i];
        self.check_file(&e.vectors)?;
        self.check_file(&e.distances)
    }

    /// Reads scan `i` back, checking each file's bytes against the manifest as they are read
    /// (so a file changed since [`Bundle::verify_scan`] is caught too) and the segment's header
    /// against the bundle's configuration.
    pub fn load_scan(&self, i: usize) -> Result<LoadedScan, StoreError> {
        let e = &self.manifest.scans[i];
        let manifest_path = self.root.join(MANIFEST_FILE);
        let scan = e
            .scan
            .to_scan()
            .map_err(|why| bundle_error(&manifest_path, why))?;
        let vec_path = self.root.join(&e.vectors.file);
        let bytes = read_checked(&vec_path, &e.vectors)?;
        let header = Header::parse(&bytes, &vec_path)?;
        let c = &self.config;
        let fingerprint = fingerprint_bytes(&c.model.fingerprint)?;
        if header.dtype != c.dtype
            || header.dim != c.model.dim
            || header.fingerprint != fingerprint
            || header.rows != e.rows
            || header.checksum != e.crc32
        {
            return Err(bundle_error(
                &vec_path,
                "the segment's header does not match the manifest (dtype, dim, model, rows or CRC)",
            ));
        }
        let body = &bytes[super::vectors::HEADER_LEN..];
        if crc32fast::hash(body) != header.checksum {
            return Err(bundle_error(
                &vec_path,
                "the segment's body fails its CRC-32",
            ));
        }
        let width = c.model.dim * c.dtype.size();
        if let Some((k, norm)) = first_non_unit_row(body, c.model.dim, c.dtype) {
            return Err(bundle_error(
                &vec_path,
                format!(
                    "row {k} of the segment is not a unit vector of finite values (norm {norm}): \
                     not what an encoder writes"
                ),
            ));
        }
        let mut row = 0usize;
        let views = e
            .views
            .iter()
            .map(|l| {
                let vectors = if l.rows == 0 {
                    let f = e.failures.iter().find(|f| f.view == l.view);
                    ViewVectors::Failed {
                        path: f.and_then(|f| f.path.as_ref()).map(PathBuf::from),
                        reason: f.map(|f| f.reason.clone()).unwrap_or_default(),
                    }
                } else {
                    let range = row * width..(row + l.rows) * width;
                    row += l.rows;
                    ViewVectors::Stored(body[range].to_vec())
                };
                ViewEntry {
                    content_hash: l.content_hash.clone(),
                    vectors,
                }
            })
            .collect();
        let dist_path = self.root.join(&e.distances.file);
        let raw = read_checked(&dist_path, &e.distances)?;
        let distances = DistMatrix::from_raw(scan.views.len(), le_floats(&raw))
            .ok_or_else(|| bundle_error(&dist_path, "not an n x n matrix"))?;
        // The matrix is the scan's shortest paths, which merge can compute itself: one that
        // says otherwise (negative, NaN, another graph's) is refused, not committed.
        let own = DistMatrix::shortest_paths(scan.views.len(), &scan.edges);
        if let Some((a, b)) = first_disagreement(&distances, &own) {
            return Err(bundle_error(
                &dist_path,
                format!(
                    "the distance from view {a} to view {b} is {:?} m, its edges give {:?} m",
                    distances.get(a, b),
                    own.get(a, b)
                ),
            ));
        }
        Ok(LoadedScan {
            scan,
            distances,
            views,
        })
    }
}

/// The first row of `body` (rows of `dim` values of `dtype`) that is not an L2-normalised
/// vector of finite values, with its norm. f16 rows hold the norm to about 1e-3.
fn first_non_unit_row(body: &[u8], dim: usize, dtype: Dtype) -> Option<(usize, f32)> {
    let tolerance = match dtype {
        Dtype::F32 => 1e-3,
        Dtype::F16 => 1e-2,
    };
    body.chunks_exact((dim * dtype.size()).max(1))
        .enumerate()
        .find_map(|(k, row)| {
            let values: Vec<f32> = match dtype {
                Dtype::F32 => le_floats(row),
                Dtype::F16 => row
                    .chunks_exact(2)
                    .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                    .collect(),
            };
            (!is_unit_within(&values, tolerance)).then(|| (k, norm(&values)))
        })
}

/// The first pair of views whose distances differ by more than f32 rounding (both
/// unreachable agrees).
fn first_disagreement(given: &DistMatrix, own: &DistMatrix) -> Option<(usize, usize)> {
    let n = own.len();
    (0..n)
        .flat_map(|a| (0..n).map(move |b| (a, b)))
        .find(|&(a, b)| match (given.get(a, b), own.get(a, b)) {
            (Some(x), Some(y)) => (x - y).abs() > 1e-4 * y.max(1.0),
            (None, None) => false,
            _ => true,
        })
}

fn check_record(path: &Path, record: &FileRecord, len: u64, sum: &str) -> Result<(), StoreError> {
    if len != record.bytes {
        return Err(bundle_error(
            path,
            format!(
                "damaged bundle file: {len} bytes, the manifest says {}",
                record.bytes
            ),
        ));
    }
    if sum != record.sha256 {
        return Err(bundle_error(
            path,
            format!(
                "damaged bundle file: sha256 {sum}, the manifest says {}",
                record.sha256
            ),
        ));
    }
    Ok(())
}

/// Reads a whole bundle file whose length the manifest bounds, and checks it.
fn read_checked(path: &Path, record: &FileRecord) -> Result<Vec<u8>, StoreError> {
    let bytes = read_bounded(path, record.bytes)?;
    let sum = hex::encode(Sha256::digest(&bytes));
    check_record(path, record, bytes.len() as u64, &sum)?;
    Ok(bytes)
}

/// A scan a killed run finished, as its `partial/` entry says, with the configuration it
/// was written under.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct PartialEntry {
    model: String,
    view_mode: String,
    vectors_per_view: usize,
    dtype: String,
    entry: ScanEntry,
}

/// Writes a bundle: the [`ScanSink`] of `vlloc index --bundle`. Holds an `flock` on the
/// directory, so two shards given the same directory cannot interleave.
pub struct BundleWriter {
    root: PathBuf,
    _lock: File,
    config: IndexConfig,
    fingerprint: [u8; 32],
    shard: Option<Shard>,
    location: Option<ModelLocation>,
    done: Vec<ScanEntry>,
    partial: HashMap<String, ScanEntry>,
    by_hash: HashMap<String, (String, Range<usize>)>,
    open_files: HashMap<String, Option<Arc<VectorFile>>>,
    resumed: usize,
}

impl BundleWriter {
    /// Starts (or resumes) an unfinished bundle at `root`, creating it. A finished bundle
    /// (one with a manifest) is refused: bundles are immutable. Scans that a killed run
    /// finished under the same configuration, and whose files still match their entries,
    /// are reused; other leftovers are removed.
    pub fn begin(
        root: &Path,
        config: IndexConfig,
        shard: Option<Shard>,
        location: Option<ModelLocation>,
    ) -> Result<BundleWriter, StoreError> {
        let finished = || {
            root.join(MANIFEST_FILE).exists().then(|| {
                bundle_error(
                    root,
                    "already a finished bundle (it has a manifest.json); bundles are immutable: merge it, or write to another --bundle directory",
                )
            })
        };
        if let Some(e) = finished() {
            return Err(e);
        }
        for dir in [VECTORS, DISTANCES, PARTIAL] {
            fs::create_dir_durably(&root.join(dir))?;
        }
        let lock = fs::lock_writer(root).map_err(|e| match e {
            StoreError::Locked { path } => bundle_error(
                &path,
                "another `vlloc index --bundle` is writing this bundle (lock held)",
            ),
            other => other,
        })?;
        // Again under the lock: a run that held it may have finished the bundle meanwhile.
        if let Some(e) = finished() {
            return Err(e);
        }
        let fingerprint = fingerprint_bytes(&config.model.fingerprint)?;
        let mut w = BundleWriter {
            root: root.to_path_buf(),
            _lock: lock,
            config,
            fingerprint,
            shard,
            location,
            done: Vec::new(),
            partial: HashMap::new(),
            by_hash: HashMap::new(),
            open_files: HashMap::new(),
            resumed: 0,
        };
        w.load_partial()?;
        Ok(w)
    }

    /// Reads `partial/`: keeps entries of this configuration whose files check out, removes
    /// the others and every temporary file a killed run left.
    fn load_partial(&mut self) -> Result<(), StoreError> {
        for dir in [VECTORS, DISTANCES, PARTIAL] {
            let d = self.root.join(dir);
            for entry in std::fs::read_dir(&d).map_err(|e| StoreError::io(&d, e))? {
                let entry = entry.map_err(|e| StoreError::io(&d, e))?;
                if entry.file_name().to_string_lossy().starts_with('.') {
                    let p = entry.path();
                    std::fs::remove_file(&p).map_err(|e| StoreError::io(&p, e))?;
                }
            }
        }
        let dir = self.root.join(PARTIAL);
        let mut names: Vec<PathBuf> = std::fs::read_dir(&dir)
            .map_err(|e| StoreError::io(&dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .collect();
        names.sort();
        for path in names {
            match self.usable_partial(&path) {
                Some(entry) => {
                    for (l, rows) in entry.views.iter().zip(row_ranges(&entry.views)) {
                        if let Some(h) = &l.content_hash
                            && l.rows > 0
                        {
                            self.by_hash
                                .insert(h.clone(), (entry.scan.id.clone(), rows));
                        }
                    }
                    self.partial.insert(entry.scan.id.clone(), entry);
                }
                None => {
                    std::fs::remove_file(&path).map_err(|e| StoreError::io(&path, e))?;
                }
            }
        }
        Ok(())
    }

    fn usable_partial(&self, path: &Path) -> Option<ScanEntry> {
        let bytes = read_bounded(path, MAX_ENTRY_BYTES).ok()?;
        let p: PartialEntry = serde_json::from_slice(&bytes).ok()?;
        let c = &self.config;
        let same = p.model == c.model.fingerprint
            && p.view_mode == c.view_mode
            && p.vectors_per_view == c.vectors_per_view
            && p.dtype == c.dtype.name();
        let named = path.file_stem().and_then(|s| s.to_str()) == Some(p.entry.scan.id.as_str());
        if !same || !named {
            return None;
        }
        let check = Manifest::new(c, None, None, vec![p.entry.clone()]);
        check_manifest(&check).ok()?;
        for record in [&p.entry.vectors, &p.entry.distances] {
            let file = self.root.join(&record.file);
            let (len, sum) = sha256_file(&file).ok()?;
            check_record(&file, record, len, &sum).ok()?;
        }
        Some(p.entry)
    }

    /// Scans reused from a killed run so far.
    pub fn resumed(&self) -> usize {
        self.resumed
    }

    /// Writes the manifest (last, fsynced, then the directory), which makes the directory a
    /// bundle; first removes files of scans this run did not write. Returns warnings about
    /// cleaning up `partial/` afterwards, which does not undo the bundle.
    pub fn finish(self) -> Result<Vec<String>, StoreError> {
        let keep: BTreeSet<String> = self
            .done
            .iter()
            .flat_map(|e| [e.vectors.file.clone(), e.distances.file.clone()])
            .collect();
        for dir in [VECTORS, DISTANCES] {
            let d = self.root.join(dir);
            for entry in std::fs::read_dir(&d).map_err(|e| StoreError::io(&d, e))? {
                let entry = entry.map_err(|e| StoreError::io(&d, e))?;
                let rel = format!("{dir}/{}", entry.file_name().to_string_lossy());
                if !keep.contains(&rel) {
                    let p = entry.path();
                    std::fs::remove_file(&p).map_err(|e| StoreError::io(&p, e))?;
                }
            }
        }
        super::failpoint::hit("bundle-before-manifest");
        let manifest = Manifest::new(&self.config, self.location.as_ref(), self.shard, self.done);
        let path = self.root.join(MANIFEST_FILE);
        let bytes = manifest_bytes(&manifest).map_err(|e| bundle_error(&path, e))?;
        fs::write_file_atomically(&path, &bytes).map_err(|e| StoreError::io(&path, e))?;
        fs::sync_dir(&path)?;
        super::failpoint::hit("bundle-manifest-written");
        Ok(remove_journal(&self.root).err().into_iter().collect())
    }
}

/// Removes the resume journal (`partial/`) of a finished bundle, if there is one; the error
/// is a warning for the caller: the bundle is whole either way.
pub fn remove_journal(root: &Path) -> Result<(), String> {
    let partial = root.join(PARTIAL);
    match std::fs::remove_dir_all(&partial) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(format!(
            "{}: not removed ({e}); the bundle is whole, the folder can be deleted",
            partial.display()
        )),
        _ => Ok(()),
    }
}

/// The rows of each view of a layout, consecutive from 0.
fn row_ranges(views: &[LayoutView]) -> Vec<Range<usize>> {
    let mut row = 0;
    views
        .iter()
        .map(|l| {
            row += l.rows;
            row - l.rows..row
        })
        .collect()
}

impl ScanSink for BundleWriter {
    fn stored_hashes(&self, scan: &str) -> Result<HashSet<String>, StoreError> {
        Ok(self
            .partial
            .get(scan)
            .map(|e| {
                e.views
                    .iter()
                    .filter(|l| l.rows > 0)
                    .filter_map(|l| l.content_hash.clone())
                    .collect()
            })
            .unwrap_or_default())
    }

    fn stored_vectors(&mut self, content_hash: &str) -> Result<Option<Vec<u8>>, StoreError> {
        let Some((scan, rows)) = self.by_hash.get(content_hash).cloned() else {
            return Ok(None);
        };
        let root = self.root.clone();
        let file = vectors_rel(&scan);
        // Checked against its sha256 when the entry was loaded.
        let vectors = self
            .open_files
            .entry(file.clone())
            .or_insert_with(|| VectorFile::open(&root.join(&file)).ok().map(Arc::new));
        Ok(vectors
            .as_ref()
            .filter(|f| rows.end <= f.rows())
            .map(|f| f.encoded_rows(rows.start, rows.end).to_vec()))
    }

    fn write_scan(
        &mut self,
        scan: &Scan,
        distances: DistMatrix,
        views: Vec<ViewEntry>,
    ) -> Result<SegmentWrite, StoreError> {
        check_scan_id(&scan.id).map_err(StoreError::Invalid)?;
        let layout: Vec<LayoutView> = segment_layout(scan, &views, self.config.vectors_per_view)?
            .into_iter()
            .map(
                |SegmentView {
                     view,
                     content_hash,
                     row_count,
                 }| LayoutView {
                    view,
                    content_hash,
                    rows: row_count,
                },
            )
            .collect();
        let failures: Vec<FailureRecord> = scan
            .views
            .iter()
            .zip(&views)
            .filter_map(|(v, e)| match &e.vectors {
                ViewVectors::Failed { path, reason } => Some(FailureRecord {
                    view: v.id.clone(),
                    path: path.as_ref().map(|p| p.display().to_string()),
                    reason: reason.clone(),
                }),
                _ => None,
            })
            .collect();
        let record = ScanRecord::of(scan);
        let hash = content_hash(scan);
        // A NaN or infinite coordinate would not survive JSON: refuse it now, not at merge.
        let round_trip = serde_json::to_value(&record)
            .ok()
            .and_then(|v| serde_json::from_value::<ScanRecord>(v).ok());
        if round_trip.as_ref() != Some(&record) {
            return Err(StoreError::Invalid(format!(
                "scan {}: its metadata has a value a bundle manifest cannot carry (a NaN or infinite coordinate)",
                scan.id
            )));
        }
        let dist = distances_bytes(&distances);
        let dist_sum = hex::encode(Sha256::digest(&dist));
        // Failed views are retried every run, as in an index, so such a layout is not reused.
        if let Some(old) = self.partial.get(&scan.id)
            && old.content_hash == hash
            && old.views == layout
            && old.failures.is_empty()
            && failures.is_empty()
            && old.distances.sha256 == dist_sum
        {
            self.done.push(old.clone());
            self.resumed += 1;
            return Ok(SegmentWrite::Reused);
        }
        // Rows of the old segment are about to be replaced.
        self.by_hash.retain(|_, (s, _)| *s != scan.id);
        let vec_rel = vectors_rel(&scan.id);
        let vec_path = self.root.join(&vec_rel);
        let header = write_segment(&vec_path, &self.config, self.fingerprint, scan, &views)?;
        let (vec_len, vec_sum) = sha256_file(&vec_path)?;
        let dist_rel = distances_rel(&scan.id);
        let dist_path = self.root.join(&dist_rel);
        fs::write_file_atomically(&dist_path, &dist).map_err(|e| StoreError::io(&dist_path, e))?;
        fs::sync_dir(&dist_path)?;
        let entry = ScanEntry {
            scan: record,
            content_hash: hash,
            views: layout,
            failures,
            vectors: FileRecord {
                file: vec_rel,
                bytes: vec_len,
                sha256: vec_sum,
            },
            rows: header.rows,
            crc32: header.checksum,
            distances: FileRecord {
                file: dist_rel,
                bytes: dist.len() as u64,
                sha256: dist_sum,
            },
        };
        let c = &self.config;
        let partial = PartialEntry {
            model: c.model.fingerprint.clone(),
            view_mode: c.view_mode.clone(),
            vectors_per_view: c.vectors_per_view,
            dtype: c.dtype.name().into(),
            entry: entry.clone(),
        };
        let path = self.root.join(PARTIAL).join(format!("{}.json", scan.id));
        let bytes = serde_json::to_vec(&partial).map_err(|e| StoreError::Invalid(e.to_string()))?;
        fs::write_file_atomically(&path, &bytes).map_err(|e| StoreError::io(&path, e))?;
        fs::sync_dir(&path)?;
        super::failpoint::hit("bundle-scan-written");
        self.partial.remove(&scan.id);
        self.done.push(entry);
        Ok(SegmentWrite::Written)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::synthetic::chain_scan;

    fn config() -> IndexConfig {
        IndexConfig {
            model: ModelInfo {
                name: "m".into(),
                fingerprint: hex::encode([7u8; 32]),
                dim: 2,
                logit_scale: 100.0,
            },
            view_mode: "pano".into(),
            vectors_per_view: 1,
            dtype: Dtype::F32,
        }
    }

    /// View `i`'s vector: of norm 1, as an encoder's.
    fn unit(i: usize) -> [f32; 2] {
        let angle = i as f32 * 0.5;
        [angle.cos(), angle.sin()]
    }

    fn entries(scan: &Scan) -> Vec<ViewEntry> {
        (0..scan.views.len())
            .map(|i| ViewEntry {
                content_hash: Some(format!("h{i}")),
                vectors: ViewVectors::Encoded(unit(i).to_vec()),
            })
            .collect()
    }

    fn write_bundle(root: &Path, scans: &[Scan]) {
        let mut w =
            BundleWriter::begin(root, config(), Some(Shard { index: 0, count: 1 }), None).unwrap();
        for s in scans {
            let d = DistMatrix::shortest_paths(s.views.len(), &s.edges);
            w.write_scan(s, d, entries(s)).unwrap();
        }
        assert!(w.finish().unwrap().is_empty());
    }

    /// A chain of three views that see each other, with one sized object in no room.
    fn seeing_scan() -> Scan {
        let mut a = chain_scan("A", 3, 1.5, |i| format!("a{i}"));
        a.sight = vec![(0, 1), (0, 2)];
        a.objects = vec![ScanObject {
            region: None,
            name: Some("piano".into()),
            mpcat40: Some("furniture".into()),
            position: [1.0, 0.5, 0.6],
            half_extents: Some([0.8, 0.3, 0.5]),
            axes: None,
        }];
        a
    }

    #[test]
    fn a_scan_record_refuses_lines_of_sight_and_sizes_that_cannot_be() {
        let good = ScanRecord::of(&seeing_scan());
        assert_eq!(good.to_scan().unwrap(), seeing_scan());
        for (pair, says) in [((1, 1), "line of sight 1-1"), ((2, 3), "line of sight 2-3")] {
            let mut bad = good.clone();
            bad.sight.push(pair);
            let e = bad.to_scan().unwrap_err();
            assert!(e.contains(says) && e.contains("3 views"), "{e}");
        }
        for sight in [vec![(0, 2), (0, 1)], vec![(0, 1), (0, 1)]] {
            let mut bad = good.clone();
            bad.sight = sight;
            let e = bad.to_scan().unwrap_err();
            assert!(e.contains("not in order, each once"), "{e}");
        }
        for length in [-1.0, f64::NAN, f64::INFINITY] {
            let mut bad = good.clone();
            bad.edges[0].2 = length;
            let e = bad.to_scan().unwrap_err();
            assert!(e.contains("not a distance"), "{e}");
        }
        for radii in [[0.5, -0.1, 0.5], [f64::NAN, 0.1, 0.1]] {
            let mut bad = good.clone();
            bad.objects[0].half_extents = Some(radii);
            let e = bad.to_scan().unwrap_err();
            assert!(e.contains("box radii"), "{e}");
        }
        for axes in [
            [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
            [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            [[f64::NAN, 0.0, 0.0], [0.0, 1.0, 0.0]],
            [
                [1.0, 0.0, 0.0],
                [
                    std::f64::consts::FRAC_1_SQRT_2,
                    std::f64::consts::FRAC_1_SQRT_2,
                    0.0,
                ],
            ],
        ] {
            let mut bad = good.clone();
            bad.objects[0].axes = Some(axes);
            let e = bad.to_scan().unwrap_err();
            assert!(e.contains("box axes"), "{e}");
        }
        let mut turned = good.clone();
        turned.objects[0].axes = Some([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]);
        assert_eq!(
            turned.to_scan().unwrap().objects[0].axes,
            turned.objects[0].axes
        );
        // A record from before lines of sight and sizes (neither field) reads as none.
        let mut old = serde_json::to_value(&good).unwrap();
        old.as_object_mut().unwrap().remove("sight");
        old["objects"][0]
            .as_object_mut()
            .unwrap()
            .remove("half_extents");
        let old: ScanRecord = serde_json::from_value(old).unwrap();
        let scan = old.to_scan().unwrap();
        assert!(scan.sight.is_empty() && scan.objects[0].half_extents.is_none());
    }

    #[test]
    fn rows_that_are_not_unit_vectors_distances_its_edges_do_not_give_and_a_bad_scale_are_refused()
    {
        let a = seeing_scan();
        let d = DistMatrix::shortest_paths(a.views.len(), &a.edges);
        let load = |entries: Vec<ViewEntry>, distances: DistMatrix, config: IndexConfig| {
            let dir = tempfile::tempdir().unwrap();
            let mut w = BundleWriter::begin(dir.path(), config, None, None).unwrap();
            w.write_scan(&a, distances, entries).unwrap();
            w.finish().unwrap();
            Bundle::open(dir.path()).and_then(|b| b.load_scan(0).map(|_| ()))
        };
        load(entries(&a), d.clone(), config()).unwrap();
        for bad in [[1.0, 1.0], [f32::NAN, 0.0], [0.0, 0.0]] {
            let mut rows = entries(&a);
            rows[1].vectors = ViewVectors::Encoded(bad.to_vec());
            let e = load(rows, d.clone(), config()).unwrap_err().to_string();
            assert!(
                e.contains("row 1 of the segment is not a unit vector"),
                "{e}"
            );
        }
        let mut stretched = a.edges.clone();
        stretched[0].length *= 3.0;
        let other = DistMatrix::shortest_paths(a.views.len(), &stretched);
        let e = load(entries(&a), other, config()).unwrap_err().to_string();
        assert!(e.contains("its edges give"), "{e}");
        // (An infinite one is written as null, which no manifest reads as a number.)
        for (scale, says) in [
            (0.0, "logit_scale 0"),
            (-1.0, "logit_scale -1"),
            (f32::INFINITY, "null"),
        ] {
            let mut c = config();
            c.model.logit_scale = scale;
            let e = load(entries(&a), d.clone(), c).unwrap_err().to_string();
            assert!(e.contains(says), "{scale}: {e}");
        }
    }

    #[test]
    fn a_bundle_reads_back_what_was_written() {
        let dir = tempfile::tempdir().unwrap();
        let a = seeing_scan();
        write_bundle(dir.path(), std::slice::from_ref(&a));
        let b = Bundle::open(dir.path()).unwrap();
        assert_eq!(b.config(), &config());
        b.verify_scan(0).unwrap();
        let loaded = b.load_scan(0).unwrap();
        assert_eq!(loaded.scan, a);
        assert_eq!(loaded.distances.get(0, 2), Some(2.0));
        let row: &[f32] = match &loaded.views[2].vectors {
            ViewVectors::Stored(bytes) => bytemuck::cast_slice(bytes),
            other => panic!("{other:?}"),
        };
        assert_eq!(row, &unit(2));
        assert!(!dir.path().join(PARTIAL).exists());
        let e = BundleWriter::begin(dir.path(), config(), None, None)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("already a finished bundle"), "{e}");
    }

    #[test]
    fn a_manifest_that_lies_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let a = chain_scan("A", 2, 1.0, |i| format!("a{i}"));
        write_bundle(dir.path(), &[a]);
        let path = dir.path().join(MANIFEST_FILE);
        let good = std::fs::read(&path).unwrap();
        let m = parse_manifest(&good).unwrap();
        type Lie = Box<dyn Fn(&mut Manifest)>;
        let cases: Vec<(&str, Lie)> = vec![
            (
                "not named after it",
                Box::new(|m| m.scans[0].vectors.file = "../../x.vec".into()),
            ),
            ("content hash", Box::new(|m| m.scans[0].scan.records += 1)),
            ("rows do not add up", Box::new(|m| m.scans[0].rows = 5)),
            ("failures", Box::new(|m| m.scans[0].views[0].rows = 0)),
            (
                "not a shard",
                Box::new(|m| m.shard = Some(Shard { index: 2, count: 2 })),
            ),
            (
                "not a shard of 1 to 65536",
                Box::new(|m| {
                    m.shard = Some(Shard {
                        index: 0,
                        count: u32::MAX,
                    })
                }),
            ),
            (
                "listed twice",
                Box::new(|m| m.scans.push(m.scans[0].clone())),
            ),
            ("out of range", Box::new(|m| m.vectors_per_view = 65)),
            (
                "over the 8192 a scan may have",
                Box::new(|m| {
                    let view = m.scans[0].scan.views[0].clone();
                    m.scans[0].scan.views = vec![view; MAX_VIEWS_PER_SCAN + 1];
                }),
            ),
            ("a segment of", Box::new(|m| m.scans[0].vectors.bytes += 4)),
        ];
        for (says, lie) in cases {
            let mut bad = m.clone();
            lie(&mut bad);
            // Signed as a writer would: the checks behind the checksum still refuse it.
            let e = parse_manifest(&manifest_bytes(&bad).unwrap()).unwrap_err();
            assert!(e.contains(says), "{says}: {e}");
        }
        let mut text = String::from_utf8(good).unwrap();
        text = text.replacen("\"dim\":2", "\"dim\":3", 1);
        let e = parse_manifest(text.as_bytes()).unwrap_err();
        assert!(e.contains("does not match its checksum"), "{e}");
    }

    #[test]
    fn a_killed_run_is_resumed_from_its_journal() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (
            chain_scan("A", 2, 1.0, |i| format!("a{i}")),
            chain_scan("B", 2, 1.0, |i| format!("b{i}")),
        );
        let mut w = BundleWriter::begin(dir.path(), config(), None, None).unwrap();
        let d = DistMatrix::shortest_paths(2, &a.edges);
        w.write_scan(&a, d.clone(), entries(&a)).unwrap();
        drop(w); // killed before the manifest
        assert!(Bundle::open(dir.path()).is_err());
        let mut w = BundleWriter::begin(dir.path(), config(), None, None).unwrap();
        assert_eq!(
            w.stored_hashes("A").unwrap(),
            ["h0", "h1"].map(String::from).into()
        );
        assert_eq!(
            w.stored_vectors("h1").unwrap().unwrap(),
            bytemuck::cast_slice::<f32, u8>(&unit(1))
        );
        assert_eq!(
            w.write_scan(&a, d.clone(), entries(&a)).unwrap(),
            SegmentWrite::Reused
        );
        w.write_scan(&b, d, entries(&b)).unwrap();
        assert_eq!(w.resumed(), 1);
        w.finish().unwrap();
        let names: Vec<_> = Bundle::open(dir.path())
            .unwrap()
            .manifest()
            .scans
            .iter()
            .map(|e| e.scan.id.clone())
            .collect();
        assert_eq!(names, ["A", "B"]);
    }
}
