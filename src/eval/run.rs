//! Running an evaluation over an index: read queries, encode them in batches, score each
//! against its scan, apply the protocol and every rerank mode, aggregate. Returns an
//! [`EvalReport`]; `vlloc eval` prints it.
//!
//! The queries come from a query file ([`QueryFormat::Jsonl`], `queries.jsonl`) or from a
//! WAY/LED data file ([`QueryFormat::Way`], `{split}_data.json`, read by
//! [`crate::dataset::way::read_way`]): each episode becomes a query of kind dialogue whose
//! turns are the Observer's messages, fused like any dialogue. The episode's
//! `finalLocation.floor` is not used for scoring (the target view fixes its level).
use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::Serialize;

use super::ask::{AskReport, Person, Simulation};
use super::{
    Breakdown, EvalError, EvalOptions, Metrics, Protocol, QueryOutcome, ScanData, Scores, evaluate,
    random_expectation,
};
use crate::conversation::evidence::{NegationMode, Polarity};
use crate::dataset::DatasetError;
use crate::dataset::queries::{MAX_TEXT_CHARS, Query, QueryKind, read_queries};
use crate::dataset::way::read_way;
use crate::locate::{LocateError, calibration_for, open_index_model};
use crate::model::{EncoderOptions, ModelError};
use crate::rerank::RerankMode;
use crate::search::{Pooling, score_views};
use crate::store::StoreError;
use crate::store::index_dir::IndexReader;

/// The format of the query file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum QueryFormat {
    /// vlloc's query files, JSON Lines ([`crate::dataset::queries`]).
    #[default]
    Jsonl,
    /// A WAY/LED data file, `{split}_data.json` ([`crate::dataset::way`]).
    Way,
}

impl fmt::Display for QueryFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            QueryFormat::Jsonl => "jsonl",
            QueryFormat::Way => "way",
        })
    }
}

/// A query format name that is neither `jsonl` nor `way`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "unknown query format {0:?}: expected `jsonl` (vlloc query files) or `way` (WAY/LED {{split}}_data.json)"
)]
pub struct ParseQueryFormatError(pub String);

impl FromStr for QueryFormat {
    type Err = ParseQueryFormatError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim() {
            "jsonl" => Ok(QueryFormat::Jsonl),
            "way" => Ok(QueryFormat::Way),
            other => Err(ParseQueryFormatError(other.to_string())),
        }
    }
}

/// The episodes of a WAY/LED data file as dialogue queries (turns: the Observer's messages),
/// with the number of empty Observer messages left out. An episode of more turns, or a turn
/// of more characters, than a query may have is an error naming the file and the episode.
pub fn read_way_queries(path: &Path) -> Result<(Vec<Query>, usize), DatasetError> {
    let episodes = read_way(path)?;
    let malformed = |problem: String| DatasetError::Malformed {
        path: path.to_path_buf(),
        problem,
    };
    let mut dropped = 0;
    let mut queries = Vec::with_capacity(episodes.len());
    for (i, e) in episodes.into_iter().enumerate() {
        if e.turns.len() > crate::locate::MAX_TURNS {
            return Err(malformed(format!(
                "episode {i} (episodeId {:?}): {} Observer messages, over the limit of {} turns of a query",
                e.id,
                e.turns.len(),
                crate::locate::MAX_TURNS
            )));
        }
        if let Some((t, chars)) = e
            .turns
            .iter()
            .map(|t| t.chars().count())
            .enumerate()
            .find(|&(_, chars)| chars > MAX_TEXT_CHARS)
        {
            return Err(malformed(format!(
                "episode {i} (episodeId {:?}): Observer message {} has {chars} characters, over the limit of {MAX_TEXT_CHARS}",
                e.id,
                t + 1
            )));
        }
        dropped += e.empty_turns_dropped;
        queries.push(Query {
            id: e.id,
            scan: e.scan,
            view: e.view,
            kind: QueryKind::Dialogue,
            turns: e.turns,
            negated: None,
        });
    }
    Ok((queries, dropped))
}

