//! The indexing pipeline: dataset scans -> panoramas -> CLIP vectors -> a new index generation.
//!
//! Per scan: read the graph and regions, compute all-pairs distances and look up every view's
//! panorama. Worker threads then read each panorama's files once, hash them, and decode,
//! project and normalise the image (`prepare`) unless vectors for that content hash are
//! already stored (by an earlier run, or by a killed one): those are copied, not encoded.
//! The calling thread takes the workers' results in catalog order and runs batched ONNX
//! inference meanwhile, so both cores stay busy and at most a few batches of pixels are in
//! memory. Batches are fixed slices of the scan's views left to encode, in catalog order,
//! whatever the timing, so a resumed run produces the same bytes as an uninterrupted one.
//! Each finished scan is written to a durable segment at once; the generation is committed at
//! the end (see [`crate::store::index_dir`]). The same pipeline writes a shard's bundle
//! instead ([`shard`]), which [`merge`] commits later.
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::Instant;

use serde::Serialize;

pub mod merge;
mod phrases;
pub mod prepare;
pub mod shard;
pub mod verify;
pub mod view_mode;

pub use view_mode::ViewMode;

use crate::dataset::panorama::{Lookup, Panorama};
use crate::dataset::{Dataset, DatasetError};
use crate::graph::DistMatrix;
use crate::model::{Device, EncoderOptions, ModelDir, ModelError, VisionEncoder};
use crate::store::StoreError;
use crate::store::index_dir::{
    Failure, IndexConfig, ModelInfo, ScanSink, ViewEntry, ViewVectors, Writer,
};
use crate::store::vectors::Dtype;
use prepare::{PrepareError, ReadPanorama, prepare, read_panorama};

/// The largest batch (views per model run) a caller may ask for.
pub const MAX_BATCH: usize = 1024;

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
    /// Where the vision tower runs (a GPU that cannot be used fails the run before anything
    /// is written: [`check_device`]).
    pub device: Device,
}

/// The vision tower's session settings for a run.
fn encoder_options(options: &IndexOptions) -> EncoderOptions {
    EncoderOptions {
        intra_threads: options.threads.max(1),
        max_batch: (options.batch * options.view_mode.vectors_per_view()).max(1),
        device: options.device,
        ..EncoderOptions::default()
    }
}

/// With a GPU device, starts the vision tower there once before anything is written, so that
/// a missing GPU build of ONNX Runtime, CUDA library or GPU fails the run with nothing written
/// (and never falls back to the CPU). Nothing to do for the CPU.
pub(crate) fn check_device(model: &ModelDir, options: &IndexOptions) -> Result<(), IndexError> {
    if options.device.is_gpu() {
        crate::model::runtime::check_device(options.device)?;
        drop(model.vision_encoder(&encoder_options(options))?);
    }
    Ok(())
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
    /// What became of their views.
    #[serde(flatten)]
    pub counts: ViewCounts,
    /// Question phrases encoded and stored (those the index did not hold yet; see
    /// [`crate::store::catalog::Catalog::phrase_vectors`]).
    pub phrases: usize,
    /// Wall time, seconds.
    pub seconds: f64,
    /// Encoded views per second, over the run until its views were done (without the
    /// phrases).
    pub views_per_second: f64,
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

/// What an indexing run (into an index or a bundle) did with its views.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ViewCounts {
    /// Views looked at.
    pub views: usize,
    /// Views encoded by the model.
    pub indexed: usize,
    /// Views whose vectors were already stored (same content, model and view mode).
    pub skipped: usize,
    /// Views without a vector.
    pub failed: usize,
    /// The views without a vector, with why.
    pub failures: Vec<Failure>,
}

impl ViewCounts {
    /// `views` views of which `indexed` were encoded and `failures` got no vector: the
    /// others were stored already.
    pub(crate) fn new(views: usize, indexed: usize, failures: Vec<Failure>) -> ViewCounts {
        ViewCounts {
            views,
            indexed,
            skipped: views - indexed - failures.len(),
            failed: failures.len(),
            failures,
        }
    }

