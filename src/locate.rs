//! The query engine: what a person says (one description or several turns) -> ranked views
//! with probabilities and the rooms they add up to, for one scan or all.
//!
//! Used by `vlloc locate` (one shot), `vlloc serve` (warm) and `vlloc eval`. A [`Locator`]
//! holds the text encoder and a [`Snapshot`] of the index; [`Locator::locate`] splits each
//! turn for negation and splits what is longer than the model's context into parts
//! ([`crate::conversation::evidence`]), encodes every part, scores the scan's views exactly,
//! fuses the parts' scores into one posterior ([`crate::conversation::fusion`]: one
//! description is the paper's softmax, bit for bit; a phrase said to be absent weighs each
//! view by 1 − q(phrase | view) with the model's calibration), applies the rerank mode to it,
//! sums it per room, and returns plain data with the time spent in each stage. It never
//! prints. Without a calibration beside the model, negated phrases are left out, with a
//! warning in the answer.
//!
//! Without a scan, a query of several parts is fused per scan over its views and normalised
//! over every view of the index (the same uniform prior over all views as one description's
//! softmax), then ranked across scans by fused log-probability; it is always exact (the HNSW
//! graph answers one query vector). Rooms across scans are summed over the views returned
//! (every view with `top` 0), so with a smaller `top` a room's mass is a lower bound.
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::conversation::asking::{self, Question};
use crate::conversation::calibration::{CALIBRATION_FILE, Calibration};
use crate::conversation::evidence::{self, Evidence, NegationMode, Polarity, Term};
use crate::conversation::fusion;
use crate::conversation::split::PartKind;
use crate::dataset::Scan;
use crate::model::text_cache::{TextCache, TextCacheStats};
use crate::model::tokenize::Tokens;
use crate::model::{EncoderOptions, ModelDir, ModelError, TextEncoder};
use crate::rerank::{RerankError, RerankMode, rerank};
use crate::search::hnsw::{HnswIndex, open_for, search_all_scans_approx};
use crate::search::{Pooling, probabilities, ranked, score_views, search_all_scans};
use crate::store::StoreError;
use crate::store::index_dir::{IndexReader, ScanSlice, Snapshot};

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

/// The most turns (utterances) one query may have: far past a conversation about one place,
/// and each turn costs at least one text encode.
pub const MAX_TURNS: usize = 32;
/// The most parts a query's turns may be split into, each one text encode: a description of
/// the longest accepted length (4096 characters) is some 15 parts.
pub const MAX_PARTS: usize = 128;

/// The most questions one answer may suggest.
pub const MAX_SUGGESTIONS: usize = 20;

/// One query.
#[derive(Debug, Clone)]
pub struct LocateRequest {
    /// The utterances, in the order they were said: one for a single description, at most
    /// [`MAX_TURNS`]. Each is evidence about the same place; their scores are fused.
    pub turns: Vec<String>,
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
    /// What is done with negation: read (the default), or an evaluation's controls.
    pub negation: NegationMode,
    /// How many yes/no questions to suggest (per scan only; at most [`MAX_SUGGESTIONS`]).
    pub suggest: usize,
    /// Structured answers to questions ("table" = yes), fused after the turns: a yes weighs
    /// each view by q(thing | view), a no by 1 − q. At most [`MAX_TURNS`].
    pub answers: Vec<Answer>,
    /// `asked[k]`: the category asked about before turn k, whose reply that turn is ("no",
    /// "yes, there is one"); see [`crate::conversation::reply`]. Shorter than `turns` (or
    /// empty) where nothing was asked.
    pub asked: Vec<Option<String>>,
}

/// The longest category a question may be asked about, characters (a category is a name:
/// "chest of drawers").
pub const MAX_CATEGORY_CHARS: usize = 256;

/// [`LocateRequest::asked`] for `turns` turns whose last replies to the question about
/// `category` (`locate --asked`, serve's `"asked"`); empty when there are no turns.
pub fn asked_before_last(turns: usize, category: &str) -> Vec<Option<String>> {
    let mut asked = vec![None; turns];
    if let Some(last) = asked.last_mut() {
        *last = Some(category.trim().to_string());
    }
    asked
}

/// A structured answer: whether the person sees a thing (a category as suggestions name it).
/// On the wire (`/locate`'s `answers`, the warm process): `{"category": "table", "yes": false}`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Answer {
    /// The category ("table", "kitchen").
    pub category: String,
    /// Yes, it is in view (or: yes, I am in that room).
    pub yes: bool,
}

impl LocateRequest {
    /// A query of one description over every scan, with `vlloc locate`'s defaults (top 5,
    /// no reranking, temperature 1, max pooling).
    pub fn new(text: impl Into<String>) -> LocateRequest {
        LocateRequest {
            turns: vec![text.into()],
            scan: None,
            top: 5,
            rerank: RerankMode::None,
            temperature: 1.0,
            pooling: Pooling::Max,
            negation: NegationMode::Read,
            suggest: 0,
            answers: Vec::new(),
            asked: Vec::new(),
        }
    }

    /// The whole query as one text: the turns, one per line.
    pub fn description(&self) -> String {
        self.turns.join("\n")
    }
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
    /// Cosine similarity (pooled over crops); for a query of several parts, the mean of
    /// the parts' cosines.
    pub score: f32,
    /// Probability under the (fused) posterior, before reranking.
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
    /// Choosing the suggested questions (with `suggest`; on a scan's first, encoding the
    /// questions of its building too).
    #[serde(default)]
    pub suggest_ms: f64,
}

/// A view named by its scan and id.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ViewRef {
    /// Scan id.
    pub scan: String,
    /// View id.
    pub view: String,
}

