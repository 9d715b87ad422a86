//! `vlloc merge --index DIR BUNDLE...`: commits any number of bundles (see
//! [`crate::store::bundle`]) as one new generation of an index.
//!
//! Everything that can be refused is refused before the index is touched: every manifest is
//! read and checked, the bundles must agree on the model, view mode and dtype, a scan in two
//! bundles must have the same content in both (then it is taken once, from the first bundle
//! given), and every file of every bundle is checked against its manifest's sha256.
//! Only then does the merge start a generation, through the same [`Writer`] as `vlloc index`:
//! a scan whose layout the live generation already holds keeps its segment, the others get
//! a new one (the same bytes `vlloc index` would write), scans of the live generation in no
//! bundle are carried over, a scan in a bundle replaces the live one as a rerun of `vlloc
//! index` would, and one transaction commits it all, so readers see the old generation or the
//! new one, and a killed merge leaves the old one.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;

use super::{IndexError, build_hnsw};
use crate::model::ModelDir;
use crate::store::bundle::Bundle;
use crate::store::index_dir::{Failure, SegmentWrite, ViewVectors, Writer};

/// The most bundles one merge takes (as many as there may be shards).
pub const MAX_BUNDLES: usize = 65_536;

/// What a merge did.
#[derive(Debug, Clone, Serialize)]
pub struct MergeSummary {
    /// The generation committed.
    pub generation: i64,
    /// Bundles merged.
    pub bundles: usize,
    /// Scans taken from the bundles.
    pub scans: usize,
    /// Scans also in an earlier bundle with the same content, taken once.
    pub deduplicated: usize,
    /// Scans given a new segment.
    pub written: usize,
    /// Scans whose segment in the live generation was kept, its contents unchanged.
    pub reused: usize,
    /// Views of the scans taken.
    pub views: usize,
    /// Views without a vector.
    pub failed: usize,
    /// Question phrases encoded and stored (with a model; see [`merge`]).
    pub phrases: usize,
    /// Wall time until the generation was committed, seconds.
    pub seconds: f64,
    /// Wall time of the HNSW graph's build after the commit (the same build `vlloc index`
    /// runs after its own), seconds.
    pub hnsw_seconds: f64,
    /// The views without a vector, with why.
    pub failures: Vec<Failure>,
    /// The HNSW graph built after the commit (see [`super::IndexSummary::hnsw`]). Not in
    /// the JSON summary.
    #[serde(skip)]
    pub hnsw: Option<crate::search::hnsw::BuildReport>,
    /// Problems that did not stop the merge. Not in the JSON summary.
    #[serde(skip)]
    pub warnings: Vec<String>,
}

/// Merges `bundles` into a new generation of the index at `index` (created if new). With
/// `model` (the bundles' model, checked by fingerprint) the merged buildings' question
/// phrases are encoded with it, on `threads` threads, and stored as `vlloc index` stores
/// them; without, suggestions encode them when first asked.
pub fn merge(
    index: &Path,
    bundles: &[PathBuf],
    model: Option<&Path>,
    threads: usize,
) -> Result<MergeSummary, IndexError> {
    let started = Instant::now();
    if bundles.is_empty() || bundles.len() > MAX_BUNDLES {
        return Err(IndexError::Options(format!(
            "{} bundles given: a merge takes 1 to {MAX_BUNDLES}",
            bundles.len()
        )));
    }
    let opened = bundles
        .iter()
        .map(|b| Bundle::open(b))
        .collect::<Result<Vec<_>, _>>()?;
    check_same_config(&opened)?;
    let model = model.map(|dir| phrase_model(dir, &opened[0])).transpose()?;
    let (chosen, deduplicated) = choose_scans(&opened)?;
    // Every file of every bundle, taken or deduplicated: a damaged bundle is refused whole.
    for bundle in &opened {
        for i in 0..bundle.manifest().scans.len() {
            bundle.verify_scan(i)?;
        }
    }
    crate::store::failpoint::hit("merge-verified");
    let mut writer = Writer::begin(index, opened[0].config().clone())?;
    if let Some(location) = opened.iter().find_map(|b| b.manifest().model_location()) {
        writer.set_model_location(location);
    }
    let mut summary = MergeSummary {
        generation: writer.generation(),
        bundles: opened.len(),
        scans: chosen.len(),
        deduplicated,
        written: 0,
        reused: 0,
        views: 0,
        failed: 0,
        phrases: 0,
        seconds: 0.0,
        hnsw_seconds: 0.0,
        failures: Vec::new(),
        hnsw: None,
        warnings: shard_warnings(&opened),
    };
    let mut asked = model
        .as_ref()
        .map(|m| super::phrases::Phrases::new(m, &opened[0].config().model.fingerprint));
    // Scan order by id, as `vlloc index --all` takes them, so the catalog's rows come out the same.
    for &(b, i) in chosen.values() {
        let written = opened[b].load_scan(i).and_then(|loaded| {
            for (view, entry) in loaded.scan.views.iter().zip(&loaded.views) {
                if let ViewVectors::Failed { path, reason } = &entry.vectors {
                    summary.failures.push(Failure {
                        scan: loaded.scan.id.clone(),
                        view: view.id.clone(),
                        path: path.as_ref().map(|p| p.display().to_string()),
                        reason: reason.clone(),
                    });
                }
            }
            summary.views += loaded.views.len();
            if let Some(asked) = &mut asked {
                asked.add(&loaded.scan);
            }
            writer.write_scan(&loaded.scan, loaded.distances, loaded.views)
        });
        match written {
            Ok(SegmentWrite::Written) => summary.written += 1,
            Ok(SegmentWrite::Reused) => summary.reused += 1,
            Err(e) => {
                writer.abort()?;
                return Err(e.into());
            }
        }
    }
    summary.failed = summary.failures.len();
    if let (Some(model), Some(asked)) = (&model, &asked) {
        let added =
            super::phrases::add_missing(&mut writer, model, asked, threads, &mut summary.warnings);
        match added {
            Ok(n) => summary.phrases = n,
            Err(e) => {
                writer.abort()?;
                return Err(e);
            }
        }
    }
    summary.seconds = started.elapsed().as_secs_f64();
    crate::store::failpoint::hit("merge-before-commit");
    let record = serde_json::json!({ "merge": &summary, "from": bundles });
    let commit = writer.commit(&record)?;
    summary.generation = commit.generation;
    summary.warnings.extend(commit.warnings);
    summary.seconds = started.elapsed().as_secs_f64();
    summary.hnsw = build_hnsw(index, &mut summary.warnings);
    summary.hnsw_seconds = started.elapsed().as_secs_f64() - summary.seconds;
    Ok(summary)
}

