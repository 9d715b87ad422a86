//! Retrieval: score a query vector against a scan's views, turn scores into probabilities.
//!
//! Exact search reads the scan's contiguous slice of its memory-mapped segment (no copy):
//! one dot product per row, pooled per view when a view has several vectors (crops), then
//! `softmax(logit_scale * cosine)` over the views that have a vector. Views without a vector
//! get probability 0 and are reported by the caller. Ranking is by score, ties broken by
//! catalog order, so results are deterministic.
use std::cmp::Ordering;

use crate::store::index_dir::{ScanSlice, Snapshot};

pub mod exact;
pub mod hnsw;
pub mod lse;

pub use exact::{ScanHit, search_all_scans};

/// How the scores of a view's several vectors (crops) become one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Pooling {
    /// The best-matching crop: a description usually names what is in one direction.
    #[default]
    Max,
    /// The mean over crops (the score of the mean vector).
    Mean,
}

impl std::fmt::Display for Pooling {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Pooling::Max => "max",
            Pooling::Mean => "mean",
        })
    }
}

impl std::str::FromStr for Pooling {
    type Err = String;

    fn from_str(s: &str) -> Result<Pooling, String> {
        match s {
            "max" => Ok(Pooling::Max),
            "mean" => Ok(Pooling::Mean),
            _ => Err(format!("unknown pooling {s:?}: expected max or mean")),
        }
    }
}

/// Cosine similarity of `query` (L2-normalised) with every view of a scan, pooled over the
/// view's vectors; `None` for views without a vector.
pub fn score_views(slice: &ScanSlice, query: &[f32], pooling: Pooling) -> Vec<Option<f32>> {
    let total = slice.row_end;
    let mut dots = vec![0.0f32; total];
    slice.vectors.dot_rows(0, total, query, &mut dots);
    slice
        .rows
        .iter()
        .map(|r| {
            let crops = &dots[r.clone()];
            if crops.is_empty() {
                return None;
            }
            Some(pool(crops, pooling))
        })
        .collect()
}

/// One score from a view's crops (at least one).
pub(crate) fn pool(crops: &[f32], pooling: Pooling) -> f32 {
    match pooling {
        Pooling::Max => crops.iter().copied().fold(f32::NEG_INFINITY, f32::max),
        Pooling::Mean => crops.iter().sum::<f32>() / crops.len() as f32,
    }
}

/// `softmax(logit_scale * score)` over the `Some` entries; `None` entries get 0.
pub fn probabilities(scores: &[Option<f32>], logit_scale: f32) -> Vec<f32> {
    let max = scores
        .iter()
        .flatten()
        .map(|s| s * logit_scale)
        .fold(f32::NEG_INFINITY, f32::max);
    if !max.is_finite() {
        return vec![0.0; scores.len()];
    }
    let mut p: Vec<f32> = scores
        .iter()
        .map(|s| s.map_or(0.0, |s| (s * logit_scale - max).exp()))
        .collect();
    let sum: f32 = p.iter().sum();
    p.iter_mut().for_each(|x| *x /= sum);
    p
}

/// Indices of `values` sorted best first (descending), ties by index; NaN last.
pub fn ranked(values: &[f32]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| descending(values[a], values[b]).then(a.cmp(&b)));
    order
}

fn descending(a: f32, b: f32) -> Ordering {
    match (a.is_nan(), b.is_nan()) {
        (true, true) => Ordering::Equal,
        (true, false) => Ordering::Greater,
        (false, true) => Ordering::Less,
        _ => b.total_cmp(&a),
    }
}

/// A scan's probabilities for one query, with what produced them.
#[derive(Debug, Clone)]
pub struct ScanScores {
    /// Pooled cosine per view (None: no vector).
    pub scores: Vec<Option<f32>>,
    /// Softmax probabilities per view.
    pub probabilities: Vec<f32>,
}

/// Scores and probabilities of every view of one scan of a snapshot.
pub fn score_scan(
    snapshot: &Snapshot,
    scan: &str,
    query: &[f32],
    pooling: Pooling,
) -> Option<ScanScores> {
    let slice = snapshot.scans.get(scan)?;
    let scores = score_views(slice, query, pooling);
    let probabilities = probabilities(&scores, snapshot.config.model.logit_scale);
    Some(ScanScores {
        scores,
        probabilities,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn softmax_ignores_views_without_vectors() {
        let p = probabilities(&[Some(0.3), None, Some(0.2)], 100.0);
        assert_eq!(p[1], 0.0);
        assert!((p[0] + p[2] - 1.0).abs() < 1e-6);
        assert!((p[0] / p[2] - 10f32.exp()).abs() / 10f32.exp() < 1e-4);
        assert_eq!(probabilities(&[None, None], 100.0), vec![0.0, 0.0]);
    }

    #[test]
    fn ranking_is_deterministic_on_ties_and_nan() {
        assert_eq!(ranked(&[0.5, 0.9, 0.5, f32::NAN, 0.9]), vec![1, 4, 0, 2, 3]);
    }
}