/// One part of the query as it was encoded and fused: a whole turn, or a piece of a turn
/// longer than the model's context.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TurnReport {
    /// The text encoded.
    pub text: String,
    /// Index of the turn (utterance) it is part of, in [`LocateRequest::turns`].
    pub part_of: usize,
    /// How it came out of its turn ([`PartKind::Whole`]: the turn fits the context, or a
    /// negated phrase).
    pub split: PartKind,
    /// Evidence for (a description) or against (a phrase said to be absent).
    pub polarity: Polarity,
    /// Its token count, bos and eos included, before any truncation.
    pub tokens: usize,
    /// Longer than the context even after splitting (one clause or word too long), so the
    /// encoder cut it: the one case worth a warning.
    pub truncated: bool,
    /// The view this part alone favours most: the best score for a description, the view
    /// least likely to show a phrase said to be absent (None: no view has a vector).
    pub top_view: Option<ViewRef>,
}

/// One room's share of the answer: a region of a scan, or a view without one.
#[derive(Debug, Clone, PartialEq)]
pub struct Room {
    /// Scan id.
    pub scan: String,
    /// The region's `region_index` in the `.house` file; None: a view without a region,
    /// its own room.
    pub region: Option<i64>,
    /// Room type ("bathroom"); None for a view without a region.
    pub room_type: Option<String>,
    /// The region's level, when known.
    pub level: Option<i64>,
    /// The sum of its views' probabilities.
    pub probability: f64,
    /// Its best-ranked view (under the rerank mode).
    pub best_view: String,
}

/// A yes/no question that would tell the remaining candidates apart.
#[derive(Debug, Clone, PartialEq)]
pub struct Suggestion {
    /// How to ask it ("Do you see a piano?").
    pub question: String,
    /// The category, as facts.jsonl and the `.house` file name it ("piano").
    pub category: String,
    /// How a person says it ("a piano").
    pub phrase: String,
    /// The expected drop in entropy of the posterior (over rooms when the answer is
    /// ambiguous between rooms), bits.
    pub gain_bits: f64,
    /// The probability of a yes under the posterior.
    pub p_yes: f64,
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
    /// Whether some part was still cut to the model's context length (see
    /// [`TurnReport::truncated`]).
    pub truncated: bool,
    /// The parts encoded and fused, in order.
    pub turns: Vec<TurnReport>,
    /// Rooms best first by probability mass (per-scan: every room with a view that has a
    /// vector; across scans: the rooms of the views returned).
    pub rooms: Vec<Room>,
    /// The runner-up room holds at least half the top room's mass.
    pub ambiguous: bool,
    /// Views of the scan that have no vector.
    pub views_without_vectors: usize,
    /// Where the time went.
    pub timings: Timings,
    /// The generation answered from.
    pub generation: i64,
    /// Things the user should be told (e.g. `approx` fell back to exact search).
    pub warnings: Vec<String>,
    /// The questions that best tell the candidates apart, best first (when asked for).
    pub suggestions: Vec<Suggestion>,
}

