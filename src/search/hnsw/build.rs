//! Building a graph, and its lifetime in `DIR/hnsw/`: [`build_for_live`] builds (or carries
//! over) the live generation's graph under the index's writer lock and removes the others.
use std::fs::File;
use std::path::{Path, PathBuf};
use std::time::Instant;

use hnsw_rs::prelude::Hnsw;
use serde::Serialize;

use super::files::{
    FORMAT_VERSION, HNSW_DIR, MANIFEST_FILE, Manifest, ManifestScan, checksum, generation_dir,
    read_manifest, write_manifest,
};
use super::{CosineDistance, HnswError, HnswIndex, HnswParams, io_err};
use crate::store::fs;
use crate::store::index_dir::{IndexReader, ScanSlice, Snapshot};

/// Layers of the graph. `hnsw_rs` only dumps graphs created with its maximum (16). A node
/// reaches layer l with probability M^−l, so the top layers stay empty in practice.
const MAX_LAYER: usize = 16;

/// Points inserted one at a time before the rest go in parallel (see [`HnswIndex::build`]).
const SEQUENTIAL_SEED: usize = 256;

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
        // The first points go in one at a time: inserted all at once into an empty graph,
        // a few of them can end up linked from nowhere (seen on a 4-point graph, about one
        // build in 40), and a search never reaches them. Later ones find a graph to join.
        let seeded = points.len().min(SEQUENTIAL_SEED);
        for &point in &points[..seeded] {
            hnsw.insert_slice(point);
        }
        if seeded < points.len() {
            hnsw.parallel_insert_slice(&points[seeded..].to_vec());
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
}

/// Each scan of `snapshot` as the manifest records it (segment, checksum, rows per view);
/// an error when a scan's rows are not in view order.
pub(super) fn scan_layout(snapshot: &Snapshot) -> Result<Vec<ManifestScan>, HnswError> {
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

/// Per row, its (scan, view) in `scans`; and the most rows any view has (at least 1).
pub(super) fn owners_of(scans: &[ManifestScan]) -> (Vec<(u32, u32)>, usize) {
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

/// An empty graph with `params`' links and candidate list, sized for `rows` points.
pub(super) fn new_graph(params: &HnswParams, rows: usize) -> Hnsw<'static, f32, CosineDistance> {
    Hnsw::new(
        params.max_nb_connection,
        rows.max(1),
        MAX_LAYER,
        params.ef_construction,
        CosineDistance,
    )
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

/// Builds (or carries over) the graph of the index's live generation and makes it the only
/// one in `DIR/hnsw/`. Called by `vlloc index` after each commit; safe to call any time.
pub fn build_for_live(root: &Path, params: &HnswParams) -> Result<BuildReport, HnswError> {
    params.validate()?;
    // The index's writer lock: only one process writes `hnsw/` at a time.
    let _lock = fs::lock_writer(root)?;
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
        let tmp = fs::temp_name(&target);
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
        fs::rename_durably(&tmp, &target)?;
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
    fs::sync_dir(&dst.join(MANIFEST_FILE))
        .map_err(HnswError::from)
        .map(|_| ())
}
