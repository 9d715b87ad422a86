//! The indexing pipeline: dataset scans -> panoramas -> CLIP vectors -> a new index generation.
//!
//! Per scan: read the graph and regions, compute all-pairs distances, look up every view's
//! panorama and hash its files. Views whose content hash is already stored (by an earlier
//! run, or by a killed one) are copied, not encoded. The rest go through a bounded pipeline:
//! worker threads read, decode, project and normalise images (`prepare`) while the calling
//! thread runs batched ONNX inference, so both cores stay busy and at most a few batches of
//! pixels are in memory. Batches are fixed slices of the scan's to-do list in catalog order,
//! whatever the timing, so a resumed run produces the same bytes as an uninterrupted one.
//! Each finished scan is written to a durable segment at once; the generation is committed at
//! the end (see [`crate::store::index_dir`]).
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

pub mod prepare;
pub mod view_mode;

pub use view_mode::ViewMode;

use crate::dataset::panorama::{Lookup, Panorama};
use crate::dataset::{Dataset, DatasetError};
use crate::graph::DistMatrix;
use crate::model::{EncoderOptions, ModelDir, ModelError, VisionEncoder};
use crate::store::StoreError;
use crate::store::index_dir::{Failure, IndexConfig, ModelInfo, ViewEntry, ViewVectors, Writer};
use crate::store::vectors::Dtype;
use prepare::{PrepareError, prepare, read_panorama};

/// Settings of one indexing run.
#[derive(Debug, Clone)]
pub struct IndexOptions {
    /// Dataset directory.
    pub data: PathBuf,
    /// Scans to index (ids in the dataset).
    pub scans: Vec<String>,
    /// Index directory.
    pub index: PathBuf,
    /// Model directory.
    pub model: PathBuf,
    /// Views per ONNX batch.
    pub batch: usize,
    /// How panoramas become model inputs.
    pub view_mode: ViewMode,
    /// Storage type of the vectors.
    pub dtype: Dtype,
    /// Fail the run (keeping the previous generation) on any bad panorama.
    pub strict: bool,
    /// ONNX Runtime intra-op threads.
    pub threads: usize,
    /// Image preparation worker threads.
    pub workers: usize,
}

/// Receives progress events (the CLI draws a bar; tests ignore them).
pub trait Progress: Sync {
    /// The run will look at `views` views in total.
    fn start(&self, _views: usize) {}
    /// Starting scan `scan`.
    fn scan(&self, _scan: &str) {}
    /// The model is loaded, and `views` views of the current scan go through it now.
    fn encoding(&self, _views: usize) {}
    /// `n` more views done; `encoded` ones went through the model.
    fn advance(&self, _n: usize, _encoded: bool) {}
}

/// No progress output.
pub struct Quiet;
impl Progress for Quiet {}

/// What a run did.
#[derive(Debug, Clone, Serialize)]
pub struct IndexSummary {
    /// The generation committed.
    pub generation: i64,
    /// Scans indexed in this run.
    pub scans: usize,
    /// Views looked at.
    pub views: usize,
    /// Views encoded by the model.
    pub indexed: usize,
    /// Views whose vectors were already stored (same content, model and view mode).
    pub skipped: usize,
    /// Views without a vector.
    pub failed: usize,
    /// Wall time, seconds.
    pub seconds: f64,
    /// Encoded views per second.
    pub views_per_second: f64,
    /// The views without a vector, with why.
    pub failures: Vec<Failure>,
    /// The HNSW graph built for `locate --approx` after the commit (None: its build failed,
    /// with a warning; `--approx` then searches exactly until the next run). Not in the
    /// JSON summary.
    #[serde(skip)]
    pub hnsw: Option<crate::search::hnsw::BuildReport>,
    /// Problems that did not stop the run (cleaning up old segments, building the HNSW
    /// graph), for the caller to report. Not in the JSON summary.
    #[serde(skip)]
    pub warnings: Vec<String>,
}

/// Why a run failed.
#[derive(Debug, thiserror::Error)]
pub enum IndexError {
    /// Reading the dataset failed.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// Loading or running the model failed.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// Reading or writing the index failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// `--strict` and some panoramas could not be used; nothing was committed.
    #[error("--strict: {} view(s) have no usable panorama (first: {} {} {}: {}); the index keeps its previous generation", failures.len(), failures[0].scan, failures[0].view, failures[0].path.as_deref().unwrap_or("-"), failures[0].reason)]
    Strict {
        /// Every failure of the scan that stopped the run.
        failures: Vec<Failure>,
    },
}