/// Questions per (scan, pooling), shared by a locator's clones of one snapshot.
type QuestionCache = Arc<std::sync::Mutex<HashMap<(String, Pooling), Arc<Vec<Question>>>>>;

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
    /// The model's conversation calibration, when it has one fitted for it.
    calibration: Option<Arc<Calibration>>,
    /// Why a calibration beside the model is not used, told with every answer.
    calibration_unused: Option<String>,
    /// The questions suggestions choose among, per scan and pooling, computed once per
    /// snapshot ([`Locator::questions`]).
    questions: QuestionCache,
    /// Text embeddings kept across queries by a long-lived process
    /// ([`Locator::with_text_cache`]); none for a one-shot query.
    text_cache: Option<Arc<TextCache>>,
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
        let (calibration, calibration_unused) =
            calibration_for(&model, &snapshot.config.model.fingerprint)?;
        Ok(Locator {
            snapshot: Arc::new(snapshot),
            encoder: Arc::new(encoder),
            index: index.to_path_buf(),
            hnsw: Arc::default(),
            approx: false,
            calibration: calibration.map(Arc::new),
            calibration_unused,
            questions: Arc::default(),
            text_cache: None,
        })
    }

    /// The same locator keeping its text embeddings in `cache` (shared with its clones and
    /// with the locators of later snapshots: the vectors depend on the model, not the index).
    pub fn with_text_cache(&self, cache: Arc<TextCache>) -> Locator {
        Locator {
            text_cache: Some(cache),
            ..self.clone()
        }
    }

    /// The text cache's figures, when it keeps one.
    pub fn text_cache_stats(&self) -> Option<TextCacheStats> {
        self.text_cache.as_ref().map(|c| c.stats())
    }

    /// The same encoder over another snapshot (the server's reload on commit).
    pub fn with_snapshot(&self, snapshot: Snapshot) -> Locator {
        Locator {
            snapshot: Arc::new(snapshot),
            encoder: Arc::clone(&self.encoder),
            index: self.index.clone(),
            hnsw: Arc::default(),
            approx: self.approx,
            calibration: self.calibration.clone(),
            calibration_unused: self.calibration_unused.clone(),
            questions: Arc::default(),
            text_cache: self.text_cache.clone(),
        }
    }

    /// The same locator with `calibration` instead of the one beside its model (the bench's
    /// stand-in for a model nobody calibrated); it must be keyed to the index's model.
    pub fn with_calibration(&self, calibration: Calibration) -> Result<Locator, LocateError> {
        calibration
            .check()
            .map_err(|reason| LocateError::Invalid(format!("calibration: {reason}")))?;
        if calibration.model_fingerprint != self.snapshot.config.model.fingerprint {
            return Err(LocateError::Invalid(
                "the calibration was fitted for another model than the index's".into(),
            ));
        }
        Ok(Locator {
            calibration: Some(Arc::new(calibration)),
            calibration_unused: None,
            questions: Arc::default(),
            ..self.clone()
        })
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

    /// Answers one query: every turn read for negation and split to fit the context
    /// ([`read_turns`]), each piece encoded, and all of them fused.
    pub fn locate(&self, request: &LocateRequest) -> Result<LocateResult, LocateError> {
        check_turns(&request.turns)?;
        let t0 = Instant::now();
        let read = self.read_query(
            &request.turns,
            &request.asked,
            request.negation,
            &request.answers,
        )?;
        let encoded = self.encode_read(read)?;
        let encode_ms = ms(t0);
        let mut result = self.locate_encoded(request, &encoded)?;
        result.timings.encode_ms = encode_ms;
        Ok(result)
    }

    /// A query's turns read into evidence ([`read_turns`]; `asked[k]`: the category asked
    /// about before turn k, see [`LocateRequest::asked`]), with a structured answer's piece
    /// after them for each of `answers` (at most [`MAX_TURNS`]).
    pub fn read_query(
        &self,
        turns: &[String],
        asked: &[Option<String>],
        negation: NegationMode,
        answers: &[Answer],
    ) -> Result<ReadQuery, LocateError> {
        let tokenizer = self.encoder.tokenizer();
        if let Some(long) = asked
            .iter()
            .flatten()
            .find(|c| c.chars().count() > MAX_CATEGORY_CHARS)
        {
            return Err(LocateError::Invalid(format!(
                "an asked category of {} characters: at most {MAX_CATEGORY_CHARS}",
                long.chars().count()
            )));
        }
        if asked.len() > turns.len() {
            return Err(LocateError::Invalid(format!(
                "{} asked questions for {} turns: each reply is a turn",
                asked.len(),
                turns.len()
            )));
        }
        let mut read = read_turns(tokenizer, turns, asked, negation)?;
        if answers.len() > MAX_TURNS {
            return Err(LocateError::Invalid(format!(
                "{} answers are over the limit of {MAX_TURNS}",
                answers.len()
            )));
        }
        for (k, answer) in answers.iter().enumerate() {
            let chars = answer.category.trim().chars().count();
            if chars == 0 || chars > MAX_CATEGORY_CHARS {
                return Err(LocateError::Invalid(format!(
                    "answer {}: a category is 1 to {MAX_CATEGORY_CHARS} characters, not {chars}",
                    k + 1
                )));
            }
            read.parts
                .push(self.answer_piece(turns.len() + k, &answer.category, answer.yes)?);
        }
        Ok(read)
    }

    /// The piece of evidence of a yes or no about `category` (said in turn `turn`): a yes
    /// weighs each view by q(thing | view), a no by 1 − q.
    fn answer_piece(
        &self,
        turn: usize,
        category: &str,
        yes: bool,
    ) -> Result<(Evidence, Tokens), LocateError> {
        let phrase = evidence::phrase_of(category.trim());
        let tokens = self.encoder.tokenizer().encode(&phrase)?;
        let evidence = Evidence {
            turn,
            part: crate::conversation::split::Part {
                text: phrase,
                kind: PartKind::Whole,
                tokens: tokens.untruncated_len,
                clause_exceeds_context: tokens.truncated,
            },
            polarity: if yes {
                Polarity::Present
            } else {
                Polarity::Against
            },
        };
        Ok((evidence, tokens))
    }

    /// Encodes a query's pieces (those only a calibration can weigh left out without one,
    /// and named in [`EncodedQuery::unweighed`]).
    pub fn encode_read(&self, mut read: ReadQuery) -> Result<EncodedQuery, LocateError> {
        let unweighed = read.keep_weighable(self.calibration.is_some());
        let tokens: Vec<Tokens> = read.parts.iter().map(|(_, t)| t.clone()).collect();
        let vectors = self.encode_cached(&tokens)?;
        Ok(EncodedQuery {
            parts: read.parts,
            vectors,
            unasked_answers: read.unasked_answers,
            unweighed,
        })
    }

    /// The vectors of `tokens`, in order: those the text cache keeps taken from it, the
    /// others encoded in one batch (and kept).
    fn encode_cached(&self, tokens: &[Tokens]) -> Result<Vec<Vec<f32>>, LocateError> {
        let Some(cache) = &self.text_cache else {
            return Ok(if tokens.is_empty() {
                Vec::new()
            } else {
                self.encoder.encode_tokens(tokens)?.into_rows()
            });
        };
        let fingerprint = &self.snapshot.config.model.fingerprint;
        let mut vectors: Vec<Option<Vec<f32>>> = tokens
            .iter()
            .map(|t| cache.get(fingerprint, &t.ids))
            .collect();
        let missing: Vec<usize> = (0..tokens.len())
            .filter(|&i| vectors[i].is_none())
            .collect();
        if !missing.is_empty() {
            let batch: Vec<Tokens> = missing.iter().map(|&i| tokens[i].clone()).collect();
            let encoded = self.encoder.encode_tokens(&batch)?.into_rows();
            for (&i, vector) in missing.iter().zip(encoded) {
                cache.insert(fingerprint, &tokens[i].ids, vector.clone());
                vectors[i] = Some(vector);
            }
        }
        Ok(vectors.into_iter().flatten().collect())
    }

    /// Answers `request` from its pieces already encoded (`query`, of `request.turns`):
    /// what [`Locator::locate`] does after encoding, so that a conversation kept across
    /// requests ([`crate::session::Conversation`]) answers as one query of all its turns.
    /// Its `encode_ms` is 0: the caller knows what it encoded.
    pub fn locate_encoded(
        &self,
        request: &LocateRequest,
        query: &EncodedQuery,
    ) -> Result<LocateResult, LocateError> {
        let mut warnings = Vec::new();
        if !query.unweighed.is_empty() {
            warnings.push(format!(
                "{}; what the query says is or is not in view ({}) was not used",
                self.calibration_unused
                    .as_deref()
                    .unwrap_or("the model has no calibration.json (fit one with vlloc calibrate)"),
                query.unweighed.join(", ")
            ));
        }
        for &turn in &query.unasked_answers {
            warnings.push(format!(
                "turn {} ({:?}) answers a question that was not asked; it adds no evidence",
                turn + 1,
                request.turns.get(turn).map_or("", String::as_str)
            ));
        }
        if query.parts.is_empty() {
            return Err(nothing_to_look_for());
        }
        if query.vectors.len() != query.parts.len() {
            return Err(LocateError::Invalid(format!(
                "{} pieces of evidence but {} text vectors",
                query.parts.len(),
                query.vectors.len()
            )));
        }
        let queries: Vec<&[f32]> = query.vectors.iter().map(Vec::as_slice).collect();
        let evidence: Vec<&Evidence> = query.parts.iter().map(|(e, _)| e).collect();
        let mut result = self.answer(request, &queries, &evidence)?;
        for (report, (evidence, tokens)) in result.turns.iter_mut().zip(&query.parts) {
            report.text = evidence.part.text.clone();
            report.part_of = evidence.turn;
            report.split = evidence.part.kind;
            report.polarity = evidence.polarity;
            report.tokens = tokens.untruncated_len;
            report.truncated = tokens.truncated;
        }
        result.truncated = result.turns.iter().any(|t| t.truncated);
        if request.suggest > 0 {
            let t = Instant::now();
            match self.suggest(request, &result)? {
                Ok(suggestions) => result.suggestions = suggestions,
                Err(why) => warnings.push(why),
            }
            result.timings.suggest_ms = ms(t);
        }
        warnings.append(&mut result.warnings);
        result.warnings = warnings;
        Ok(result)
    }

    /// Answers a query whose text is already encoded (`query` L2-normalised), as one
    /// description.
    pub fn locate_vector(
        &self,
        request: &LocateRequest,
        query: &[f32],
    ) -> Result<LocateResult, LocateError> {
        let whole = Evidence {
            turn: 0,
            part: crate::conversation::split::Part {
                text: request.description(),
                kind: PartKind::Whole,
                tokens: 0,
                clause_exceeds_context: false,
            },
            polarity: Polarity::For,
        };
        let mut result = self.answer(request, &[query], &[&whole])?;
        result.turns[0].text = request.description();
        Ok(result)
    }

    /// The `request.suggest` questions with the highest expected information gain over the
    /// answer's posterior ([`crate::conversation::asking`]), about what the building's
    /// annotation has (its objects' categories and room types) or, without one, the
    /// calibration's categories; nothing the query already names. `Err` says why there
    /// are none (no scan, no calibration).
    fn suggest(
        &self,
        request: &LocateRequest,
        result: &LocateResult,
    ) -> Result<Result<Vec<Suggestion>, String>, LocateError> {
        if request.suggest > MAX_SUGGESTIONS {
            return Err(LocateError::Invalid(format!(
                "at most {MAX_SUGGESTIONS} suggestions, not {}",
                request.suggest
            )));
        }
        let Some(scan) = &request.scan else {
            return Ok(Err(
                "suggestions need --scan: questions split one building's views".into(),
            ));
        };
        let Some(calibration) = self.calibration.as_deref() else {
            return Ok(Err(
                "suggestions need the model's calibration.json (vlloc calibrate)".into(),
            ));
        };
        let slice = &self.snapshot.scans[scan];
        let said = request.description();
        let questions = self.questions(scan, calibration, request.pooling)?;
        // Nor what a piece of its own already said is or is not there (a reply to a question
        // asked before, a structured answer): its phrase is the question's.
        let answered: Vec<&str> = result
            .turns
            .iter()
            .filter(|t| t.polarity != Polarity::For)
            .map(|t| t.text.as_str())
            .collect();
        let p: Vec<f64> = result
            .probabilities
            .iter()
            .map(|p| p.map_or(0.0, f64::from))
            .collect();
        // Over rooms when the rooms are what is in doubt; a view without one is its own.
        let rooms = result.ambiguous.then(|| room_of_each_view(&slice.scan));
        let mut out: Vec<Suggestion> =
            crate::conversation::asking::rank(&questions, &p, rooms.as_deref())
                .into_iter()
                .filter(|&(i, _, _)| !questions[i].is_named_in(&said))
                .filter(|&(i, _, _)| !answered.contains(&questions[i].phrase.as_str()))
                .map(|(i, gain_bits, p_yes)| Suggestion {
                    question: questions[i].text(),
                    category: questions[i].category.clone(),
                    phrase: questions[i].phrase.clone(),
                    gain_bits,
                    p_yes,
                })
                .collect();
        out.truncate(request.suggest);
        Ok(Ok(out))
    }

    /// The questions that can be asked about `scan` ([`asking::vocabulary`]) with their q
    /// over its views: computed on the first suggestion for the scan from the index's phrase
    /// vectors (encoding only the phrases it has none for), then kept for this snapshot.
    fn questions(
        &self,
        scan: &str,
        calibration: &Calibration,
        pooling: Pooling,
    ) -> Result<Arc<Vec<Question>>, LocateError> {
        let key = (scan.to_string(), pooling);
        if let Some(q) = self
            .questions
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(&key)
        {
            return Ok(Arc::clone(q));
        }
        let slice = &self.snapshot.scans[scan];
        let phrases = asking::phrases(&slice.scan, Some(calibration));
        let model = &self.snapshot.config.model;
        let stored = stored_phrase_vectors(&self.index, model, &phrases)?;
        let questions = building_questions(
            &self.encoder,
            slice,
            &phrases,
            calibration,
            pooling,
            &stored,
        )?;
        let questions = Arc::new(questions);
        self.questions
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(key, Arc::clone(&questions));
        Ok(questions)
    }

    /// The answer for one encoded vector per part (`queries`, L2-normalised), fused; the
    /// turn reports carry only their top views.
    fn answer(
        &self,
        request: &LocateRequest,
        queries: &[&[f32]],
        evidence: &[&Evidence],
    ) -> Result<LocateResult, LocateError> {
        if !(MIN_TEMPERATURE..=MAX_TEMPERATURE).contains(&request.temperature) {
            return Err(LocateError::Invalid(format!(
                "temperature must be from {MIN_TEMPERATURE} to {MAX_TEMPERATURE}, got {} (below, \
                 the distribution is already all on the best view; above, uniform to four digits)",
                request.temperature
            )));
        }
        let scale = self.snapshot.config.model.logit_scale / request.temperature;
        let scoring = self.scoring(evidence, scale)?;
        let (mut result, top_views) = match &request.scan {
            Some(scan) => self.locate_in_scan(scan, request, queries, &scoring)?,
            None => self.locate_everywhere(request, queries, &scoring)?,
        };
        result.turns = top_views
            .into_iter()
            .map(|top_view| TurnReport {
                text: String::new(),
                part_of: 0,
                split: PartKind::Whole,
                polarity: Polarity::For,
                tokens: 0,
                truncated: false,
                top_view,
            })
            .collect();
        result.ambiguous = fusion::ambiguous(result.rooms.iter().map(|r| r.probability));
        Ok(result)
    }

    /// How the pieces of evidence are scored: one description alone is the paper's softmax;
    /// anything else is fused, several descriptions at the calibrated turn temperature.
    fn scoring(&self, evidence: &[&Evidence], scale: f32) -> Result<Scoring, LocateError> {
        if let [only] = evidence
            && only.polarity == Polarity::For
        {
            return Ok(Scoring::Single { scale });
        }
        let pieces = evidence.iter().map(|e| (e.polarity, e.part.text.as_str()));
        let terms = evidence::terms(pieces, f64::from(scale), self.calibration.as_deref())
            .ok_or_else(|| {
                LocateError::Invalid(
                    "a phrase said to be absent needs the model's calibration.json".into(),
                )
            })?;
        Ok(Scoring::Fused(terms))
    }

    fn locate_in_scan(
        &self,
        scan: &str,
        request: &LocateRequest,
        queries: &[&[f32]],
        scoring: &Scoring,
    ) -> Result<(LocateResult, Vec<Option<ViewRef>>), LocateError> {
        let slice = self.snapshot.scans.get(scan).ok_or_else(|| {
            LocateError::Invalid(format!(
                "scan {scan} is not in the index (it has {})",
                self.snapshot.all_scans.join(", ")
            ))
        })?;
        let t1 = Instant::now();
        let per_part: Vec<Vec<Option<f32>>> = queries
            .iter()
            .map(|q| score_views(slice, q, request.pooling))
            .collect();
        let (scores, probs, by_probability, top_views) = match scoring {
            // One description: the f32 softmax, bit for bit. Its ranking is the scores' (the
            // probabilities' order, and still right where a low temperature underflows many
            // probabilities to the same 0).
            Scoring::Single { scale } => {
                let only = &per_part[0];
                let keys: Vec<f32> = only.iter().map(|s| s.unwrap_or(f32::NAN)).collect();
                (
                    only.clone(),
                    probabilities(only, *scale),
                    ranked(&keys),
                    vec![best_view(only)],
                )
            }
            Scoring::Fused(terms) => {
                let log_likelihoods = evidence::log_likelihoods(&per_part, terms, &slice.scan);
                let log_p = fusion::log_posterior(&log_likelihoods);
                (
                    mean_scores(&per_part, terms),
                    fusion::probabilities(&log_p),
                    fusion::ranked_by_log_probability(&log_p),
                    log_likelihoods.iter().map(|l| best_view(l)).collect(),
                )
            }
        };
        let search_ms = ms(t1);
        let t2 = Instant::now();
        let reranked = rerank(&probs, &slice.distances, &request.rerank)?;
        let ranking = if request.rerank == RerankMode::None {
            by_probability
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
            .map(|(r, &v)| hit(r, scan, scan_data, v, scores[v], probs[v]))
            .collect();
        let top_views = top_views
            .into_iter()
            .map(|best| {
                best.map(|v| ViewRef {
                    scan: scan.to_string(),
                    view: scan_data.views[v].id.clone(),
                })
            })
            .collect();
        let ranked_views: Vec<(&str, &Scan, usize, f64)> = order
            .iter()
            .map(|&v| (scan, scan_data, v, f64::from(probs[v])))
            .collect();
        let rooms = rooms_of(&ranked_views);
        let rerank_ms = ms(t2);
        let result = LocateResult {
            results,
            probabilities: scores
                .iter()
                .zip(&probs)
                .map(|(s, p)| s.map(|_| *p))
                .collect(),
            order,
            truncated: false,
            turns: Vec::new(),
            rooms,
            ambiguous: false,
            views_without_vectors: scores.iter().filter(|s| s.is_none()).count(),
            timings: Timings {
                encode_ms: 0.0,
                search_ms,
                rerank_ms,
                suggest_ms: 0.0,
            },
            generation: self.snapshot.generation,
            warnings: Vec::new(),
            suggestions: Vec::new(),
        };
        Ok((result, top_views))
    }

    fn locate_everywhere(
        &self,
        request: &LocateRequest,
        queries: &[&[f32]],
        scoring: &Scoring,
    ) -> Result<(LocateResult, Vec<Option<ViewRef>>), LocateError> {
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
        let t1 = Instant::now();
        let (hits, top_views) = match scoring {
            Scoring::Single { scale } => (
                self.search_one(request, queries[0], k, *scale, &mut warnings),
                Vec::new(),
            ),
            Scoring::Fused(terms) => {
                if self.approx && k < total {
                    warnings.push(
                        "--approx: a query of several parts is fused over every view; searched \
                         exactly"
                            .into(),
                    );
                }
                self.search_fused(request, queries, k, terms)
            }
        };
        let search_ms = ms(t1);
        // One description: its top view is the best hit (no reranking across scans).
        let top_views = if matches!(scoring, Scoring::Single { .. }) {
            vec![hits.first().map(|(h, _)| ViewRef {
                scan: h.scan.clone(),
                view: h.view.clone(),
            })]
        } else {
            top_views
        };
        let ranked_views: Vec<(&str, &Scan, usize, f64)> = hits
            .iter()
            .map(|(h, p)| {
                let scan = &self.snapshot.scans[&h.scan].scan;
                (h.scan.as_str(), scan, h.index, *p)
            })
            .collect();
        let rooms = rooms_of(&ranked_views);
        let result = LocateResult {
            results: hits.into_iter().map(|(h, _)| h).collect(),
            probabilities: Vec::new(),
            order: Vec::new(),
            truncated: false,
            turns: Vec::new(),
            rooms,
            ambiguous: false,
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
                suggest_ms: 0.0,
            },
            generation: self.snapshot.generation,
            warnings,
            suggestions: Vec::new(),
        };
        Ok((result, top_views))
    }

    /// The `k` best views of every scan for one query vector, exactly or through the HNSW
    /// graph, each with its probability in f64 (for room sums).
    fn search_one(
        &self,
        request: &LocateRequest,
        query: &[f32],
        k: usize,
        scale: f32,
        warnings: &mut Vec<String>,
    ) -> Vec<(Hit, f64)> {
        let total = self.snapshot.views();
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
        hits.into_iter()
            .enumerate()
            .map(|(r, h)| {
                let scan = &self.snapshot.scans[&h.scan].scan;
                let probability = (h.score * scale - log_norm).exp();
                (
                    hit(r, &h.scan, scan, h.view, Some(h.score), probability),
                    f64::from(probability),
                )
            })
            .collect()
    }

    /// The `k` best views of every scan for several parts: fused per scan over its views,
    /// normalised over every view of the index, ranked by fused log-probability (ties: scan
    /// order, then view order); with each part's own top view.
    fn search_fused(
        &self,
        request: &LocateRequest,
        queries: &[&[f32]],
        k: usize,
        terms: &[Term],
    ) -> (Vec<(Hit, f64)>, Vec<Option<ViewRef>>) {
        // (unnormalised fused log-score, scan, view, mean cosine) of every view with a vector.
        let mut fused: Vec<(f64, usize, usize, f32)> = Vec::new();
        let mut part_best: Vec<Option<(f64, usize, usize)>> = vec![None; queries.len()];
        let scans: Vec<(&String, _)> = self.snapshot.scans.iter().collect();
        for (si, (_, slice)) in scans.iter().enumerate() {
            let per_part: Vec<Vec<Option<f32>>> = queries
                .iter()
                .map(|q| score_views(slice, q, request.pooling))
                .collect();
            let log_likelihoods = evidence::log_likelihoods(&per_part, terms, &slice.scan);
            for (best, part) in part_best.iter_mut().zip(&log_likelihoods) {
                if let Some(v) = best_view(part) {
                    let l = part[v].unwrap_or(f64::NAN);
                    if best.is_none_or(|(b, _, _)| l > b) {
                        *best = Some((l, si, v));
                    }
                }
            }
            let means = mean_scores(&per_part, terms);
            for (v, mean) in means.iter().enumerate() {
                let log_score: Option<f64> = log_likelihoods.iter().map(|l| l[v]).sum();
                if let (Some(l), Some(m)) = (log_score, mean) {
                    fused.push((l, si, v, *m));
                }
            }
        }
        let log_z = fusion::log_sum_exp(fused.iter().map(|f| f.0));
        fused.sort_by(|a, b| b.0.total_cmp(&a.0).then((a.1, a.2).cmp(&(b.1, b.2))));
        fused.truncate(k);
        let hits = fused
            .into_iter()
            .enumerate()
            .map(|(r, (l, si, v, mean))| {
                let (name, slice) = scans[si];
                let p = (l - log_z).exp();
                (hit(r, name, &slice.scan, v, Some(mean), p as f32), p)
            })
            .collect();
        let top_views = part_best
            .into_iter()
            .map(|b| {
                b.map(|(_, si, v)| ViewRef {
                    scan: scans[si].0.clone(),
                    view: scans[si].1.scan.views[v].id.clone(),
                })
            })
            .collect();
        (hits, top_views)
    }
}

