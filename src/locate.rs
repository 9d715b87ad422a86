//! The query engine: a description -> ranked views with probabilities, for one scan or all.
//!
//! Used by `vlloc locate` (one shot), `vlloc serve` (warm) and `vlloc eval`. A [`Locator`]
//! holds the text encoder and a [`Snapshot`] of the index; [`Locator::locate`] encodes the
//! text, scores the scan's views exactly, applies the softmax and the rerank mode, and returns
//! plain data with the time spent in each stage. It never prints.
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::model::{EncoderOptions, ModelDir, ModelError, TextEncoder};
use crate::rerank::{RerankError, RerankMode, rerank};
use crate::search::hnsw::{HnswIndex, open_for, search_all_scans_approx};
use crate::search::{Pooling, probabilities, ranked, score_views, search_all_scans};
use crate::store::StoreError;
use crate::store::index_dir::{IndexReader, Snapshot};

/// Why a query failed.
#[derive(Debug, thiserror::Error)]
pub enum LocateError {
    /// Loading or running the text model failed.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// Reading the index failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// Reranking failed.
    #[error(transparent)]
    Rerank(#[from] RerankError),
    /// A request the index cannot answer.
    #[error("{0}")]
    Invalid(String),
}

/// Opens the model an index was built with: `explicit` if given, else the directory the
/// index recorded. Its identity is checked against the index's fingerprint: by file
/// metadata when it is the recorded directory and unchanged, by content hash otherwise.
pub fn open_index_model(
    snapshot: &Snapshot,
    index: &Path,
    explicit: Option<&Path>,
) -> Result<ModelDir, LocateError> {
    let recorded = snapshot.model_location.as_ref();
    let dir: PathBuf = match (explicit, recorded) {
        (Some(dir), _) => dir.to_path_buf(),
        (None, Some(loc)) => PathBuf::from(&loc.path),
        (None, None) => {
            return Err(LocateError::Invalid(format!(
                "{}: the index does not record where its model is; pass --model DIR",
                index.display()
            )));
        }
    };
    let model = ModelDir::open(&dir)?;
    let unchanged = recorded.is_some_and(|loc| loc.is_unchanged(&dir));
    let expected = &snapshot.config.model;
    if !unchanged && model.fingerprint()? != expected.fingerprint {
        return Err(StoreError::ModelMismatch {
            path: index.to_path_buf(),
            index_model: expected.name.clone(),
            index_fingerprint: expected.fingerprint.clone(),
            given_model: model.name(),
            given_fingerprint: model.fingerprint()?.to_string(),
        }
        .into());
    }
    Ok(model)
}

/// The lowest softmax temperature accepted: at CLIP's logit scale of 100, a cosine 0.001
/// below the best view already weighs e^-100 of it, so a lower one changes nothing but the
/// floating point.
pub const MIN_TEMPERATURE: f32 = 1e-3;
/// The highest softmax temperature accepted: at 1e6 the scale is 1e-4 and scores spanning
/// the whole cosine range move a probability by 0.02 %, a uniform distribution.
pub const MAX_TEMPERATURE: f32 = 1e6;

/// One query.
#[derive(Debug, Clone)]
pub struct LocateRequest {
    /// The description.
    pub text: String,
    /// The scan to search; `None` searches every scan.
    pub scan: Option<String>,
    /// How many results to return (0 = all views).
    pub top: usize,
    /// Reranking (per scan only).
    pub rerank: RerankMode,
    /// Softmax temperature: probabilities ∝ exp(logit_scale * score / temperature).
    pub temperature: f32,
    /// Pooling over a view's crops.
    pub pooling: Pooling,
}

/// One ranked view.
#[derive(Debug, Clone, Serialize)]
pub struct Hit {
    /// 1-based rank after reranking.
    pub rank: usize,
    /// Scan id.
    pub scan: String,
    /// View id.
    pub view: String,
    /// View index in the scan (catalog order).
    #[serde(skip)]
    pub index: usize,
    /// Room type, when the scan has region data and the view a room.
    pub region: Option<String>,
    /// Cosine similarity (pooled over crops).
    pub score: f32,
    /// Softmax probability.
    pub probability: f32,
    /// View position, metres.
    pub position: [f64; 3],
}

/// Time spent per stage, milliseconds.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct Timings {
    /// Tokenising and running the text model.
    pub encode_ms: f64,
    /// Scoring and softmax.
    pub search_ms: f64,
    /// Reranking and building the result.
    pub rerank_ms: f64,
}