/// Refuses bundles that disagree on the model, the view mode or the dtype, naming both.
/// The model at `dir`, if it is the one `bundle` was encoded with.
fn phrase_model(dir: &Path, bundle: &Bundle) -> Result<ModelDir, IndexError> {
    let model = ModelDir::open(dir)?;
    let theirs = &bundle.config().model.fingerprint;
    if model.fingerprint()? != theirs.as_str() {
        return Err(IndexError::Merge(format!(
            "--model {}: model {} is not the one the bundles were encoded with ({}, \
             fingerprint {theirs}); give that model, or no --model",
            dir.display(),
            model.fingerprint()?,
            bundle.config().model.name,
        )));
    }
    Ok(model)
}

fn check_same_config(bundles: &[Bundle]) -> Result<(), IndexError> {
    let first = &bundles[0];
    let a = first.config();
    for other in &bundles[1..] {
        let b = other.config();
        let differ = |what: &str, x: String, y: String| {
            IndexError::Merge(format!(
                "bundles of different {what}s cannot be merged: {} holds {what} {x}, {} holds {what} {y}; nothing was committed",
                first.root().display(),
                other.root().display()
            ))
        };
        if a.model.fingerprint != b.model.fingerprint {
            return Err(differ(
                "model",
                format!("{} (fingerprint {})", a.model.name, a.model.fingerprint),
                format!("{} (fingerprint {})", b.model.name, b.model.fingerprint),
            ));
        }
        if a.view_mode != b.view_mode || a.vectors_per_view != b.vectors_per_view {
            return Err(differ(
                "view mode",
                a.view_mode.clone(),
                b.view_mode.clone(),
            ));
        }
        if a.dtype != b.dtype {
            return Err(differ("dtype", a.dtype.to_string(), b.dtype.to_string()));
        }
    }
    Ok(())
}

/// Which bundle each scan is taken from, by scan id: `(bundle, entry)`. A scan in several
/// bundles must have the same metadata and view contents in each (then the first is taken
/// and the others counted as deduplicated); otherwise the merge is refused.
type Chosen = BTreeMap<String, (usize, usize)>;

fn choose_scans(bundles: &[Bundle]) -> Result<(Chosen, usize), IndexError> {
    let mut chosen: Chosen = BTreeMap::new();
    let mut deduplicated = 0;
    for (b, bundle) in bundles.iter().enumerate() {
        for (i, entry) in bundle.manifest().scans.iter().enumerate() {
            let id = &entry.scan.id;
            let Some(&(fb, fi)) = chosen.get(id) else {
                chosen.insert(id.clone(), (b, i));
                continue;
            };
            let first = &bundles[fb].manifest().scans[fi];
            let difference = if first.content_hash != entry.content_hash {
                Some("its metadata differs".to_string())
            } else {
                first
                    .views
                    .iter()
                    .zip(&entry.views)
                    .find(|(x, y)| x != y)
                    .map(|(x, _)| format!("the images of view {} differ", x.view))
            };
            if let Some(difference) = difference {
                return Err(IndexError::Merge(format!(
                    "scan {id} is in {} and in {} with different content ({difference}); a scan may come from one bundle only unless both hold the same content; nothing was committed",
                    bundles[fb].root().display(),
                    bundle.root().display()
                )));
            }
            deduplicated += 1;
        }
    }
    Ok((chosen, deduplicated))
}

/// When every bundle is a shard of the same count, the shards missing from the merge (a
/// forgotten or failed shard is easy to miss otherwise).
fn shard_warnings(bundles: &[Bundle]) -> Vec<String> {
    let shards: Vec<_> = bundles.iter().filter_map(|b| b.manifest().shard).collect();
    let Some(count) = shards.first().map(|s| s.count) else {
        return Vec::new();
    };
    if shards.len() != bundles.len() || shards.iter().any(|s| s.count != count) {
        return Vec::new();
    }
    let missing: Vec<String> = (0..count)
        .filter(|i| !shards.iter().any(|s| s.index == *i))
        .map(|i| i.to_string())
        .collect();
    if missing.is_empty() {
        return Vec::new();
    }
    let shown = if missing.len() > 10 {
        format!(
            "{} and {} more",
            missing[..10].join(", "),
            missing.len() - 10
        )
    } else {
        missing.join(", ")
    };
    vec![format!(
        "the bundles are {} of {count} shards: shard(s) {shown} of {count} are not in this merge",
        count as usize - missing.len()
    )]
}