/// How a query's pieces of evidence are scored.
enum Scoring {
    /// One description: the paper's f32 softmax at this scale, bit for bit.
    Single {
        /// λ = logit_scale / T.
        scale: f32,
    },
    /// Anything else: the pieces' log-likelihoods summed (one term per part, in order).
    Fused(Vec<Term>),
}

/// Refuses a query without turns, with more than [`MAX_TURNS`], or with a blank one.
pub fn check_turns(turns: &[String]) -> Result<(), LocateError> {
    if turns.is_empty() {
        return Err(LocateError::Invalid(
            "the query has no turns: say what you see".into(),
        ));
    }
    if turns.len() > MAX_TURNS {
        return Err(LocateError::Invalid(format!(
            "a query of {} turns is over the limit of {MAX_TURNS}",
            turns.len()
        )));
    }
    match turns.iter().position(|t| t.trim().is_empty()) {
        Some(_) if turns.len() == 1 => Err(LocateError::Invalid(
            "the description is empty: say what you see".into(),
        )),
        Some(i) => Err(LocateError::Invalid(format!(
            "turn {} of {} is empty: say what you see",
            i + 1,
            turns.len()
        ))),
        None => Ok(()),
    }
}

/// The `rank`-th (0-based) hit: view `v` of `scan`.
fn hit(rank: usize, scan_id: &str, scan: &Scan, v: usize, score: Option<f32>, p: f32) -> Hit {
    let view = &scan.views[v];
    Hit {
        rank: rank + 1,
        scan: scan_id.to_string(),
        view: view.id.clone(),
        index: v,
        region: view.region.map(|g| scan.regions[g].name().to_string()),
        score: score.unwrap_or(f32::NAN),
        probability: p,
        position: view.position,
    }
}

