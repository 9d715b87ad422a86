//! Exact search across every scan of a snapshot (no `--scan`): a bounded top-k over all views.
//!
//! The scans are scored in parallel by the calling thread and the current rayon pool (each
//! scan's slice is one contiguous read of its segment), then merged in scan order, so the
//! result is the same, bit for bit, whatever the number of threads.
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, OnceLock};

use super::{Pooling, lse, pool};
use crate::store::index_dir::{ScanSlice, Snapshot};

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

/// A hit (score, scan, view) ordered best first: the higher score, then the earlier scan and view.
#[derive(PartialEq)]
struct BestFirst(f32, usize, usize);

impl Eq for BestFirst {}

impl Ord for BestFirst {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        other
            .0
            .total_cmp(&self.0)
            .then((self.1, self.2).cmp(&(other.1, other.2)))
    }
}

impl PartialOrd for BestFirst {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

/// The `k` best views over all scans of the snapshot (best first), and the log-sum-exp of
/// `logit_scale * score` over every view (pass the model's scale divided by any
/// temperature), so callers can turn scores into probabilities over the whole index:
/// `p = exp(logit_scale * score - log_norm)`.
pub fn search_all_scans(
    snapshot: &Snapshot,
    query: &[f32],
    k: usize,
    pooling: Pooling,
    logit_scale: f32,
) -> (Vec<ScanHit>, f32) {
    let names: Vec<&String> = snapshot.scans.keys().collect();
    let slices: Vec<&ScanSlice> = snapshot.scans.values().collect();
    // Views are numbered across scans (scan order, then view order), so one top-k per thread
    // can span every scan that thread takes: its floor rises early and stays high, and almost
    // no later score is inserted (a top-k per scan would insert ~k ln(views/k) times per scan).
    let mut first_view = Vec::with_capacity(slices.len() + 1);
    first_view.push(0);
    for slice in &slices {
        first_view.push(first_view.last().copied().unwrap_or(0) + slice.rows.len());
    }
    let (per_scan, per_thread) = share_out(
        slices.len(),
        || (Scratch::default(), TopK::new(k)),
        |(scratch, best), i| {
            ScanSummary::of(
                slices[i],
                query,
                pooling,
                logit_scale,
                first_view[i],
                best,
                scratch,
            )
        },
    );
    // log-sum-exp over every view = M + ln(sum over scans of sum_s * exp(max_s - M)), merged
    // in scan order, so bit-identical whatever the number of threads.
    let max = per_scan
        .iter()
        .map(|s| s.max)
        .fold(f32::NEG_INFINITY, f32::max);
    let sum: f64 = per_scan
        .iter()
        .filter(|s| s.sum > 0.0)
        .map(|s| s.sum * ((s.max - max) as f64).exp())
        .sum();
    // Every one of the k best is in the top-k of the thread that scored it; BestFirst
    // (score, then view number) is a total order, so the k best of their union are the same,
    // in the same order, however the scans were shared out.
    let mut hits: Vec<BestFirst> = per_thread
        .into_iter()
        .flat_map(|(_, best)| best.into_vec())
        .map(|(score, global)| {
            let si = first_view.partition_point(|&f| f <= global) - 1;
            BestFirst(score, si, global - first_view[si])
        })
        .collect();
    if k > 0 && hits.len() > k {
        hits.select_nth_unstable(k - 1);
    }
    hits.truncate(k);
    hits.sort_unstable();
    let hits = hits
        .into_iter()
        .map(|BestFirst(score, si, vi)| ScanHit {
            scan: names[si].clone(),
            view: vi,
            score,
        })
        .collect();
    (hits, max + (sum.ln() as f32))
}

/// `work(state, i)` for every i in `0..n`, on the calling thread and the rayon pool's other
/// threads together, each taking the next index from a shared counter (so each sees its
/// indices in increasing order) with a state of its own from `init`: the results in index
/// order, and every participant's final state.
///
/// The caller starts at once instead of handing everything to the pool and sleeping: a query
/// is well under a millisecond of work, and waking an idle pool thread (slow on a VM) would
/// otherwise add its latency to every query. Helpers that wake late simply find less left.
fn share_out<S: Send, T: Send + Sync>(
    n: usize,
    init: impl Fn() -> S + Sync,
    work: impl Fn(&mut S, usize) -> T + Sync,
) -> (Vec<T>, Vec<S>) {
    let slots: Vec<OnceLock<T>> = (0..n).map(|_| OnceLock::new()).collect();
    let states = Mutex::new(Vec::new());
    let next = AtomicUsize::new(0);
    let run = || {
        let mut state = init();
        loop {
            let i = next.fetch_add(1, Ordering::Relaxed);
            if i >= n {
                break;
            }
            let _ = slots[i].set(work(&mut state, i));
        }
        states
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
            .push(state);
    };
    let helpers = rayon::current_num_threads()
        .saturating_sub(1)
        .min(n.saturating_sub(1));
    rayon::in_place_scope(|scope| {
        for _ in 0..helpers {
            scope.spawn(|_| run());
        }
        run();
    });
    let results = slots
        .into_iter()
        .map(|slot| slot.into_inner().expect("every index was taken once"))
        .collect();
    (
        results,
        states
            .into_inner()
            .unwrap_or_else(|poisoned| poisoned.into_inner()),
    )
}

/// The `k` best of scores offered in increasing index order: best first, and of equal scores
/// the earlier index (a later equal score is never better). A small sorted buffer, touched
/// only by a score that beats its weakest, so most offers cost one comparison.
pub struct TopK {
    k: usize,
    best: Vec<(f32, usize)>,
}

impl TopK {
    /// Keeps at most `k`.
    pub fn new(k: usize) -> Self {
        TopK {
            k,
            best: Vec::with_capacity(k + 1),
        }
    }