    /// "31 views: 29 indexed, 0 skipped (already stored), 2 failed".
    pub fn describe(&self) -> String {
        format!(
            "{} views: {} indexed, {} skipped (already stored), {} failed",
            self.views, self.indexed, self.skipped, self.failed
        )
    }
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
    /// Options out of range.
    #[error("{0}")]
    Options(String),
    /// `vlloc merge` refused its bundles (they disagree); nothing was committed.
    #[error("{0}")]
    Merge(String),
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
    check_batch(options)?;
    let dataset = Dataset::open(&options.data)?;
    let model = ModelDir::open(&options.model)?;
    check_device(&model, options)?;
    let config = index_config(&model, options)?;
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
    let mut summary = IndexSummary {
        generation: writer.generation(),
        scans: scans.len(),
        counts: ViewCounts::default(),
        phrases: 0,
        seconds: 0.0,
        views_per_second: 0.0,
        hnsw: None,
        warnings: Vec::new(),
    };
    summary.counts = match encode_scans(&mut writer, &dataset, &model, &scans, options, progress) {
        Ok(counts) => counts,
        Err(e @ IndexError::Strict { .. }) => {
            writer.abort()?;
            return Err(e);
        }
        Err(e) => return Err(e),
    };
    let encoding = started.elapsed().as_secs_f64();
    summary.views_per_second = summary.counts.indexed as f64 / encoding.max(1e-9);
    let mut asked = phrases::Phrases::new(&model, &writer.config().model.fingerprint);
    scans.iter().for_each(|scan| asked.add(scan));
    summary.phrases = phrases::add_missing(
        &mut writer,
        &model,
        &asked,
        options.threads,
        &mut summary.warnings,
    )?;
    summary.seconds = started.elapsed().as_secs_f64();
    crate::store::failpoint::hit("before-commit");
    let commit = writer.commit(&serde_json::to_value(&summary).unwrap_or_default())?;
    summary.generation = commit.generation;
    summary.warnings.extend(commit.warnings);
    summary.hnsw = build_hnsw(&options.index, &mut summary.warnings);
    Ok(summary)
}

/// Refuses a batch size out of range before anything runs.
pub(crate) fn check_batch(options: &IndexOptions) -> Result<(), IndexError> {
    if !(1..=MAX_BATCH).contains(&options.batch) {
        return Err(IndexError::Options(format!(
            "batch {} is out of range: 1 to {MAX_BATCH} views per model run",
            options.batch
        )));
    }
    Ok(())
}

/// Builds the HNSW graph of the live generation for `locate --approx`: derived data, after
/// the commit and outside it, so a failure or a crash here leaves the committed generation
/// intact (see `crate::search::hnsw`). A failure is a warning, and None.
pub(crate) fn build_hnsw(
    index: &std::path::Path,
    warnings: &mut Vec<String>,
) -> Option<crate::search::hnsw::BuildReport> {
    let params = crate::search::hnsw::HnswParams::default();
    match crate::search::hnsw::build_for_live(index, &params) {
        Ok(report) => {
            warnings.extend(report.warnings.iter().cloned());
            Some(report)
        }
        Err(e) => {
            warnings.push(format!(
                "the HNSW graph for `locate --approx` was not built ({e}); --approx searches exactly until the next `vlloc index`"
            ));
            None
        }
    }
}

/// The configuration of the vectors a run over `model` with `options` writes.
pub(crate) fn index_config(
    model: &ModelDir,
    options: &IndexOptions,
) -> Result<IndexConfig, IndexError> {
    Ok(IndexConfig {
        model: ModelInfo {
            name: model.name(),
            fingerprint: model.fingerprint()?.to_string(),
            dim: model.dim(),
            logit_scale: model.logit_scale(),
        },
        view_mode: options.view_mode.to_string(),
        vectors_per_view: options.view_mode.vectors_per_view(),
        dtype: options.dtype,
    })
}