/// The view with the highest value (the first of equals), None when no view has one.
fn best_view<T: Copy + PartialOrd>(values: &[Option<T>]) -> Option<usize> {
    let mut best: Option<(usize, T)> = None;
    for (v, s) in values.iter().enumerate() {
        if let Some(s) = *s
            && best.is_none_or(|(_, b)| s > b)
        {
            best = Some((v, s));
        }
    }
    best.map(|(v, _)| v)
}

/// The mean cosine per view of the parts that describe the place (of every part when none
/// does: a query of only what is absent); None where a part has none.
fn mean_scores(per_part: &[Vec<Option<f32>>], terms: &[Term]) -> Vec<Option<f32>> {
    let describing: Vec<&Vec<Option<f32>>> = per_part
        .iter()
        .zip(terms)
        .filter(|(_, t)| matches!(t, Term::For { .. }))
        .map(|(p, _)| p)
        .collect();
    let parts: Vec<&Vec<Option<f32>>> = if describing.is_empty() {
        per_part.iter().collect()
    } else {
        describing
    };
    let views = per_part.first().map_or(0, Vec::len);
    (0..views)
        .map(|v| {
            // Every part scores the same views: a view without a vector has no score at all.
            if per_part.iter().any(|p| p[v].is_none()) {
                return None;
            }
            let sum: f64 = parts.iter().filter_map(|p| p[v].map(f64::from)).sum();
            Some((sum / parts.len() as f64) as f32)
        })
        .collect()
}

