//! The paper's evaluation: protocols, per-query metrics, aggregates and the random
//! baseline. Pure logic: `vlloc eval` reads the queries, scores the candidates with the
//! model and calls [`evaluate`] once per query (with every rerank mode it reports),
//! [`random_expectation`] for the random row, and adds the results to a [`Breakdown`].
//!
//! # Protocols ([`Protocol`])
//!
//! `all` chooses among every view of the target's scan that has a vector; `choices:N`
//! among the target and `N − 1` other views of the scan drawn with a seed (see
//! [`protocol`]). **The model chooses among the candidates only**: its distribution is
//! the softmax over the candidates' scores ([`Scores::Logits`]), or equivalently its
//! probabilities over the scan restricted to the candidates and renormalised
//! ([`Scores::Probabilities`]; softmax restricted and renormalised is the softmax of the
//! subset). Reranking uses the candidates' own distance matrix (a sub-matrix of the
//! scan's), with the unreachable penalty of the whole scan (see [`crate::rerank`]).
//!
//! # Per query ([`QueryOutcome`])
//!
//! With `g` the top-ranked candidate after reranking, `t` the target and `d` the graph
//! distance in metres:
//!
//! - **hits@1**: `g == t`.
//! - **close**: `d(g, t) < threshold` (strict; default 3 m, [`EvalOptions`]). A hit is
//!   always close. An unreachable guess (another connected component) is **not close**.
//! - **same room**: `g` and `t` are in the same region. When `t` has no region (no room,
//!   or the scan has no region data) same room is undefined (`None`), the query is left
//!   out of the same-room denominator ([`Metrics::same_room_n`]) and its success uses
//!   hits@1 and close only. A guess without a region is never in the target's.
//! - **success**: hits@1 or close or same room.
//! - **error (m)**: `d(g, t)`; an unreachable guess has none: it is **left out of the
//!   error mean and counted** in [`Metrics::unreachable`] (an infinity would make the
//!   mean meaningless, and any finite stand-in would be arbitrary).
//! - **room accuracy@1** (`room_hit`): the model's distribution over the candidates is
//!   summed per room, a room being a region, or a view without a region on its own (the
//!   rule of `locate`'s rooms, through [`crate::conversation::fusion::room_masses`], over
//!   the candidates in the order of their probability, then lower view index); the room
//!   with the most mass (ties: the room of the best view) is the guess, a hit when it is
//!   `t`'s region. It uses the probabilities, not the reranked order, so it is **the same
//!   for every rerank mode** (`locate` too sums its rooms from the unreranked
//!   probabilities). Undefined when `t` has no region, and left out of its denominator
//!   ([`Metrics::room_n`]), as same room is.
//! - **within K m** (`within`, the WAY/LED benchmark's accuracy, K in [`WITHIN_M`] = 0, 3,
//!   5, 10): `d(g, t) <= K`. **Inclusive**, unlike close: the LED authors' evaluation
//!   (`evaluate` in `src/utils.py` of github.com/meera1hahn/Graph_LED) counts
//!   `distance_scores <= k` for Acc@0m, @3m, @5m and @10m, and reusing their rule keeps
//!   vlloc's numbers comparable with the benchmark's. So within 0 m is a guess at distance
//!   0 (the target, or a view 0 m from it), and a guess exactly 3 m away is within 3 m but
//!   not close. An unreachable guess is within no radius. The LED **localisation error**
//!   is the error below (graph distance guess → target).
//! - **rank**: the 1-based position of `t` in the reranked order, **the stable rank**:
//!   the order sorts by the mode's criterion, then higher probability, then lower view
//!   index, and the target's rank is its position in that one order. So rank 1 ⟺ hit,
//!   and a record's `top` list agrees with its rank. Exactly tied scores are rare with
//!   real CLIP scores (f32 cosines); when they happen the lower view index comes first,
//!   and candidates are sorted by view index so the target gets no advantage from being
//!   the target. (A pessimistic rank — last among its ties — was rejected because it can
//!   disagree with hits@1.) Probabilities that underflow to 0 in f32 (logits more than
//!   ~103 below the maximum) are ties of this kind. **MRR** = mean of `1 / rank`.
//!
//! # Aggregates ([`Metrics`], [`Accumulator`], [`Breakdown`])
//!
//! Fractions (not percent) over the `n` queries, except same room (over `same_room_n`),
//! room accuracy (over `room_n`, the same queries) and error (over queries with a
//! reachable guess). Within K m is over all `n` queries. The **median error** is the
//! median of the reachable guesses' distances (the mean of the two middle ones for an even
//! count; [`weighted_median`]). The caller groups with [`Breakdown`]: overall, per scan
//! (`BTreeMap<scan, Accumulator>`) and per query kind (single, dialogue, negation:
//! `BTreeMap<QueryKind, Accumulator>`, only the kinds that occur).
//!
//! # Random baseline ([`random_expectation`])
//!
//! The exact expectation, not a sample, of a guess uniform over the `n` candidates `C`
//! and a uniformly random ranking: hits@1 = `1/n`; close = `|{c ∈ C : d(c,t) < thr}|/n`
//! (the target counts, `d = 0`); same room = the fraction of `C` in `t`'s region
//! (undefined as above); success = the fraction of `C` that is `t`, close, or in `t`'s
//! region; error = the mean of the finite `d(c, t)` over `C`, with the fraction of `C`
//! that is unreachable; MRR = `H_n / n` (the target is at each rank with probability
//! `1/n`). Room accuracy@1: a room guessed as the room of a uniformly random candidate,
//! so the fraction of `C` in `t`'s region, **equal to same room's random value**
//! (undefined as above). Within K m: `|{c ∈ C : d(c,t) <= K}|/n`. Aggregated like the model
//! rows, each count replaced by its expectation (see [`Accumulator::add_expectation`]); the
//! median error is the median of the pooled distribution in which each query's reachable
//! candidates carry weight `1/n` each (the distribution of the error of a random guess at
//! a random query, given that it is reachable), through [`weighted_median`].
//!
//! # Inputs
//!
//! Invalid inputs give an [`EvalError`], never a panic: no candidates, a target that is
//! not a candidate, view indices outside the scan, duplicated candidates, scores of the
//! wrong length, NaN or infinite scores, negative probabilities, probabilities summing to
//! zero, a non-positive close threshold.
use crate::graph::DistMatrix;
use crate::rerank::{
    RerankError, RerankMode, Reranked, Reranker, default_unreachable_penalty, rerank_with_penalty,
};