/// Encodes `scans` in order into `sink`, one durable scan at a time; the caller commits (an
/// index) or finishes (a bundle). With `options.strict`, the first scan with a failed view
/// stops the run with [`IndexError::Strict`] before that scan is written.
pub(crate) fn encode_scans(
    sink: &mut dyn ScanSink,
    dataset: &Dataset,
    model: &ModelDir,
    scans: &[crate::dataset::Scan],
    options: &IndexOptions,
    progress: &dyn Progress,
) -> Result<ViewCounts, IndexError> {
    let mut encoder: Option<VisionEncoder> = None;
    progress.start(scans.iter().map(|s| s.views.len()).sum());
    let (mut views, mut indexed, mut failures) = (0, 0, Vec::new());
    for scan in scans {
        progress.scan(&scan.id);
        let distances = DistMatrix::shortest_paths(scan.views.len(), &scan.edges);
        let lookups = dataset.panoramas(scan)?;
        if encoder.is_none() && lookups.iter().any(|l| matches!(l, Lookup::Found(_))) {
            // Loaded before the scan's images are read, so that reading, decoding and
            // encoding overlap from the first view on (and `vlloc bench` times all of it).
            encoder = Some(model.vision_encoder(&encoder_options(options))?);
        }
        if encoder.is_some() {
            progress.encoding(lookups.len());
        }
        let entries = index_scan(
            sink,
            encoder.as_ref(),
            &scan.id,
            &lookups,
            options,
            progress,
        )?;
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
            return Err(IndexError::Strict {
                failures: scan_failures,
            });
        }
        views += entries.len();
        indexed += entries
            .iter()
            .filter(|e| matches!(e.vectors, ViewVectors::Encoded(_)))
            .count();
        failures.extend(scan_failures);
        sink.write_scan(scan, distances, entries)?;
    }
    Ok(ViewCounts::new(views, indexed, failures))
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