/// A room of an answer: a region of a scan, or a view that has none (its own room).
#[derive(Clone, PartialEq, Eq, Hash)]
enum RoomKey<'a> {
    Region(&'a str, usize),
    Alone(&'a str, usize),
}

/// The rooms of `ranked` (scan id, scan, view, probability) in the answer's order, best first.
fn rooms_of(ranked: &[(&str, &Scan, usize, f64)]) -> Vec<Room> {
    let keyed = ranked.iter().map(|&(id, scan, v, p)| {
        let key = match scan.views[v].region {
            Some(r) => RoomKey::Region(id, r),
            None => RoomKey::Alone(id, v),
        };
        (key, p)
    });
    fusion::room_masses(keyed)
        .into_iter()
        .map(|mass| {
            let (id, scan, v, _) = ranked[mass.best];
            let region = scan.views[v].region.map(|r| &scan.regions[r]);
            Room {
                scan: id.to_string(),
                region: region.map(|r| r.index),
                room_type: region.map(|r| r.name().to_string()),
                level: region.and_then(|r| r.level),
                probability: mass.probability,
                best_view: scan.views[v].id.clone(),
            }
        })
        .collect()
}

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}

/// A query's turns as the pieces of evidence that are encoded, each with its tokens
/// ([`evidence::read_turns`]: negation read, long text split to fit the context).
#[derive(Debug, Clone)]
pub struct ReadQuery {
    /// Every piece with its tokens, in order.
    pub parts: Vec<(Evidence, Tokens)>,
    /// Turns that are a bare "no" to a question not asked here: no evidence.
    pub unasked_answers: Vec<usize>,
}