pub mod ask;
pub mod metrics;
pub mod protocol;
pub mod run;

pub use metrics::{
    Accumulator, Breakdown, Metrics, QueryExpectation, QueryOutcome, WITHIN_M, harmonic,
    random_expectation, weighted_median,
};
pub use protocol::{ParseProtocolError, Protocol, ProtocolError};

/// Knobs of the metrics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalOptions {
    /// "Close" means strictly less than this many metres (the paper: 3 m).
    pub close_threshold_m: f32,
    /// How many views [`QueryOutcome::top`] keeps.
    pub top_k: usize,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            close_threshold_m: 3.0,
            top_k: 5,
        }
    }
}

impl EvalOptions {
    fn validate(&self) -> Result<(), EvalError> {
        if self.close_threshold_m.is_finite() && self.close_threshold_m > 0.0 {
            Ok(())
        } else {
            Err(EvalError::InvalidThreshold(self.close_threshold_m))
        }
    }
}

/// The model's output for one query's candidates, one value per candidate, in the order
/// of the candidates slice.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Scores<'a> {
    /// Scaled similarities (`logit_scale · cos`); the distribution is their softmax over
    /// the candidates. Must be finite.
    Logits(&'a [f32]),
    /// Probabilities (e.g. the softmax over the whole scan, restricted to the
    /// candidates); renormalised to sum to 1 over the candidates. Finite, `>= 0`, not all 0.
    Probabilities(&'a [f32]),
}

impl Scores<'_> {
    fn len(&self) -> usize {
        match self {
            Scores::Logits(s) | Scores::Probabilities(s) => s.len(),
        }
    }

    /// The distribution over the candidates (sums to 1 up to rounding).
    pub fn distribution(&self) -> Result<Vec<f32>, EvalError> {
        let bad = |index: usize, value: f32| EvalError::InvalidScore { index, value };
        match *self {
            Scores::Logits(logits) => {
                if let Some((i, &v)) = logits.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                    return Err(bad(i, v));
                }
                let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let exps: Vec<f64> = logits
                    .iter()
                    .map(|&l| (f64::from(l) - f64::from(max)).exp())
                    .collect();
                let sum: f64 = exps.iter().sum();
                Ok(exps.iter().map(|e| (e / sum) as f32).collect())
            }
            Scores::Probabilities(probs) => {
                if let Some((i, &v)) = probs
                    .iter()
                    .enumerate()
                    .find(|(_, v)| !(v.is_finite() && **v >= 0.0))
                {
                    return Err(bad(i, v));
                }
                let sum: f64 = probs.iter().map(|&p| f64::from(p)).sum();
                if sum <= 0.0 {
                    return Err(EvalError::ZeroProbability);
                }
                Ok(probs.iter().map(|&p| (f64::from(p) / sum) as f32).collect())
            }
        }
    }
}

