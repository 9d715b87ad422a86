//! `vlloc verify`'s checks of `DIR/hnsw/`: the live generation's graph loads (its dump
//! files match the sizes and CRC-32s of its manifest), was built from exactly the live
//! generation's segments, and links only points it has; other entries are leftovers.
//!
//! The graph is derived data ([`super`]: the catalog never mentions it), so a missing graph
//! is a warning (`--approx` then searches exactly, and the next `vlloc index` builds it), while
//! a damaged or mismatched one is a problem. Read-only, like the rest of `vlloc verify`.
use std::path::Path;

use super::files::{HNSW_DIR, MANIFEST_FILE, generation_dir};
use super::{HnswError, HnswIndex};
use crate::store::verify::{Check, Findings, LiveGeneration, entries, is_temp_name, reason_of};

/// Checks the graphs of the index directory `root` against `live` (the live generation as the
/// catalog records it; `None` when the catalog could not tell, and then only the graphs'
/// own files are checked). Returns how many graphs were loaded.
pub fn verify_graphs(root: &Path, live: Option<&LiveGeneration>, findings: &mut Findings) -> usize {
    let hdir = root.join(HNSW_DIR);
    let live_dir = live.map(|l| generation_dir(root, l.generation));
    let mut loaded = 0;
    for (path, name) in entries(&hdir) {
        if Some(&path) == live_dir.as_ref() {
            continue;
        }
        let generation = name.strip_prefix('g').and_then(|n| n.parse::<i64>().ok());
        let what = match (generation, live) {
            _ if is_temp_name(&name) => "an unfinished graph of a `vlloc index` that was killed (or is running now); the next run removes it".to_string(),
            (Some(g), Some(l)) => format!(
                "the graph of generation {g}, not of the live generation {}: unused, and the next `vlloc index` removes it",
                l.generation
            ),
            (Some(_), None) => {
                // Without the catalog it is not known which graph is live: check each.
                loaded += check_graph(&path, None, findings);
                continue;
            }
            (None, _) => "not part of an index: the next `vlloc index` removes it".to_string(),
        };
        findings.warning(Check::StrayFile, &path, what);
    }
    if let (Some(dir), Some(live)) = (live_dir, live) {
        if dir.is_dir() {
            loaded += check_graph(&dir, Some(live), findings);
        } else {
            findings.warning(
                Check::HnswMissing,
                &dir,
                format!(
                    "no HNSW graph for generation {} (a `vlloc index` killed before writing it?): `locate --approx` searches exactly until the next `vlloc index` builds it",
                    live.generation
                ),
            );
        }
    }
    loaded
}

/// One graph directory: it loads, matches `live` (when given) and links only its own points.
/// Returns 1 when it loaded, else 0.
fn check_graph(dir: &Path, live: Option<&LiveGeneration>, findings: &mut Findings) -> usize {
    if !dir.join(MANIFEST_FILE).is_file() {
        findings.problem(
            Check::HnswCorrupt,
            &dir.join(MANIFEST_FILE),
            "missing: a graph directory is renamed into place complete, with its manifest",
        );
        return 0;
    }
    let index = match HnswIndex::load(dir) {
        Ok(index) => index,
        Err(e) => {
            let file = match &e {
                HnswError::Corrupt { path, .. } | HnswError::Io { path, .. } => path.clone(),
                _ => dir.to_path_buf(),
            };
            let reason = reason_of(&e, &file);
            findings.problem(Check::HnswCorrupt, &file, reason);
            return 0;
        }
    };
    let manifest_path = dir.join(MANIFEST_FILE);
    if let Some(live) = live {
        let m = &index.manifest;
        let mut differ = Vec::new();
        if m.generation != live.generation {
            differ.push(format!("it names generation {}", m.generation));
        }
        if m.model != live.model || m.dim != live.dim {
            differ.push(format!(
                "built with model {} (dim {}), the index's is {} (dim {})",
                m.model, m.dim, live.model, live.dim
            ));
        }
        if m.scans.len() != live.scans.len() {
            differ.push(format!(
                "{} scans in the graph, {} in the generation",
                m.scans.len(),
                live.scans.len()
            ));
        } else if let Some((a, b)) = m.scans.iter().zip(&live.scans).find(|(a, b)| {
            (&a.scan, &a.segment, a.checksum, &a.views)
                != (&b.scan, &b.segment_file, b.checksum, &b.rows_per_view)
        }) {
            differ.push(format!(
                "scan {} was built from {} ({:08x}), the generation has {} ({:08x}) for scan {}",
                a.scan, a.segment, a.checksum, b.segment_file, b.checksum, b.scan
            ));
        }
        if !differ.is_empty() {
            findings.problem(
                Check::HnswStale,
                &manifest_path,
                format!(
                    "the graph does not match generation {}: {}",
                    live.generation,
                    differ.join("; ")
                ),
            );
        }
    }
    if let Some(bad) = bad_link(&index) {
        findings.problem(Check::HnswCorrupt, &dir.join("graph.hnsw.graph"), bad);
    }
    1
}

/// The first point or link of the graph outside its rows, or a point of another dimension.
/// One pass over every point's neighbour lists: O(rows x links), cheap beside loading.
fn bad_link(index: &HnswIndex) -> Option<String> {
    let rows = index.manifest.rows;
    let dim = index.manifest.dim;
    // A graph of no points (an index none of whose views has a vector) has no entry point,
    // and hnsw_rs's point iterator unwraps one.
    if rows == 0 || index.hnsw.get_nb_point() == 0 {
        return None;
    }
    for point in index.hnsw.get_point_indexation() {
        let id = point.get_origin_id();
        if id >= rows {
            return Some(format!("point {id} is past the graph's {rows} rows"));
        }
        if point.get_v().len() != dim {
            return Some(format!(
                "point {id} has {} values, the graph's dim is {dim}",
                point.get_v().len()
            ));
        }
        for layer in point.get_neighborhood_id() {
            if let Some(n) = layer.iter().find(|n| n.d_id >= rows) {
                return Some(format!(
                    "point {id} links to point {}, past the graph's {rows} rows",
                    n.d_id
                ));
            }
        }
    }
    None
}