/// A query's answer.
#[derive(Debug, Clone)]
pub struct LocateResult {
    /// The hits, ranked.
    pub results: Vec<Hit>,
    /// Per-scan query: probability of every view (None: no vector), catalog order.
    pub probabilities: Vec<Option<f32>>,
    /// Per-scan query: every view in ranked order.
    pub order: Vec<usize>,
    /// Whether the description was cut to the model's context length.
    pub truncated: bool,
    /// Views of the scan that have no vector.
    pub views_without_vectors: usize,
    /// Where the time went.
    pub timings: Timings,
    /// The generation answered from.
    pub generation: i64,
    /// Things the user should be told (e.g. `approx` fell back to exact search).
    pub warnings: Vec<String>,
}

/// A loaded text encoder and index snapshot (both shared: a server swaps snapshots).
#[derive(Clone)]
pub struct Locator {
    /// The index snapshot queries are answered from.
    pub snapshot: Arc<Snapshot>,
    encoder: Arc<TextEncoder>,
    index: PathBuf,
    /// The snapshot's HNSW graph, loaded on the first approximate query (Err: why not).
    hnsw: Arc<OnceLock<Result<Arc<HnswIndex>, String>>>,
    approx: bool,
}

impl Locator {
    /// Opens an index (only `scans` of it, or all) and its text model.
    pub fn open(
        index: &Path,
        scans: Option<&[String]>,
        model: Option<&Path>,
        threads: usize,
    ) -> Result<Locator, LocateError> {
        let snapshot = IndexReader::open(index)?.snapshot(scans)?;
        let model = open_index_model(&snapshot, index, model)?;
        let encoder = model.text_encoder(&EncoderOptions {
            intra_threads: threads.max(1),
            ..EncoderOptions::default()
        })?;
        Ok(Locator {
            snapshot: Arc::new(snapshot),
            encoder: Arc::new(encoder),
            index: index.to_path_buf(),
            hnsw: Arc::default(),
            approx: false,
        })
    }

    /// The same encoder over another snapshot (the server's reload on commit).
    pub fn with_snapshot(&self, snapshot: Snapshot) -> Locator {
        Locator {
            snapshot: Arc::new(snapshot),
            encoder: Arc::clone(&self.encoder),
            index: self.index.clone(),
            hnsw: Arc::default(),
            approx: self.approx,
        }
    }

    /// The same locator (sharing encoder, snapshot and graph) answering queries without a
    /// scan through the index's HNSW graph (`approx` true) or exactly (false).
    ///
    /// Approximate search visits a few thousand rows instead of all of them; the views it
    /// returns are scored exactly, and their probabilities are normalised over the
    /// candidates the graph returned (see [`crate::search::hnsw`]). It falls back to exact
    /// search, with a warning in [`LocateResult::warnings`], when the live generation has
    /// no usable graph, and is exact anyway when every view is asked for (`top` 0).
    /// Queries with a scan are always exact.
    pub fn with_approx(&self, approx: bool) -> Locator {
        Locator {
            approx,
            ..self.clone()
        }
    }

    /// The snapshot's HNSW graph (loaded once, on first use), or why there is none.
    pub fn hnsw(&self) -> Result<&HnswIndex, &str> {
        self.hnsw
            .get_or_init(|| {
                open_for(&self.index, &self.snapshot)
                    .map(Arc::new)
                    .map_err(|e| e.to_string())
            })
            .as_deref()
            .map_err(String::as_str)
    }

    /// The text encoder.
    pub fn encoder(&self) -> &TextEncoder {
        &self.encoder
    }

    /// Answers one query.
    pub fn locate(&self, request: &LocateRequest) -> Result<LocateResult, LocateError> {
        if request.text.trim().is_empty() {
            return Err(LocateError::Invalid(
                "the description is empty: say what you see".into(),
            ));
        }
        let t0 = Instant::now();
        let (tokens, query) = self.encoder.encode(&request.text)?;
        let encode_ms = ms(t0);
        let mut result = self.locate_vector(request, &query)?;
        result.truncated = tokens.truncated;
        result.timings.encode_ms = encode_ms;
        Ok(result)
    }

    /// Answers a query whose text is already encoded (`query` L2-normalised).
    pub fn locate_vector(
        &self,
        request: &LocateRequest,
        query: &[f32],
    ) -> Result<LocateResult, LocateError> {
        if !(MIN_TEMPERATURE..=MAX_TEMPERATURE).contains(&request.temperature) {
            return Err(LocateError::Invalid(format!(
                "temperature must be from {MIN_TEMPERATURE} to {MAX_TEMPERATURE}, got {} (below, \
                 the distribution is already all on the best view; above, uniform to four digits)",
                request.temperature
            )));
        }
        let scale = self.snapshot.config.model.logit_scale / request.temperature;
        match &request.scan {
            Some(scan) => self.locate_in_scan(scan, request, query, scale),
            None => self.locate_everywhere(request, query, scale),
        }
    }