/// Settings of one evaluation.
#[derive(Debug, Clone)]
pub struct EvalRun {
    /// Index directory.
    pub index: PathBuf,
    /// Query file (JSON Lines, or a WAY/LED data file: see `format`).
    pub queries: PathBuf,
    /// The query file's format.
    pub format: QueryFormat,
    /// Candidate protocol.
    pub protocol: Protocol,
    /// Seed of the `choices:N` draws.
    pub seed: u64,
    /// Rerank modes, reported side by side.
    pub modes: Vec<RerankMode>,
    /// Close threshold and top-k of per-query records.
    pub options: EvalOptions,
    /// Model directory (default: the index's).
    pub model: Option<PathBuf>,
    /// Texts per text-encoder batch.
    pub batch: usize,
    /// ONNX Runtime threads.
    pub threads: usize,
    /// Softmax temperature.
    pub temperature: f32,
    /// What is done with negation (`read`; `drop` and `literal` are the controls).
    pub negation: NegationMode,
    /// Only each query's first turn (the control for dialogues).
    pub first_turn_only: bool,
    /// `ask:K`'s facts: what the simulated person sees (default: `facts.jsonl` beside the
    /// queries).
    pub facts: Option<PathBuf>,
}

/// Why queries were left out.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Skipped {
    /// The query's scan is not in the index.
    pub unknown_scan: usize,
    /// The query's view is not a view of its scan.
    pub unknown_view: usize,
    /// The query's view has no vector (its panorama failed to index).
    pub view_without_vector: usize,
}

impl Skipped {
    /// All skipped queries.
    pub fn total(&self) -> usize {
        self.unknown_scan + self.unknown_view + self.view_without_vector
    }
}

/// One line of `--per-query`.
#[derive(Debug, Clone, Serialize)]
pub struct QueryRecord {
    /// Query id.
    pub id: String,
    /// Scan id.
    pub scan: String,
    /// Target view id.
    pub target: String,
    /// The query's kind: "single", "dialogue" or "negation".
    pub kind: QueryKind,
    /// Rerank mode.
    pub mode: String,
    /// Guessed view id.
    pub guess: String,
    /// 1-based rank of the target.
    pub rank: usize,
    /// Guess → target graph distance, metres (null: unreachable).
    pub distance: Option<f32>,
    /// Same room (null: the target has no region).
    pub same_room: Option<bool>,
    /// Room accuracy@1: the room with the most probability is the target's (null: the target
    /// has no region). The same under every mode.
    pub room_hit: Option<bool>,
    /// First views of the ranking.
    pub top: Vec<String>,
}

/// The whole result of an evaluation.
#[derive(Debug, Clone)]
pub struct EvalReport {
    /// The protocol.
    pub protocol: Protocol,
    /// Queries in the file.
    pub queries: usize,
    /// Queries left out, by reason.
    pub skipped: Skipped,
    /// The random baseline (exact expectations).
    pub random: Breakdown,
    /// Each rerank mode, in the order asked.
    pub modes: Vec<(RerankMode, Breakdown)>,
    /// Per-query records (every mode).
    pub records: Vec<QueryRecord>,
    /// Parts still cut to the model's context length after splitting (a single clause of
    /// more words than the context holds).
    pub truncated: usize,
    /// The query file's format.
    pub format: QueryFormat,
    /// WAY/LED files: empty Observer messages left out of their episodes' turns.
    pub empty_turns_dropped: usize,
    /// `ask:K`: the simulated conversations, turn by turn, with their controls.
    pub asking: Option<AskReport>,
}

