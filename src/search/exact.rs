//! Exact search across every scan of a snapshot (no `--scan`): a bounded top-k over all views.
use std::collections::BinaryHeap;

use super::{Pooling, score_views};
use crate::store::index_dir::Snapshot;

/// One view found by a cross-scan search.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanHit {
    /// Scan id.
    pub scan: String,
    /// View index within the scan (catalog order).
    pub view: usize,
    /// Pooled cosine similarity.
    pub score: f32,
}

#[derive(PartialEq)]
struct MinByScore(f32, usize, usize);

impl Eq for MinByScore {}

impl Ord for MinByScore {
    // Reversed on score so the heap's top is the weakest kept hit; ties: later position is weaker.
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        other
            .0
            .total_cmp(&self.0)
            .then((self.1, self.2).cmp(&(other.1, other.2)))
    }
}

impl PartialOrd for MinByScore {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

/// The `k` best views over all scans of the snapshot (best first), and the log-sum-exp of
/// `logit_scale * score` over every view (pass the model's scale divided by any temperature), so callers can turn scores into probabilities
/// over the whole index: `p = exp(logit_scale * score - log_norm)`.
pub fn search_all_scans(
    snapshot: &Snapshot,
    query: &[f32],
    k: usize,
    pooling: Pooling,
    logit_scale: f32,
) -> (Vec<ScanHit>, f32) {
    let scale = logit_scale;
    let names: Vec<&String> = snapshot.scans.keys().collect();
    let mut heap = BinaryHeap::with_capacity(k + 1);
    let (mut max, mut sum) = (f32::NEG_INFINITY, 0.0f64);
    for (si, name) in names.iter().enumerate() {
        let scores = score_views(&snapshot.scans[*name], query, pooling);
        for (vi, s) in scores.into_iter().enumerate() {
            let Some(s) = s else { continue };
            // Streaming log-sum-exp.
            let z = s * scale;
            if z > max {
                sum = sum * ((max - z) as f64).exp() + 1.0;
                max = z;
            } else {
                sum += ((z - max) as f64).exp();
            }
            if k == 0 {
                continue;
            }
            heap.push(MinByScore(s, si, vi));
            if heap.len() > k {
                heap.pop();
            }
        }
    }
    let mut hits: Vec<MinByScore> = heap.into_vec();
    hits.sort();
    let hits = hits
        .into_iter()
        .map(|MinByScore(score, si, vi)| ScanHit {
            scan: names[si].clone(),
            view: vi,
            score,
        })
        .collect();
    (hits, max + (sum.ln() as f32))
}