    /// Offers `score` for `index` (indices must come in increasing order).
    pub fn offer(&mut self, score: f32, index: usize) {
        let k = self.k;
        if k == 0 || (self.best.len() == k && score <= self.best[k - 1].0) {
            return;
        }
        let at = self.best.partition_point(|b| b.0 >= score);
        if self.best.len() == k {
            self.best.pop();
        }
        // Shifted by hand: k is small, and Vec::insert's memmove call cost more than the
        // moves themselves (perf).
        self.best.push((score, index));
        for i in (at + 1..self.best.len()).rev() {
            self.best.swap(i, i - 1);
        }
    }

    /// Offers `scores[i]` for `first + i`, every i in order: the same as offering them one
    /// by one, but blocks of 16 scores that cannot enter (none beats the weakest kept) are
    /// passed over in one vectorised comparison, which is almost all of them once the
    /// buffer is full.
    pub fn offer_all(&mut self, scores: &[f32], first: usize) {
        if self.k == 0 {
            return;
        }
        for (b, block) in scores.chunks(16).enumerate() {
            let floor = if self.best.len() == self.k {
                self.best[self.k - 1].0
            } else {
                f32::NEG_INFINITY
            };
            // `|` rather than `any`: no early exit, so the comparison vectorises.
            if block.iter().fold(false, |hit, &s| hit | (s > floor)) || floor == f32::NEG_INFINITY {
                for (i, &s) in block.iter().enumerate() {
                    self.offer(s, first + b * 16 + i);
                }
            }
        }
    }