impl ReadQuery {
    /// Without a calibration (`calibrated` false), leaves out the pieces only a calibration
    /// can weigh (what is said to be or not to be in view) and returns their texts.
    pub fn keep_weighable(&mut self, calibrated: bool) -> Vec<String> {
        if calibrated {
            return Vec::new();
        }
        let (kept, left): (Vec<_>, Vec<_>) = std::mem::take(&mut self.parts)
            .into_iter()
            .partition(|(e, _)| e.polarity == Polarity::For);
        self.parts = kept;
        left.into_iter().map(|(e, _)| e.part.text).collect()
    }

    /// Refuses a query left with nothing to encode.
    pub fn check_not_empty(&self) -> Result<(), LocateError> {
        if self.parts.is_empty() {
            return Err(nothing_to_look_for());
        }
        Ok(())
    }
}

/// The refusal of a query left with nothing to encode.
fn nothing_to_look_for() -> LocateError {
    LocateError::Invalid(
        "the query names nothing to look for: say what you see (what is not there counts \
         too: \"there is no window\")"
            .into(),
    )
}

/// A query's pieces of evidence read and encoded: what [`Locator::locate_encoded`] fuses.
/// [`Locator::locate`] makes one for a whole query; a [`crate::session::Conversation`]
/// keeps one per turn and joins them, so that a new turn encodes only its own text.
#[derive(Debug, Clone, Default)]
pub struct EncodedQuery {
    /// Every piece with its tokens, in order (as [`ReadQuery::parts`]).
    pub parts: Vec<(Evidence, Tokens)>,
    /// Each piece's text vector (L2-normalised), in the same order.
    pub vectors: Vec<Vec<f32>>,
    /// Turns that are a bare "no" to a question not asked here: no evidence.
    pub unasked_answers: Vec<usize>,
    /// The texts of pieces left out because only a calibration can weigh them.
    pub unweighed: Vec<String>,
}

