//! Fitting a model's conversation calibration on synthetic validation buildings: `vlloc
//! calibrate` runs [`calibrate`] and writes the result beside the model.
//!
//! What is fitted, and why these estimators, is in [`crate::conversation::calibration`].
//! Here is where the data comes from:
//!
//! - **Visibility pairs**: for every building of the index that `facts.jsonl` describes,
//!   every category named anywhere in it (the object names and mpcat40 categories its
//!   panoramas draw, and its room types), phrased as a person's negation is read ("there is no
//!   piano" → "a piano", through [`crate::conversation::negation::read`], so that the phrase
//!   fitted is the phrase scored), against every view with a vector: the phrase's score
//!   (max over the view's crops, as locate pools) and whether the renderer drew it there (for
//!   a room type: whether the view is in a room of that type). Only a building's own
//!   categories: a person denies what might be there, not what the building has none of.
//! - **Dialogue examples**: every query of the queries file with more than one description
//!   to fuse (dialogues; negation is left out: the temperature is for descriptions), read
//!   as locate reads it, scored against every view of its scan.
//!
//! The buildings must not be the ones quality is measured on (the demo model's are `vlloc
//! synth --seed 1000`, its validation set; held-out figures use `--seed 2000`).
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use crate::conversation::annotation::placements;
use crate::conversation::calibration::{
    CALIBRATION_FORMAT, Calibration, FittedOn, FusedExample, MIN_PAIRS_PER_CLASS, Pair, Placement,
    Visibility, base_rate_log_loss, fit_logistic, fit_turn_temperature, log_loss,
    mean_log_likelihood,
};
use crate::conversation::evidence::{NegationMode, Polarity};
use crate::dataset::DatasetError;
use crate::dataset::facts::read_facts;
use crate::dataset::queries::read_queries;
use crate::locate::{LocateError, open_index_model, read_turns};
use crate::model::{EncoderOptions, ModelError, TextEncoder};
use crate::search::{Pooling, score_views};
use crate::store::StoreError;
use crate::store::index_dir::{IndexReader, Snapshot};

/// What to fit on.
#[derive(Debug, Clone)]
pub struct CalibrateRun {
    /// An index of the validation buildings.
    pub index: PathBuf,
    /// Their `facts.jsonl`.
    pub facts: PathBuf,
    /// Their queries (the dialogues fit the temperature).
    pub queries: PathBuf,
    /// The model (default: the index's).
    pub model: Option<PathBuf>,
    /// ONNX Runtime threads.
    pub threads: usize,
}