    fn locate_in_scan(
        &self,
        scan: &str,
        request: &LocateRequest,
        query: &[f32],
        scale: f32,
    ) -> Result<LocateResult, LocateError> {
        let slice = self.snapshot.scans.get(scan).ok_or_else(|| {
            LocateError::Invalid(format!(
                "scan {scan} is not in the index (it has {})",
                self.snapshot.all_scans.join(", ")
            ))
        })?;
        let t1 = Instant::now();
        let scores = score_views(slice, query, request.pooling);
        let probs = probabilities(&scores, scale);
        let search_ms = ms(t1);
        let t2 = Instant::now();
        let reranked = rerank(&probs, &slice.distances, &request.rerank)?;
        // Without reranking the ranking is the scores' (the probabilities' order, and still
        // right where a low temperature underflows many probabilities to the same 0).
        let ranking = if request.rerank == RerankMode::None {
            let keys: Vec<f32> = scores.iter().map(|s| s.unwrap_or(f32::NAN)).collect();
            ranked(&keys)
        } else {
            reranked.order
        };
        // Views without a vector cannot be answers: keep them out of the ranking.
        let order: Vec<usize> = ranking
            .into_iter()
            .filter(|&v| scores[v].is_some())
            .collect();
        let top = if request.top == 0 {
            order.len()
        } else {
            request.top.min(order.len())
        };
        let scan_data = &slice.scan;
        let results = order[..top]
            .iter()
            .enumerate()
            .map(|(r, &v)| {
                let view = &scan_data.views[v];
                Hit {
                    rank: r + 1,
                    scan: scan.to_string(),
                    view: view.id.clone(),
                    index: v,
                    region: view.region.map(|g| scan_data.regions[g].name().to_string()),
                    score: scores[v].unwrap_or(f32::NAN),
                    probability: probs[v],
                    position: view.position,
                }
            })
            .collect();
        let rerank_ms = ms(t2);
        Ok(LocateResult {
            results,
            probabilities: scores
                .iter()
                .zip(&probs)
                .map(|(s, p)| s.map(|_| *p))
                .collect(),
            order,
            truncated: false,
            views_without_vectors: scores.iter().filter(|s| s.is_none()).count(),
            timings: Timings {
                encode_ms: 0.0,
                search_ms,
                rerank_ms,
            },
            generation: self.snapshot.generation,
            warnings: Vec::new(),
        })
    }

    fn locate_everywhere(
        &self,
        request: &LocateRequest,
        query: &[f32],
        scale: f32,
    ) -> Result<LocateResult, LocateError> {
        if request.rerank != RerankMode::None {
            return Err(LocateError::Invalid(
                "graph-distance reranking needs --scan (distances exist only within a building)"
                    .into(),
            ));
        }
        let total = self.snapshot.views();
        // More results than views asks for every view (and must not size a buffer).
        let k = if request.top == 0 {
            total
        } else {
            request.top.min(total)
        };
        let mut warnings = Vec::new();
        // Every view asked for: nothing to approximate.
        let graph = if self.approx && k < total {
            match self.hnsw() {
                Ok(graph) => Some(graph),
                Err(why) => {
                    warnings.push(format!("--approx: {why}; searched exactly instead"));
                    None
                }
            }
        } else {
            None
        };
        let t1 = Instant::now();
        let approx = graph
            .map(|g| search_all_scans_approx(&self.snapshot, g, query, k, request.pooling, scale));
        let (hits, log_norm) = match approx {
            Some(Ok(found)) => found,
            Some(Err(e)) => {
                warnings.push(format!("--approx: {e}; searched exactly instead"));
                search_all_scans(&self.snapshot, query, k, request.pooling, scale)
            }
            None => search_all_scans(&self.snapshot, query, k, request.pooling, scale),
        };
        let search_ms = ms(t1);
        let results = hits
            .into_iter()
            .enumerate()
            .map(|(r, h)| {
                let scan = &self.snapshot.scans[&h.scan].scan;
                let view = &scan.views[h.view];
                Hit {
                    rank: r + 1,
                    scan: h.scan.clone(),
                    view: view.id.clone(),
                    index: h.view,
                    region: view.region.map(|g| scan.regions[g].name().to_string()),
                    score: h.score,
                    probability: (h.score * scale - log_norm).exp(),
                    position: view.position,
                }
            })
            .collect();
        Ok(LocateResult {
            results,
            probabilities: Vec::new(),
            order: Vec::new(),
            truncated: false,
            views_without_vectors: self
                .snapshot
                .scans
                .values()
                .map(|s| s.rows.iter().filter(|r| r.is_empty()).count())
                .sum(),
            timings: Timings {
                encode_ms: 0.0,
                search_ms,
                rerank_ms: 0.0,
            },
            generation: self.snapshot.generation,
            warnings,
        })
    }
}

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}