impl EncodedQuery {
    /// Appends `other`'s pieces (of later turns) after these.
    pub fn append(&mut self, other: &EncodedQuery) {
        self.parts.extend(other.parts.iter().cloned());
        self.vectors.extend(other.vectors.iter().cloned());
        self.unasked_answers.extend(&other.unasked_answers);
        self.unweighed.extend(other.unweighed.iter().cloned());
    }
}

/// Reads a query's turns into evidence, at most [`MAX_PARTS`] pieces. `vlloc eval` reads
/// queries through this too, so that both read a conversation the same way.
pub fn read_turns(
    tokenizer: &crate::model::tokenize::ClipTokenizer,
    turns: &[String],
    asked: &[Option<String>],
    negation: NegationMode,
) -> Result<ReadQuery, LocateError> {
    let context = tokenizer.context_length();
    // A turn the tokenizer refuses (too long, untokenizable) is an error naming it.
    for turn in turns {
        tokenizer.encode(turn)?;
    }
    let count = |t: &str| {
        tokenizer
            .encode(t)
            .map_or(usize::MAX, |t| t.untruncated_len)
    };
    let read = evidence::read_turns(turns, asked, negation, context, count);
    if read.evidence.len() > MAX_PARTS {
        return Err(LocateError::Invalid(format!(
            "the query splits into more than {MAX_PARTS} parts of {context} tokens: say it in \
             fewer words"
        )));
    }
    let parts = read
        .evidence
        .into_iter()
        .map(|e| tokenizer.encode(&e.part.text).map(|t| (e, t)))
        .collect::<Result<_, _>>()?;
    Ok(ReadQuery {
        parts,
        unasked_answers: read.unasked_answers,
    })
}

/// The conversation calibration beside the model (`calibration.json`, written by `vlloc
/// calibrate`), checked for sane values; `None` when there is none.
fn read_calibration(model: &ModelDir) -> Result<Option<Calibration>, LocateError> {
    let path = model.file(CALIBRATION_FILE);
    if !path.exists() {
        return Ok(None);
    }
    let calibration: Calibration = crate::model::read_json(&path)?;
    calibration
        .check()
        .map_err(|reason| ModelError::BadConfig { path, reason })?;
    Ok(Some(calibration))
}

/// The calibration beside `model` if it was fitted for the model of `fingerprint` (the
/// index's); else why one there is not used.
pub fn calibration_for(
    model: &ModelDir,
    fingerprint: &str,
) -> Result<(Option<Calibration>, Option<String>), LocateError> {
    match read_calibration(model)? {
        Some(c) if c.model_fingerprint == fingerprint => Ok((Some(c), None)),
        Some(c) => Ok((
            None,
            Some(format!(
                "{} was fitted for another model ({}), not this one ({fingerprint}); refit it \
                 with vlloc calibrate",
                model.file(CALIBRATION_FILE).display(),
                c.model_fingerprint
            )),
        )),
        None => Ok((None, None)),
    }
}

/// The questions about `slice`'s building, one per (category, phrase) of `phrases` (its
/// [`asking::phrases`]), each with its q over the views ([`Question::new`]). A phrase's
/// vector comes from `stored` (the index's phrase vectors, [`stored_phrase_vectors`]) when it
/// is there; the others are encoded, in batches.
pub fn building_questions(
    encoder: &TextEncoder,
    slice: &ScanSlice,
    phrases: &[(String, String)],
    calibration: &Calibration,
    pooling: Pooling,
    stored: &HashMap<String, Vec<f32>>,
) -> Result<Vec<Question>, ModelError> {
    let missing: Vec<String> = phrases
        .iter()
        .map(|(_, phrase)| phrase)
        .filter(|phrase| !stored.contains_key(*phrase))
        .cloned()
        .collect();
    let mut encoded = HashMap::new();
    if !missing.is_empty() {
        let (_, embeddings) = encoder.encode_texts(&missing)?;
        encoded.extend(
            missing
                .into_iter()
                .zip(embeddings.rows().map(<[f32]>::to_vec)),
        );
    }
    Ok(phrases
        .iter()
        .filter_map(|(name, phrase)| {
            let vector = stored.get(phrase).or_else(|| encoded.get(phrase))?;
            let cosines = score_views(slice, vector, pooling);
            Question::new(name, cosines, calibration, &slice.scan)
        })
        .collect())
}

/// The index's stored vectors of the phrases of `phrases` ((category, phrase), as
/// [`asking::phrases`] gives them), for the index's `model` (empty where `vlloc index` stored
/// none: an index from before them, or a merge given no model; a damaged row counts as none,
/// so its phrase is encoded).
pub fn stored_phrase_vectors(
    index: &Path,
    model: &crate::store::index_dir::ModelInfo,
    phrases: &[(String, String)],
) -> Result<HashMap<String, Vec<f32>>, StoreError> {
    let phrases: Vec<String> = phrases.iter().map(|(_, phrase)| phrase.clone()).collect();
    Ok(IndexReader::open(index)?.catalog().phrase_vectors(
        &model.fingerprint,
        model.dim,
        &phrases,
    )?)
}

/// Each view's room for the gain over rooms: its region, or a room of its own.
pub fn room_of_each_view(scan: &Scan) -> Vec<usize> {
    let regions = scan.regions.len();
    scan.views
        .iter()
        .enumerate()
        .map(|(v, view)| view.region.unwrap_or(regions + v))
        .collect()
}