    /// The kept (score, index), best first.
    pub fn into_vec(self) -> Vec<(f32, usize)> {
        self.best
    }
}

/// One scan's share of the log-sum-exp of a cross-scan search.
struct ScanSummary {
    /// The largest `logit_scale * score` (-inf without a scored view).
    max: f32,
    /// Sum of `exp(logit_scale * score - max)` over its scored views.
    sum: f64,
}

/// One thread's buffers, reused from scan to scan.
#[derive(Default)]
struct Scratch {
    /// Every row's dot product with the query.
    dots: Vec<f32>,
    /// One pooled score per view that has a vector.
    scores: Vec<f32>,
}

impl ScanSummary {
    /// Scores every view of `slice`, offers each to `best` as view number `first + view`
    /// (in the pass that pools the dot products), then takes the log-sum-exp in two
    /// vectorised passes.
    fn of(
        slice: &ScanSlice,
        query: &[f32],
        pooling: Pooling,
        scale: f32,
        first: usize,
        best: &mut TopK,
        scratch: &mut Scratch,
    ) -> Self {
        let total = slice.row_end;
        let Scratch { dots, scores } = scratch;
        dots.resize(total, 0.0);
        slice.vectors.dot_rows(0, total, query, &mut dots[..total]);
        let scores: &[f32] = if slice.one_row_per_view {
            best.offer_all(dots, first);
            dots
        } else {
            scores.clear();
            for (vi, rows) in slice.rows.iter().enumerate() {
                let s = match rows.len() {
                    0 => continue,
                    1 => dots[rows.start],
                    _ => pool(&dots[rows.clone()], pooling),
                };
                scores.push(s);
                best.offer(s, first + vi);
            }
            scores
        };
        let max = lse::max_scaled(scores, scale);
        let sum = if scores.is_empty() {
            0.0
        } else {
            lse::sum_exp_scaled(scores, scale, max)
        };
        ScanSummary { max, sum }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::search::score_views;
    use crate::store::index_dir::IndexReader;
    use crate::store::synthetic::{Spec, queries, write_store};
    use crate::store::vectors::Dtype;

    /// Every view scored one by one, sorted: what the parallel, heap-bounded search must give.
    fn brute_force(snap: &Snapshot, q: &[f32], k: usize) -> Vec<ScanHit> {
        let mut all: Vec<(f32, usize, usize, String)> = Vec::new();
        for (si, (name, slice)) in snap.scans.iter().enumerate() {
            for (vi, s) in score_views(slice, q, Pooling::Max).into_iter().enumerate() {
                if let Some(s) = s {
                    all.push((s, si, vi, name.clone()));
                }
            }
        }
        all.sort_by(|a, b| b.0.total_cmp(&a.0).then((a.1, a.2).cmp(&(b.1, b.2))));
        all.truncate(k);
        all.into_iter()
            .map(|(score, _, view, scan)| ScanHit { scan, view, score })
            .collect()
    }

    /// ln(sum of exp(scale * score)) over every scored view, in f64 with libm's exp.
    fn log_sum_exp(snap: &Snapshot, q: &[f32], scale: f64) -> f64 {
        let z: Vec<f64> = snap
            .scans
            .values()
            .flat_map(|slice| score_views(slice, q, Pooling::Max))
            .flatten()
            .map(|s| s as f64 * scale)
            .collect();
        let max = z.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        max + z.iter().map(|x| (x - max).exp()).sum::<f64>().ln()
    }

    #[test]
    fn offering_a_slice_keeps_what_offering_one_by_one_keeps() {
        // Ties, a -inf, and runs longer than a block that cannot enter.
        let scores: Vec<f32> = (0..500)
            .map(|i| match i % 97 {
                0 => 0.5,
                1 => f32::NEG_INFINITY,
                _ => ((i * 7919) % 1013) as f32 / 1013.0 - 0.5,
            })
            .collect();
        for k in [0, 1, 3, 10, 40, 600] {
            for first in [0, 5] {
                let mut one = TopK::new(k);
                for (i, &s) in scores.iter().enumerate() {
                    one.offer(s, first + i);
                }
                let mut all = TopK::new(k);
                all.offer_all(&scores[..123], first);
                all.offer_all(&scores[123..], first + 123);
                assert_eq!(all.into_vec(), one.into_vec(), "k {k}");
            }
        }
    }

    #[test]
    fn parallel_search_equals_brute_force_on_any_pool() {
        // One vector per view (scores are the dot products) and three (pooled crops).
        for vectors_per_view in [1, 3] {
            check_against_brute_force(vectors_per_view);
        }
    }

    fn check_against_brute_force(vectors_per_view: usize) {
        let dir = tempfile::tempdir().unwrap();
        let spec = Spec {
            scans: 7,
            views_per_scan: 23,
            rooms_per_scan: 3,
            dim: 40,
            dtype: Dtype::F16,
            vectors_per_view,
            ..Spec::default()
        };
        write_store(dir.path(), &spec).unwrap();
        let snap = IndexReader::open(dir.path())
            .unwrap()
            .snapshot(None)
            .unwrap();
        assert!(
            snap.scans
                .values()
                .all(|s| s.one_row_per_view == (vectors_per_view == 1))
        );
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let two = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        for q in queries(&snap, 12, 0.5, 4) {
            for k in [0, 1, 5, 10, 200] {
                let a = one.install(|| search_all_scans(&snap, &q, k, Pooling::Max, 100.0));
                let b = two.install(|| search_all_scans(&snap, &q, k, Pooling::Max, 100.0));
                assert_eq!(a.0, b.0);
                assert_eq!(a.1.to_bits(), b.1.to_bits(), "log-sum-exp is bit-identical");
                assert_eq!(a.0, brute_force(&snap, &q, k), "k {k}");
                let lse = log_sum_exp(&snap, &q, 100.0);
                assert!(
                    (a.1 as f64 - lse).abs() < 1e-5 * lse.abs().max(1.0),
                    "{} vs {lse}",
                    a.1
                );
            }
        }
    }
}