/// Why an evaluation failed.
#[derive(Debug, thiserror::Error)]
pub enum EvalRunError {
    /// The query file.
    #[error(transparent)]
    Queries(#[from] DatasetError),
    /// The index.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The model.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// Opening the model.
    #[error(transparent)]
    Locate(#[from] LocateError),
    /// The protocol could not draw candidates.
    #[error("query {id}: {source}")]
    Protocol {
        /// The query.
        id: String,
        /// What went wrong.
        source: super::ProtocolError,
    },
    /// `ask:K` cannot run: what is missing.
    #[error("{0}")]
    Ask(String),
    /// The metrics.
    #[error("query {id}: {source}")]
    Eval {
        /// The query.
        id: String,
        /// What went wrong.
        source: EvalError,
    },
}

/// Progress callback: `done` of `total` queries encoded.
pub type OnProgress<'a> = &'a (dyn Fn(usize, usize) + Sync);

/// Runs an evaluation.
pub fn run(config: &EvalRun, progress: OnProgress) -> Result<EvalReport, EvalRunError> {
    let (queries, empty_turns_dropped) = match config.format {
        QueryFormat::Jsonl => (read_queries(&config.queries)?, 0),
        QueryFormat::Way => read_way_queries(&config.queries)?,
    };
    let reader = IndexReader::open(&config.index)?;
    let snapshot = reader.snapshot(None)?;
    let mut skipped = Skipped::default();
    // Resolve every query to (scan, target index) or a skip reason.
    let mut kept: Vec<(&Query, usize)> = Vec::new();
    for q in &queries {
        let Some(slice) = snapshot.scans.get(&q.scan) else {
            skipped.unknown_scan += 1;
            continue;
        };
        let Some(target) = slice.scan.view_index(&q.view) else {
            skipped.unknown_view += 1;
            continue;
        };
        if slice.rows[target].is_empty() {
            skipped.view_without_vector += 1;
            continue;
        }
        kept.push((q, target));
    }
    // ask:K: only the queries whose target the simulated person can stand at.
    let person = match config.protocol {
        Protocol::Ask { .. } => {
            let facts = facts_path(config)?;
            Some(Person::new(&crate::dataset::facts::read_facts(&facts)?))
        }
        _ => None,
    };
    let mut without_facts = 0;
    if let Some(person) = &person {
        kept.retain(|(q, _)| {
            let known = person.knows(&q.scan, &q.view);
            without_facts += usize::from(!known);
            known
        });
    }
    let mut report = EvalReport {
        protocol: config.protocol,
        queries: queries.len(),
        skipped,
        random: Breakdown::new(),
        modes: config
            .modes
            .iter()
            .map(|m| (*m, Breakdown::new()))
            .collect(),
        records: Vec::new(),
        truncated: 0,
        format: config.format,
        empty_turns_dropped,
        asking: None,
    };
    if kept.is_empty() {
        return Ok(report);
    }
    let model = open_index_model(&snapshot, &config.index, config.model.as_deref())?;
    let encoder = model.text_encoder(&EncoderOptions {
        intra_threads: config.threads.max(1),
        max_batch: config.batch.clamp(1, crate::index::MAX_BATCH),
        ..EncoderOptions::default()
    })?;
    let (calibration, unused) = calibration_for(&model, &snapshot.config.model.fingerprint)?;
    let mut simulation = match (config.protocol, person) {
        (Protocol::Ask { follow_ups }, Some(person)) => {
            let calibration = calibration.as_ref().ok_or_else(|| {
                EvalRunError::Ask(format!(
                    "--protocol {}: the questions and replies need the model's calibration.json ({})",
                    config.protocol,
                    unused.as_deref().unwrap_or("there is none: fit one with vlloc calibrate")
                ))
            })?;
            let mut s = Simulation::new(
                follow_ups,
                config.modes.first().copied().unwrap_or(RerankMode::None),
                &encoder,
                calibration,
                person,
                config.seed,
                config.options,
            );
            s.report.without_facts = without_facts;
            Some(s)
        }
        _ => None,
    };
    // Each query as the pieces of evidence its turns are encoded as, read the way `locate`
    // reads them (negation read; a turn that fits is one part, a longer one is split, not
    // truncated). Its posterior is the fused one: the softmax of the pieces' summed
    // log-likelihoods (see `conversation::evidence` and `conversation::fusion`).
    let mut parts: BTreeMap<&str, Vec<(Polarity, String)>> = BTreeMap::new();
    let mut over_context = 0;
    for (q, _) in &kept {
        let turns = if config.first_turn_only {
            &q.turns[..1]
        } else {
            &q.turns[..]
        };
        let in_query = |e: LocateError| {
            EvalRunError::Locate(LocateError::Invalid(format!("query {}: {e}", q.id)))
        };
        let mut read = crate::locate::read_turns(encoder.tokenizer(), turns, &[], config.negation)
            .map_err(in_query)?;
        over_context += read.parts.iter().filter(|(_, t)| t.truncated).count();
        // Without a calibration a phrase said to be absent cannot be weighed, as in locate.
        read.keep_weighable(calibration.is_some());
        read.check_not_empty().map_err(in_query)?;
        let pieces: Vec<(Polarity, String)> = read
            .parts
            .into_iter()
            .map(|(e, _)| (e.polarity, e.part.text))
            .collect();
        parts.insert(q.id.as_str(), pieces);
    }
    // Encode each distinct part once, in batches of similar token length (a batch is
    // padded to its longest member, so sorting by length wastes almost nothing).
    let mut distinct: Vec<&str> = parts
        .values()
        .flatten()
        .map(|(_, text)| text.as_str())
        .collect();
    distinct.sort_unstable();
    distinct.dedup();
    let mut tokenized: Vec<(&str, crate::model::Tokens)> = distinct
        .iter()
        .map(|t| encoder.tokenizer().encode(t).map(|tok| (*t, tok)))
        .collect::<Result<_, _>>()?;
    tokenized.sort_by_key(|(_, tok)| tok.ids.len());
    report.truncated = over_context;
    let mut vectors: BTreeMap<&str, Vec<f32>> = BTreeMap::new();
    let mut done = 0;
    for chunk in tokenized.chunks(config.batch.clamp(1, crate::index::MAX_BATCH)) {
        let tokens: Vec<crate::model::Tokens> = chunk.iter().map(|(_, t)| t.clone()).collect();
        let embeddings = encoder.encode_tokens(&tokens)?;
        for ((text, _), row) in chunk.iter().zip(embeddings.rows()) {
            vectors.insert(text, row.to_vec());
        }
        done += chunk.len();
        progress(done, tokenized.len());
    }
    let scale = snapshot.config.model.logit_scale / config.temperature;
    // Group by scan so each scan's data is prepared once.
    let mut by_scan: BTreeMap<&str, Vec<(&Query, usize)>> = BTreeMap::new();
    for (q, t) in kept {
        by_scan.entry(q.scan.as_str()).or_default().push((q, t));
    }
    for (scan_id, items) in by_scan {
        let slice = &snapshot.scans[scan_id];
        let regions: Vec<Option<usize>> = slice.scan.views.iter().map(|v| v.region).collect();
        let mut data =
            ScanData::new(&slice.distances, &regions).map_err(|source| EvalRunError::Eval {
                id: scan_id.into(),
                source,
            })?;
        let available: Vec<usize> = (0..slice.rows.len())
            .filter(|&v| !slice.rows[v].is_empty())
            .collect();
        if matches!(config.protocol, Protocol::All | Protocol::Ask { .. })
            && available.len() == slice.rows.len()
        {
            data.prepare(&config.modes)
                .map_err(|source| EvalRunError::Eval {
                    id: scan_id.into(),
                    source,
                })?;
        }
        for (q, target) in items {
            let fail = |source: EvalError| EvalRunError::Eval {
                id: q.id.clone(),
                source,
            };
            let pieces = &parts[q.id.as_str()];
            let part_cosines: Vec<Vec<Option<f32>>> = pieces
                .iter()
                .map(|(_, text)| score_views(slice, &vectors[text.as_str()], Pooling::Max))
                .collect();
            let candidates = config
                .protocol
                .candidates(config.seed, &q.id, target, &available)
                .map_err(|source| EvalRunError::Protocol {
                    id: q.id.clone(),
                    source,
                })?;
            let logits = query_logits(
                pieces,
                &part_cosines,
                &candidates,
                scale,
                calibration.as_ref(),
                &slice.scan,
            )
            .ok_or_else(|| {
                EvalRunError::Locate(LocateError::Invalid(format!(
                    "query {}: a phrase said to be absent needs the model's calibration",
                    q.id
                )))
            })?;
            let outcomes = evaluate(
                &data,
                &candidates,
                Scores::Logits(&logits),
                target,
                &config.modes,
                &config.options,
            )
            .map_err(fail)?;
            let expectation =
                random_expectation(&data, &candidates, target, &config.options).map_err(fail)?;
            report.random.add_expectation(scan_id, q.kind, &expectation);
            for ((mode, breakdown), outcome) in report.modes.iter_mut().zip(&outcomes) {
                breakdown.add(scan_id, q.kind, outcome);
                report.records.push(record(q, &slice.scan, *mode, outcome));
            }
            if let (Some(simulation), Some(first)) = (&mut simulation, outcomes.first()) {
                simulation.converse(
                    q,
                    slice,
                    &data,
                    &candidates,
                    target,
                    pieces,
                    &part_cosines,
                    scale,
                    (&logits, first),
                )?;
            }
        }
    }
    report.asking = simulation.map(|s| s.report);
    Ok(report)
}

/// `ask:K`'s facts file: `--facts`, or `facts.jsonl` beside the queries.
fn facts_path(config: &EvalRun) -> Result<PathBuf, EvalRunError> {
    if let Some(path) = &config.facts {
        return Ok(path.clone());
    }
    let beside = config
        .queries
        .parent()
        .unwrap_or(Path::new("."))
        .join("facts.jsonl");
    if beside.is_file() {
        Ok(beside)
    } else {
        Err(EvalRunError::Ask(format!(
            "--protocol {}: the simulated person answers from facts.jsonl, and there is none \
             beside {} (give one with --facts)",
            config.protocol,
            config.queries.display()
        )))
    }
}

/// The logits of the candidates: one description's are exactly its scaled cosines, as
/// before fusion existed; anything else is the pieces' summed log-likelihoods, several
/// descriptions at the calibrated turn temperature (as `locate` scores them).
pub(super) fn query_logits(
    pieces: &[(Polarity, String)],
    part_cosines: &[Vec<Option<f32>>],
    candidates: &[usize],
    scale: f32,
    calibration: Option<&crate::conversation::calibration::Calibration>,
    scan: &crate::dataset::Scan,
) -> Option<Vec<f32>> {
    if let [(Polarity::For, _)] = pieces {
        return Some(
            candidates
                .iter()
                .map(|&c| part_cosines[0][c].unwrap_or(f32::NAN) * scale)
                .collect(),
        );
    }
    let terms = crate::conversation::evidence::terms(
        pieces.iter().map(|(p, text)| (*p, text.as_str())),
        f64::from(scale),
        calibration,
    )?;
    let log_likelihoods =
        crate::conversation::evidence::log_likelihoods(part_cosines, &terms, scan);
    let logits = candidates
        .iter()
        .map(|&c| {
            let total: f64 = log_likelihoods
                .iter()
                .map(|l| l[c].unwrap_or(f64::NAN))
                .sum();
            total as f32
        })
        .collect();
    Some(logits)
}

fn record(
    q: &Query,
    scan: &crate::dataset::Scan,
    mode: RerankMode,
    o: &QueryOutcome,
) -> QueryRecord {
    let id = |v: usize| scan.views[v].id.clone();
    QueryRecord {
        id: q.id.clone(),
        scan: q.scan.clone(),
        target: q.view.clone(),
        kind: q.kind,
        mode: mode.to_string(),
        guess: id(o.guess),
        rank: o.rank,
        distance: o.distance,
        same_room: o.same_room,
        room_hit: o.room_hit,
        top: o.top.iter().map(|&v| id(v)).collect(),
    }
}

/// The metrics of a breakdown row, or of an empty one.
pub fn overall(b: &Breakdown) -> Option<Metrics> {
    b.overall.metrics()
}