/// Why a query could not be evaluated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EvalError {
    /// The candidate set is empty.
    #[error("the query has no candidate views")]
    NoCandidates,
    /// The target is not among the candidates.
    #[error("target view {target} is not among the candidates")]
    TargetNotCandidate {
        /// The target's view index.
        target: usize,
    },
    /// A view index is outside the scan.
    #[error("view index {index} is outside the scan ({views} views)")]
    ViewOutOfRange {
        /// The index.
        index: usize,
        /// Views in the scan.
        views: usize,
    },
    /// A candidate appears twice.
    #[error("view {0} appears twice among the candidates")]
    DuplicateCandidate(usize),
    /// Scores and candidates differ in length.
    #[error("{scores} scores for {candidates} candidates")]
    ScoreCount {
        /// Number of scores.
        scores: usize,
        /// Number of candidates.
        candidates: usize,
    },
    /// A score is NaN or infinite, or a probability negative.
    #[error("score of candidate {index} is {value}: scores must be finite (probabilities >= 0)")]
    InvalidScore {
        /// Position in the candidates slice.
        index: usize,
        /// The value.
        value: f32,
    },
    /// Every probability is 0.
    #[error("the candidates' probabilities are all 0: nothing to renormalise")]
    ZeroProbability,
    /// Regions and distance matrix disagree on the number of views.
    #[error("{regions} regions for a distance matrix of {views} views")]
    RegionCount {
        /// Length of the regions slice.
        regions: usize,
        /// Views in the matrix.
        views: usize,
    },
    /// The close threshold is not a positive finite number.
    #[error("close threshold must be a positive, finite number of metres, got {0}")]
    InvalidThreshold(f32),
    /// Reranking failed (bad mode parameter or penalty).
    #[error(transparent)]
    Rerank(#[from] RerankError),
}

/// What eval needs to know about one scan: its distances, each view's region and the
/// unreachable penalty, plus optional prepared rerankers for the full scan.
#[derive(Debug, Clone)]
pub struct ScanData<'a> {
    distances: &'a DistMatrix,
    regions: &'a [Option<usize>],
    penalty: f32,
    prepared: Vec<Reranker>,
}

impl<'a> ScanData<'a> {
    /// `regions[v]` is view `v`'s region (as in [`crate::dataset::View::region`]; `None`
    /// for no room or no region data). The unreachable penalty is the scan's default
    /// ([`default_unreachable_penalty`]).
    pub fn new(
        distances: &'a DistMatrix,
        regions: &'a [Option<usize>],
    ) -> Result<ScanData<'a>, EvalError> {
        if regions.len() != distances.len() {
            return Err(EvalError::RegionCount {
                regions: regions.len(),
                views: distances.len(),
            });
        }
        Ok(ScanData {
            distances,
            regions,
            penalty: default_unreachable_penalty(distances),
            prepared: Vec::new(),
        })
    }

    /// Replaces the unreachable penalty (metres, positive and finite). Drops prepared
    /// rerankers.
    pub fn with_unreachable_penalty(mut self, penalty_m: f32) -> Result<ScanData<'a>, EvalError> {
        if !(penalty_m.is_finite() && penalty_m > 0.0) {
            return Err(RerankError::InvalidPenalty(penalty_m).into());
        }
        self.penalty = penalty_m;
        self.prepared.clear();
        Ok(self)
    }

    /// Precomputes the transformed distance matrices of `modes` for queries whose
    /// candidates are the whole scan (the `all` protocol when every view has a vector).
    /// Optional: results are bit-identical without it, only faster (mostly for `smooth`).
    pub fn prepare(&mut self, modes: &[RerankMode]) -> Result<(), EvalError> {
        for mode in modes {
            if self.prepared.iter().all(|r| r.mode() != *mode) {
                self.prepared.push(Reranker::with_unreachable_penalty(
                    self.distances,
                    mode,
                    self.penalty,
                )?);
            }
        }
        Ok(())
    }

    /// The scan's distance matrix.
    pub fn distances(&self) -> &'a DistMatrix {
        self.distances
    }

    /// Each view's region.
    pub fn regions(&self) -> &'a [Option<usize>] {
        self.regions
    }

    /// The unreachable penalty in metres used by `expected-distance`.
    pub fn unreachable_penalty_m(&self) -> f32 {
        self.penalty
    }

    /// Number of views.
    pub fn len(&self) -> usize {
        self.distances.len()
    }

    /// Whether the scan has no views.
    pub fn is_empty(&self) -> bool {
        self.distances.is_empty()
    }
}