/// Indexes `options.scans` into a new generation of `options.index`.
pub fn run(options: &IndexOptions, progress: &dyn Progress) -> Result<IndexSummary, IndexError> {
    let started = Instant::now();
    let dataset = Dataset::open(&options.data)?;
    let model = ModelDir::open(&options.model)?;
    let config = IndexConfig {
        model: ModelInfo {
            name: model.name(),
            fingerprint: model.fingerprint()?.to_string(),
            dim: model.dim(),
            logit_scale: model.logit_scale(),
        },
        view_mode: options.view_mode.to_string(),
        vectors_per_view: options.view_mode.vectors_per_view(),
        dtype: options.dtype,
    };
    // Read every scan first: a malformed file fails the run before any work is done.
    let scans = options
        .scans
        .iter()
        .map(|id| dataset.load_scan(id))
        .collect::<Result<Vec<_>, _>>()?;
    let mut writer = Writer::begin(&options.index, config)?;
    if let Ok(location) = crate::model::ModelLocation::of(&options.model) {
        writer.set_model_location(location);
    }
    let mut encoder: Option<VisionEncoder> = None;
    progress.start(scans.iter().map(|s| s.views.len()).sum());
    let mut summary = IndexSummary {
        generation: writer.generation(),
        scans: scans.len(),
        views: 0,
        indexed: 0,
        skipped: 0,
        failed: 0,
        seconds: 0.0,
        views_per_second: 0.0,
        failures: Vec::new(),
        hnsw: None,
        warnings: Vec::new(),
    };
    for scan in &scans {
        progress.scan(&scan.id);
        let distances = DistMatrix::shortest_paths(scan.views.len(), &scan.edges);
        let lookups = dataset.panoramas(scan)?;
        let hashed: Vec<Result<(&Panorama, String), PrepareError>> =
            lookups.par_iter().map(lookup_hash).collect();
        let mut entries: Vec<Option<ViewEntry>> = vec![None; scan.views.len()];
        let mut todo: Vec<(usize, Panorama, String)> = Vec::new();
        for (i, hashed) in hashed.into_iter().enumerate() {
            match hashed {
                Err(e) => entries[i] = Some(failed(None, e)),
                Ok((pano, hash)) => match writer.stored_vectors(&hash)? {
                    Some(bytes) => {
                        entries[i] = Some(ViewEntry {
                            content_hash: Some(hash),
                            vectors: ViewVectors::Stored(bytes),
                        });
                    }
                    None => todo.push((i, pano.clone(), hash)),
                },
            }
        }
        let reused = entries.iter().filter(|e| e.is_some()).count();
        progress.advance(reused, false);
        if !todo.is_empty() {
            if encoder.is_none() {
                let opts = EncoderOptions {
                    intra_threads: options.threads.max(1),
                    max_batch: (options.batch * options.view_mode.vectors_per_view()).max(1),
                };
                encoder = Some(model.vision_encoder(&opts)?);
            }
            progress.encoding(todo.len());
            let encoded = encode_todo(
                encoder.as_ref().expect("loaded above"),
                &todo,
                options,
                progress,
            )?;
            for ((i, _, hash), result) in todo.iter().zip(encoded) {
                entries[*i] = Some(match result {
                    Ok(vectors) => ViewEntry {
                        content_hash: Some(hash.clone()),
                        vectors: ViewVectors::Encoded(vectors),
                    },
                    Err(e) => failed(Some(hash.clone()), e),
                });
            }
        }
        // Every view was decided above: failed, stored or encoded.
        let entries: Vec<ViewEntry> = entries.into_iter().flatten().collect();
        let scan_failures: Vec<Failure> = scan
            .views
            .iter()
            .zip(&entries)
            .filter_map(|(v, e)| match &e.vectors {
                ViewVectors::Failed { path, reason } => Some(Failure {
                    scan: scan.id.clone(),
                    view: v.id.clone(),
                    path: path.as_ref().map(|p| p.display().to_string()),
                    reason: reason.clone(),
                }),
                _ => None,
            })
            .collect();
        if options.strict && !scan_failures.is_empty() {
            writer.abort()?;
            return Err(IndexError::Strict {
                failures: scan_failures,
            });
        }
        summary.views += entries.len();
        summary.failed += scan_failures.len();
        summary.indexed += entries
            .iter()
            .filter(|e| matches!(e.vectors, ViewVectors::Encoded(_)))
            .count();
        summary.failures.extend(scan_failures);
        writer.write_scan(scan, distances, entries)?;
    }
    summary.skipped = summary.views - summary.indexed - summary.failed;
    summary.seconds = started.elapsed().as_secs_f64();
    summary.views_per_second = summary.indexed as f64 / summary.seconds.max(1e-9);
    crate::store::failpoint::hit("before-commit");
    let commit = writer.commit(&serde_json::to_value(&summary).unwrap_or_default())?;
    summary.generation = commit.generation;
    summary.warnings.extend(commit.warnings);
    // Derived data, after the commit and outside it: a failure or a crash here leaves the
    // committed generation intact (see `crate::search::hnsw`).
    let params = crate::search::hnsw::HnswParams::default();
    match crate::search::hnsw::build_for_live(&options.index, &params) {
        Ok(report) => {
            summary.warnings.extend(report.warnings.iter().cloned());
            summary.hnsw = Some(report);
        }
        Err(e) => summary.warnings.push(format!(
            "the HNSW graph for `locate --approx` was not built ({e}); --approx searches exactly until the next `vlloc index`"
        )),
    }
    Ok(summary)
}