/// The view's panorama, or why it has none.
fn found(lookup: &Lookup) -> Result<&Panorama, PrepareError> {
    match lookup {
        Lookup::Found(pano) => Ok(pano),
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

/// Decodes a read panorama into the model's input (`vectors_per_view` images).
fn model_input(
    pano: &Panorama,
    read: &ReadPanorama,
    encoder: Option<&VisionEncoder>,
    mode: ViewMode,
) -> Result<Vec<f32>, PrepareError> {
    // Cannot happen (the model is loaded for every scan with a panorama): a failure of the
    // view rather than a panic.
    let encoder = encoder.ok_or_else(|| PrepareError {
        path: None,
        reason: "internal: no model loaded".into(),
    })?;
    let pre = encoder.preprocessor();
    let mut out = vec![0f32; mode.vectors_per_view() * pre.output_len()];
    prepare(pano, read, mode, pre, &mut out)?;
    Ok(out)
}

/// What a worker made of one view: its files are read once, hashed, and decoded only when
/// the hash has no stored vectors.
enum Worked {
    /// No usable panorama (missing, unreadable or undecodable), with the hash if it was read.
    Failed(Option<String>, PrepareError),
    /// Read and hashed; vectors with this hash are stored, so it was not decoded.
    Known(String),
    /// Read, hashed, decoded and prepared: the model input.
    Prepared(String, Vec<f32>),
}

/// One view's input waiting in the current batch.
struct Pending {
    view: usize,
    hash: String,
    pixels: Vec<f32>,
}

/// Decides every view of one scan: failed, stored (copied) or encoded. Worker threads read
/// each panorama once, hash it and decode it unless its vectors are stored; this thread
/// takes their results in catalog order, copies stored vectors and runs the model on fixed
/// batches of the views left to encode (consecutive in catalog order, whatever the timing,
/// so a resumed run produces the same bytes as an uninterrupted one).
fn index_scan(
    writer: &mut dyn ScanSink,
    encoder: Option<&VisionEncoder>,
    scan: &str,
    lookups: &[Lookup],
    options: &IndexOptions,
    progress: &dyn Progress,
) -> Result<Vec<ViewEntry>, IndexError> {
    let known = writer.stored_hashes(scan)?;
    let k = options.view_mode.vectors_per_view();
    let batch = options.batch.max(1);
    let next = AtomicUsize::new(0);
    let (tx, rx) = mpsc::sync_channel::<(usize, Worked)>(2 * batch);
    let work = |i: usize| -> Worked {
        let read = found(&lookups[i]).and_then(|pano| Ok((pano, read_panorama(pano)?)));
        let (pano, read) = match read {
            Ok(read) => read,
            Err(e) => return Worked::Failed(None, e),
        };
        if known.contains(&read.hash) {
            return Worked::Known(read.hash);
        }
        match model_input(pano, &read, encoder, options.view_mode) {
            Ok(pixels) => Worked::Prepared(read.hash, pixels),
            Err(e) => Worked::Failed(Some(read.hash), e),
        }
    };
    std::thread::scope(|s| {
        for _ in 0..options.workers.max(1) {
            let (tx, next, work) = (tx.clone(), &next, &work);
            s.spawn(move || {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= lookups.len() || tx.send((i, work(i))).is_err() {
                        break;
                    }
                }
            });
        }
        drop(tx);
        let mut waiting: BTreeMap<usize, Worked> = BTreeMap::new();
        let mut entries: Vec<Option<ViewEntry>> = vec![None; lookups.len()];
        let mut pending: Vec<Pending> = Vec::with_capacity(batch);
        for i in 0..lookups.len() {
            while !waiting.contains_key(&i) {
                match rx.recv() {
                    Ok((j, w)) => {
                        waiting.insert(j, w);
                    }
                    Err(_) => break,
                }
            }
            let worked = waiting.remove(&i).unwrap_or_else(|| {
                Worked::Failed(
                    None,
                    PrepareError {
                        path: None,
                        reason: "worker stopped".into(),
                    },
                )
            });
            let (hash, pixels) = match worked {
                Worked::Failed(hash, e) => {
                    entries[i] = Some(failed(hash, e));
                    progress.advance(1, false);
                    continue;
                }
                Worked::Known(hash) => (hash, None),
                Worked::Prepared(hash, pixels) => (hash, Some(pixels)),
            };
            if let Some(bytes) = writer.stored_vectors(&hash)? {
                entries[i] = Some(ViewEntry {
                    content_hash: Some(hash),
                    vectors: ViewVectors::Stored(bytes),
                });
                progress.advance(1, false);
                continue;
            }
            // Known hashes whose segment fails its checksum are encoded after all.
            let pixels = match pixels {
                Some(p) => p,
                None => match found(&lookups[i]).and_then(|pano| {
                    model_input(pano, &read_panorama(pano)?, encoder, options.view_mode)
                }) {
                    Ok(p) => p,
                    Err(e) => {
                        entries[i] = Some(failed(Some(hash), e));
                        progress.advance(1, false);
                        continue;
                    }
                },
            };
            pending.push(Pending {
                view: i,
                hash,
                pixels,
            });
            if pending.len() == batch {
                encode_batch(encoder, &mut pending, &mut entries, k, progress)?;
            }
        }
        if !pending.is_empty() {
            encode_batch(encoder, &mut pending, &mut entries, k, progress)?;
        }
        // Every view was decided above: failed, stored or encoded.
        Ok(entries.into_iter().flatten().collect())
    })
}

/// Runs the model on the pending views (prepared, so a model is loaded) and records their
/// vectors.
fn encode_batch(
    encoder: Option<&VisionEncoder>,
    pending: &mut Vec<Pending>,
    entries: &mut [Option<ViewEntry>],
    k: usize,
    progress: &dyn Progress,
) -> Result<(), IndexError> {
    let Some(encoder) = encoder else {
        return Err(ModelError::BadInput("internal: views prepared without a model".into()).into());
    };
    let count = pending.len();
    let per = encoder.preprocessor().output_len();
    // One copy into a buffer of the right size (a flattening iterator grows it by doubling:
    // about 20 reallocations for a batch of 8 images).
    let mut pixels: Vec<f32> = Vec::with_capacity(pending.len() * k * per);
    for p in pending.iter() {
        pixels.extend_from_slice(&p.pixels);
    }
    let embeddings = encoder.encode_pixels(&pixels, pixels.len() / per)?;
    for (n, p) in pending.drain(..).enumerate() {
        let vectors: Vec<f32> = (n * k..(n + 1) * k)
            .flat_map(|r| embeddings.row(r).to_vec())
            .collect();
        entries[p.view] = Some(ViewEntry {
            content_hash: Some(p.hash),
            vectors: ViewVectors::Encoded(vectors),
        });
    }
    progress.advance(count, true);
    crate::store::failpoint::hit("batch-encoded");
    Ok(())
}