/// Checks a candidate set: non-empty, in range, no duplicates, contains the target.
pub(crate) fn check_candidates(
    scan: &ScanData<'_>,
    candidates: &[usize],
    target: usize,
) -> Result<(), EvalError> {
    if candidates.is_empty() {
        return Err(EvalError::NoCandidates);
    }
    let views = scan.len();
    if target >= views {
        return Err(EvalError::ViewOutOfRange {
            index: target,
            views,
        });
    }
    let mut seen = vec![false; views];
    for &c in candidates {
        if c >= views {
            return Err(EvalError::ViewOutOfRange { index: c, views });
        }
        if std::mem::replace(&mut seen[c], true) {
            return Err(EvalError::DuplicateCandidate(c));
        }
    }
    if !seen[target] {
        return Err(EvalError::TargetNotCandidate { target });
    }
    Ok(())
}

/// Evaluates one query under each of `modes`: one [`QueryOutcome`] per mode, in order.
///
/// `candidates` are view indices of the scan (any order; they are sorted by view index
/// before ranking, so ties never depend on their order), `scores` one value per
/// candidate in the same order, `target` the view the text describes.
pub fn evaluate(
    scan: &ScanData<'_>,
    candidates: &[usize],
    scores: Scores<'_>,
    target: usize,
    modes: &[RerankMode],
    options: &EvalOptions,
) -> Result<Vec<QueryOutcome>, EvalError> {
    options.validate()?;
    check_candidates(scan, candidates, target)?;
    if scores.len() != candidates.len() {
        return Err(EvalError::ScoreCount {
            scores: scores.len(),
            candidates: candidates.len(),
        });
    }
    let probs = scores.distribution()?;
    // Sort candidates (and their probabilities) by view index.
    let (candidates, probs) = if candidates.windows(2).all(|w| w[0] < w[1]) {
        (candidates.to_vec(), probs)
    } else {
        let mut pairs: Vec<(usize, f32)> = candidates.iter().copied().zip(probs).collect();
        pairs.sort_unstable_by_key(|&(c, _)| c);
        pairs.into_iter().unzip()
    };
    let whole_scan = candidates.len() == scan.len();
    let sub;
    let distances = if whole_scan {
        scan.distances
    } else {
        sub = sub_matrix(scan.distances, &candidates);
        &sub
    };
    let room_hit = metrics::room_hit(scan.regions, &candidates, &probs, target);
    let mut outcomes = Vec::with_capacity(modes.len());
    for mode in modes {
        let prepared = scan.prepared.iter().find(|r| r.mode() == *mode);
        let reranked: Reranked = match prepared {
            Some(r) if whole_scan => r.rerank(&probs)?,
            _ => rerank_with_penalty(&probs, distances, mode, scan.penalty)?,
        };
        outcomes.push(QueryOutcome::from_reranked(
            scan,
            &candidates,
            &reranked,
            target,
            room_hit,
            options,
        )?);
    }
    Ok(outcomes)
}

/// [`evaluate`] with one mode.
pub fn evaluate_one(
    scan: &ScanData<'_>,
    candidates: &[usize],
    scores: Scores<'_>,
    target: usize,
    mode: &RerankMode,
    options: &EvalOptions,
) -> Result<QueryOutcome, EvalError> {
    let mut outcomes = evaluate(
        scan,
        candidates,
        scores,
        target,
        std::slice::from_ref(mode),
        options,
    )?;
    outcomes.pop().ok_or(EvalError::NoCandidates)
}

/// The distances among `views` (in that order), a k×k matrix.
fn sub_matrix(distances: &DistMatrix, views: &[usize]) -> DistMatrix {
    let k = views.len();
    let mut data = Vec::with_capacity(k * k);
    for &a in views {
        let row = distances.row(a);
        data.extend(views.iter().map(|&b| row[b]));
    }
    DistMatrix::from_raw(k, data).expect("k*k values for k views")
}

#[cfg(test)]
mod tests;
