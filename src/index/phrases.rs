//! The question phrases of the buildings a run commits ("a mirror", "a kitchen": what
//! `locate --suggest` asks about), encoded with the index's text tower and stored with the
//! generation (`phrase_vectors` in schema.sql), so that a suggestion scores stored vectors
//! instead of running the text tower over a building's whole vocabulary.
//!
//! Derived data: phrases the index already holds are not encoded again, and a model whose
//! text tower cannot be used costs a warning, not the run (suggestions then encode the
//! phrases when first asked). Always on the CPU, where `locate` encodes, so that a stored
//! vector is the one a query would have computed.
use std::collections::BTreeSet;

use crate::conversation::asking;
use crate::conversation::calibration::Calibration;
use crate::dataset::Scan;
use crate::model::{EncoderOptions, ModelDir};
use crate::store::index_dir::Writer;

use super::IndexError;

/// The most phrases encoded per model run.
const PHRASE_BATCH: usize = 64;

/// The question phrases of the buildings of a run, gathered one building at a time (so a
/// merge need not keep its buildings). The vocabulary is [`asking::vocabulary`]: a building's
/// annotated categories and room types, or, for one without annotation, the categories of
/// the model's conversation calibration if it has one fitted for it.
pub(crate) struct Phrases {
    calibration: Option<Calibration>,
    phrases: BTreeSet<String>,
}

impl Phrases {
    /// None yet, for buildings indexed with `model` (of `fingerprint`).
    pub(crate) fn new(model: &ModelDir, fingerprint: &str) -> Phrases {
        let calibration = match crate::locate::calibration_for(model, fingerprint) {
            Ok((calibration, _)) => calibration,
            // A calibration that cannot be read only narrows what is precomputed; `locate`
            // reports it where it matters.
            Err(_) => None,
        };
        Phrases {
            calibration,
            phrases: BTreeSet::new(),
        }
    }

    /// Adds the phrases of `scan`'s questions.
    pub(crate) fn add(&mut self, scan: &Scan) {
        let of_scan = asking::phrases_of_buildings([scan], self.calibration.as_ref());
        self.phrases.extend(of_scan);
    }
}

/// Encodes those of `phrases` that `writer`'s index holds no vector of and adds them to the
/// generation; returns how many. A text tower that cannot be used is a warning in
/// `warnings`.
pub(crate) fn add_missing(
    writer: &mut Writer,
    model: &ModelDir,
    phrases: &Phrases,
    threads: usize,
    warnings: &mut Vec<String>,
) -> Result<usize, IndexError> {
    match encode_missing(writer, model, phrases, threads) {
        Err(IndexError::Model(e)) => {
            warnings.push(format!(
                "the question phrases were not encoded ({e}); `locate --suggest` encodes them \
                 when it first asks about a building"
            ));
            Ok(0)
        }
        done => done,
    }
}

fn encode_missing(
    writer: &mut Writer,
    model: &ModelDir,
    phrases: &Phrases,
    threads: usize,
) -> Result<usize, IndexError> {
    let all: Vec<String> = phrases.phrases.iter().cloned().collect();
    let missing = writer.phrases_without_vectors(&all)?;
    if missing.is_empty() {
        return Ok(0);
    }
    let encoder = model.text_encoder(&EncoderOptions {
        intra_threads: threads.max(1),
        max_batch: PHRASE_BATCH,
        ..EncoderOptions::default()
    })?;
    for chunk in missing.chunks(PHRASE_BATCH) {
        let (_, embeddings) = encoder.encode_texts(chunk)?;
        writer.add_phrase_vectors(
            chunk
                .iter()
                .cloned()
                .zip(embeddings.rows().map(<[f32]>::to_vec)),
        )?;
    }
    Ok(missing.len())
}