fn lookup_hash(lookup: &Lookup) -> Result<(&Panorama, String), PrepareError> {
    match lookup {
        Lookup::Found(pano) => read_panorama(pano).map(|r| (pano, r.hash)),
        Lookup::Missing => Err(PrepareError {
            path: None,
            reason: "no panorama found (equirect or skybox)".into(),
        }),
        Lookup::Incomplete(missing) => Err(PrepareError {
            path: missing.first().cloned(),
            reason: format!("skybox incomplete: {} of 6 faces missing", missing.len()),
        }),
    }
}

fn failed(hash: Option<String>, e: PrepareError) -> ViewEntry {
    ViewEntry {
        content_hash: hash,
        vectors: ViewVectors::Failed {
            path: e.path,
            reason: e.reason,
        },
    }
}

type Prepared = Result<Vec<f32>, PrepareError>;

/// Encodes the to-do views of one scan; result i belongs to `todo[i]`.
fn encode_todo(
    encoder: &VisionEncoder,
    todo: &[(usize, Panorama, String)],
    options: &IndexOptions,
    progress: &dyn Progress,
) -> Result<Vec<Prepared>, IndexError> {
    let k = options.view_mode.vectors_per_view();
    let pre = encoder.preprocessor();
    let per = pre.output_len();
    let batch = options.batch.max(1);
    let next = AtomicUsize::new(0);
    let (tx, rx) = mpsc::sync_channel::<(usize, Prepared)>(2 * batch);
    std::thread::scope(|s| {
        for _ in 0..options.workers.max(1) {
            let tx = tx.clone();
            let next = &next;
            s.spawn(move || {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some((_, pano, _)) = todo.get(i) else {
                        break;
                    };
                    let result = read_panorama(pano).and_then(|read| {
                        let mut out = vec![0f32; k * per];
                        prepare(pano, &read, options.view_mode, pre, &mut out).map(|()| out)
                    });
                    if tx.send((i, result)).is_err() {
                        break;
                    }
                }
            });
        }
        drop(tx);
        let mut waiting: BTreeMap<usize, Prepared> = BTreeMap::new();
        let mut results: Vec<Prepared> = Vec::with_capacity(todo.len());
        for start in (0..todo.len()).step_by(batch) {
            let end = (start + batch).min(todo.len());
            while (start..end).any(|i| !waiting.contains_key(&i)) {
                match rx.recv() {
                    Ok((i, r)) => {
                        waiting.insert(i, r);
                    }
                    Err(_) => break,
                }
            }
            let items: Vec<Prepared> = (start..end)
                .map(|i| {
                    waiting.remove(&i).unwrap_or_else(|| {
                        Err(PrepareError {
                            path: None,
                            reason: "worker stopped".into(),
                        })
                    })
                })
                .collect();
            // One copy into a buffer of the right size (a flattening iterator grows it by
            // doubling: about 20 reallocations for a batch of 8 images).
            let mut pixels: Vec<f32> = Vec::with_capacity(items.len() * k * per);
            for prepared in items.iter().flatten() {
                pixels.extend_from_slice(prepared);
            }
            let n = pixels.len() / per;
            let embeddings = if n > 0 {
                Some(encoder.encode_pixels(&pixels, n)?)
            } else {
                None
            };
            let mut row = 0;
            for item in items {
                results.push(item.map(|_| {
                    let e = embeddings.as_ref().expect("some images encoded");
                    let v: Vec<f32> = (row..row + k).flat_map(|r| e.row(r).to_vec()).collect();
                    row += k;
                    v
                }));
            }
            progress.advance(end - start, true);
            crate::store::failpoint::hit("batch-encoded");
        }
        Ok(results)
    })
}