/// Why calibration failed.
#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    /// A data file.
    #[error(transparent)]
    Data(#[from] DatasetError),
    /// The index.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The model.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// Opening the model or reading a query.
    #[error(transparent)]
    Locate(#[from] LocateError),
    /// Not enough to fit on.
    #[error("{0}")]
    Insufficient(String),
}

/// The calibration and the model it is for.
#[derive(Debug)]
pub struct Calibrated {
    /// The fitted calibration.
    pub calibration: Calibration,
    /// The model's directory (where `calibration.json` belongs by default).
    pub model_dir: PathBuf,
    /// The log-loss of a shared curve of the annotation alone (the phrase's score left out)
    /// over the annotated pairs: what the building's annotation tells without the model, to
    /// read beside the curves that use the score. Not part of `calibration.json`; None
    /// without annotated objects.
    pub annotation_alone_log_loss: Option<f64>,
    /// What the fit could not use: annotated buildings stored without their lines of sight
    /// or object sizes (an index from before schema 5), whose curves' weights for them are
    /// then fitted on nothing.
    pub warnings: Vec<String>,
}

/// Fits a calibration (see the module docs).
pub fn calibrate(run: &CalibrateRun) -> Result<Calibrated, CalibrateError> {
    let reader = IndexReader::open(&run.index)?;
    let snapshot = reader.snapshot(None)?;
    let model = open_index_model(&snapshot, &run.index, run.model.as_deref())?;
    let encoder = model.text_encoder(&EncoderOptions {
        intra_threads: run.threads.max(1),
        ..EncoderOptions::default()
    })?;
    let logit_scale = f64::from(snapshot.config.model.logit_scale);

    let pairs = visibility_pairs(&snapshot, &encoder, &run.facts)?;
    let visibility = fit_visibility(&pairs.plain, false).ok_or_else(|| {
        CalibrateError::Insufficient(format!(
            "{}: no category is both visible and not visible in the views of {} (are they the \
             same buildings?)",
            run.facts.display(),
            run.index.display()
        ))
    })?;
    let annotated = fit_visibility(&pairs.annotated, true);
    let all: Vec<Pair> = pairs.plain.values().flatten().copied().collect();
    let all_annotated: Vec<Pair> = pairs.annotated.values().flatten().copied().collect();
    let examples = dialogue_examples(&snapshot, &encoder, &run.queries)?;
    let turn_temperature = fit_turn_temperature(&examples, logit_scale);
    let calibration = Calibration {
        format: CALIBRATION_FORMAT,
        model_fingerprint: snapshot.config.model.fingerprint.clone(),
        turn_temperature,
        fitted_on: FittedOn {
            data: format!("{} with {}", run.index.display(), run.facts.display()),
            views: pairs.views,
            dialogues: examples.len(),
            dialogue_log_likelihood: [
                mean_log_likelihood(&examples, logit_scale, 1.0),
                mean_log_likelihood(&examples, logit_scale, turn_temperature),
            ],
            pairs: all.len(),
            visibility_log_loss: log_loss(&visibility.shared, &all),
            visibility_base_log_loss: base_rate_log_loss(&all),
            annotated_log_loss: annotated
                .as_ref()
                .map(|a| log_loss(&a.shared, &all_annotated)),
        },
        visibility,
        annotated,
    };
    Ok(Calibrated {
        calibration,
        model_dir: model.path().to_path_buf(),
        annotation_alone_log_loss: annotation_alone_log_loss(&all_annotated),
        warnings: missing_annotation(&snapshot),
    })
}

/// A warning per annotated building of `snapshot` stored without lines of sight or sizes.
fn missing_annotation(snapshot: &Snapshot) -> Vec<String> {
    snapshot
        .scans
        .iter()
        .filter_map(|(id, slice)| {
            let missing = slice.scan.missing_visibility_data()?;
            Some(format!(
                "scan {id} has annotated objects but {missing}: the curves' weights for them \
                 are fitted without it (re-index it with this vlloc)"
            ))
        })
        .collect()
}

/// The log-loss of the shared curve fitted to `pairs` with every score set to 0: the
/// annotation's features alone ([`Calibrated::annotation_alone_log_loss`]).
fn annotation_alone_log_loss(pairs: &[Pair]) -> Option<f64> {
    let blind: Vec<Pair> = pairs.iter().map(|p| Pair { score: 0.0, ..*p }).collect();
    fit_logistic(&blind, true).map(|curve| log_loss(&curve, &blind))
}

/// The shared curve over every category's pairs and one per category with enough of each
/// kind; `None` when no pairs have both kinds.
fn fit_visibility(pairs: &PairsByCategory, with_annotation: bool) -> Option<Visibility> {
    let all: Vec<Pair> = pairs.values().flatten().copied().collect();
    let shared = fit_logistic(&all, with_annotation)?;
    let categories = pairs
        .iter()
        .filter(|(_, pairs)| {
            let visible = pairs.iter().filter(|p| p.visible).count();
            visible >= MIN_PAIRS_PER_CLASS && pairs.len() - visible >= MIN_PAIRS_PER_CLASS
        })
        .filter_map(|(c, pairs)| {
            fit_logistic(pairs, with_annotation).map(|curve| (c.clone(), curve))
        })
        .collect();
    Some(Visibility { shared, categories })
}

/// Fitting pairs per category name.
type PairsByCategory = BTreeMap<String, Vec<Pair>>;

/// The fitting pairs of the validation buildings.
struct VisibilityPairs {
    /// Every building's, without the annotation.
    plain: PairsByCategory,
    /// The buildings with annotated objects', with it.
    annotated: PairsByCategory,
    /// The views they cover.
    views: usize,
}

/// The visibility pairs of the views `facts.jsonl` describes.
fn visibility_pairs(
    snapshot: &Snapshot,
    encoder: &TextEncoder,
    facts_path: &Path,
) -> Result<VisibilityPairs, CalibrateError> {
    let facts = read_facts(facts_path)?;
    // Per scan: each view index with a vector -> the names it shows.
    let mut shown: BTreeMap<&str, Vec<(usize, BTreeSet<&str>)>> = BTreeMap::new();
    for f in &facts {
        let Some(slice) = snapshot.scans.get(&f.scan) else {
            continue;
        };
        let Some(v) = slice.scan.view_index(&f.view) else {
            continue;
        };
        if slice.rows[v].is_empty() {
            continue;
        }
        let names: BTreeSet<&str> = f
            .objects
            .iter()
            .chain(&f.visible)
            .map(String::as_str)
            .chain([f.room_type.as_str()])
            .collect();
        shown.entry(f.scan.as_str()).or_default().push((v, names));
    }
    let views = shown.values().map(Vec::len).sum();
    if views == 0 {
        return Err(CalibrateError::Insufficient(format!(
            "{}: none of its views is a view with a vector in the index",
            facts_path.display()
        )));
    }
    let names: BTreeSet<&str> = shown
        .values()
        .flatten()
        .flat_map(|(_, n)| n.iter().copied())
        .collect();
    let phrases: Vec<String> = names
        .iter()
        .map(|n| crate::conversation::evidence::phrase_of(n))
        .collect();
    let vectors = encode(encoder, &phrases)?;
    let vector_of: HashMap<&str, &[f32]> = names
        .iter()
        .copied()
        .zip(vectors.iter().map(Vec::as_slice))
        .collect();
    let (mut plain, mut annotated) = (PairsByCategory::new(), PairsByCategory::new());
    for (scan, scan_views) in &shown {
        let slice = &snapshot.scans[*scan];
        let in_building: BTreeSet<&str> = scan_views
            .iter()
            .flat_map(|(_, n)| n.iter().copied())
            .collect();
        for name in in_building {
            let scores = score_views(slice, vector_of[name], Pooling::Max);
            let placed = placements(&slice.scan, &crate::conversation::evidence::phrase_of(name));
            for (v, names) in scan_views {
                let Some(s) = scores[*v] else { continue };
                let pair = |at| Pair {
                    score: f64::from(s),
                    at,
                    visible: names.contains(name),
                };
                plain
                    .entry(name.to_string())
                    .or_default()
                    .push(pair(Placement::OUTSIDE));
                if let Some(placed) = &placed {
                    annotated
                        .entry(name.to_string())
                        .or_default()
                        .push(pair(placed[*v]));
                }
            }
        }
    }
    Ok(VisibilityPairs {
        plain,
        annotated,
        views,
    })
}

/// The queries with several descriptions to fuse, as fit examples over their scan's views.
fn dialogue_examples(
    snapshot: &Snapshot,
    encoder: &TextEncoder,
    queries_path: &Path,
) -> Result<Vec<FusedExample>, CalibrateError> {
    let queries = read_queries(queries_path)?;
    let mut examples = Vec::new();
    for q in &queries {
        let Some(slice) = snapshot.scans.get(&q.scan) else {
            continue;
        };
        let Some(target) = slice.scan.view_index(&q.view) else {
            continue;
        };
        if slice.rows[target].is_empty() {
            continue;
        }
        let read = read_turns(encoder.tokenizer(), &q.turns, &[], NegationMode::Read)
            .map_err(|e| LocateError::Invalid(format!("query {}: {e}", q.id)))?;
        if read
            .parts
            .iter()
            .any(|(e, _)| e.polarity == Polarity::Against)
        {
            continue;
        }
        if read.parts.len() < 2 {
            continue;
        }
        let texts: Vec<String> = read.parts.into_iter().map(|(e, _)| e.part.text).collect();
        let vectors = encode(encoder, &texts)?;
        let per_part: Vec<Vec<Option<f32>>> = vectors
            .iter()
            .map(|v| score_views(slice, v, Pooling::Max))
            .collect();
        let candidates: Vec<usize> = (0..slice.rows.len())
            .filter(|&v| per_part[0][v].is_some())
            .collect();
        let Some(target) = candidates.iter().position(|&v| v == target) else {
            continue;
        };
        examples.push(FusedExample {
            scores: per_part
                .iter()
                .map(|p| candidates.iter().map(|&v| p[v].unwrap_or(0.0)).collect())
                .collect(),
            target,
        });
    }
    Ok(examples)
}

/// Text vectors of `texts`, in order.
fn encode(encoder: &TextEncoder, texts: &[String]) -> Result<Vec<Vec<f32>>, CalibrateError> {
    let (_, embeddings) = encoder.encode_texts(texts)?;
    Ok(embeddings.rows().map(<[f32]>::to_vec).collect())
}
