//! The paper's metrics per query ([`QueryOutcome`]), with room accuracy@1 and the WAY/LED
//! metrics beside them, their exact expectation under a uniformly random guess
//! ([`QueryExpectation`]), and aggregation of either into [`Metrics`] ([`Accumulator`],
//! [`Breakdown`] for overall, per scan and per query kind).
//!
//! Definitions and edge-case rules are in the [`crate::eval`] module docs; this file
//! implements them.
use std::collections::BTreeMap;

use serde::Serialize;

use super::{EvalError, EvalOptions, ScanData, check_candidates};
use crate::conversation::fusion::room_masses;
use crate::dataset::queries::QueryKind;
use crate::rerank::{RerankMode, Reranked};

/// The WAY/LED benchmark's accuracy radii in metres: a guess is within `WITHIN_M[i]` when
/// its graph distance to the target is `<=` it (the LED authors' `distance <= k`; see the
/// [`crate::eval`] module docs). Index `i` of every `within` array below.
pub const WITHIN_M: [f32; 4] = [0.0, 3.0, 5.0, 10.0];

/// Whether a guess at `distance` (`None`: unreachable) is within each of [`WITHIN_M`].
fn within(distance: Option<f32>) -> [bool; 4] {
    WITHIN_M.map(|k| distance.is_some_and(|d| d <= k))
}

/// A room of the candidates: an annotated region, or a view without one (its own room).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum RoomKey {
    Region(usize),
    Alone(usize),
}

/// Room accuracy@1 of one query: whether the room holding the most of the model's
/// probability over `candidates` (sorted by view index, `probs` indexed like them) is the
/// target's region. The rooms are summed as `locate` sums them
/// ([`room_masses`], over the views by probability, then lower view index), so a tie between
/// rooms goes to the room of the best view. `None` when the target has no region.
pub(super) fn room_hit(
    regions: &[Option<usize>],
    candidates: &[usize],
    probs: &[f32],
    target: usize,
) -> Option<bool> {
    let target_room = regions[target]?;
    let mut order: Vec<usize> = (0..candidates.len()).collect();
    order.sort_by(|&a, &b| probs[b].total_cmp(&probs[a]).then(a.cmp(&b)));
    let keyed = order.iter().map(|&i| {
        let v = candidates[i];
        let key = match regions[v] {
            Some(r) => RoomKey::Region(r),
            None => RoomKey::Alone(v),
        };
        (key, f64::from(probs[i]))
    });
    let top = room_masses(keyed).into_iter().next()?;
    Some(top.room == RoomKey::Region(target_room))
}

/// The result of one query under one rerank mode. View indices are into the scan's views.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct QueryOutcome {
    /// The rerank mode that chose the guess.
    pub mode: RerankMode,
    /// Number of candidates the query chose among.
    pub candidates: usize,
    /// The top-ranked view.
    pub guess: usize,
    /// 1-based rank of the target in the reranked order (the stable rank: ties are
    /// ordered by higher probability, then lower view index; rank 1 ⟺ hit).
    pub rank: usize,
    /// Graph distance guess → target in metres, `None` when unreachable.
    pub distance: Option<f32>,
    /// Whether the guess is in the target's region; `None` when the target has no region
    /// (no room, or the scan has no region data).
    pub same_room: Option<bool>,
    /// hits@1: the guess is the target.
    pub hit: bool,
    /// The guess is strictly closer than the close threshold (never when unreachable).
    pub close: bool,
    /// hit, close or same room (`same_room: None` counts as not same room).
    pub success: bool,
    /// Room accuracy@1: the room with the most probability mass is the target's region;
    /// `None` when the target has no region. From the probabilities, so the same under
    /// every rerank mode.
    pub room_hit: Option<bool>,
    /// Whether the guess is within each of [`WITHIN_M`] metres of the target (`<=`; never
    /// when unreachable).
    pub within: [bool; 4],
    /// The first views of the reranked order (up to [`EvalOptions::top_k`]).
    pub top: Vec<usize>,
}

impl QueryOutcome {
    /// Builds the outcome of a reranking over `candidates` (`reranked` is indexed like
    /// `candidates`, which must be non-empty and contain `target`).
    pub(super) fn from_reranked(
        scan: &ScanData<'_>,
        candidates: &[usize],
        reranked: &Reranked,
        target: usize,
        room_hit: Option<bool>,
        options: &EvalOptions,
    ) -> Result<QueryOutcome, EvalError> {
        let local_target = candidates
            .iter()
            .position(|&c| c == target)
            .ok_or(EvalError::TargetNotCandidate { target })?;
        let guess = reranked
            .best()
            .map(|i| candidates[i])
            .ok_or(EvalError::NoCandidates)?;
        let rank = reranked
            .rank_of(local_target)
            .ok_or(EvalError::TargetNotCandidate { target })?;
        let distance = scan.distances.get(guess, target);
        let hit = guess == target;
        let close = distance.is_some_and(|d| d < options.close_threshold_m);
        let same_room = scan.regions[target].map(|r| scan.regions[guess] == Some(r));
        Ok(QueryOutcome {
            mode: reranked.mode,
            candidates: candidates.len(),
            guess,
            rank,
            distance,
            same_room,
            hit,
            close,
            success: hit || close || same_room == Some(true),
            room_hit,
            within: within(distance),
            top: reranked
                .order
                .iter()
                .take(options.top_k)
                .map(|&i| candidates[i])
                .collect(),
        })
    }
}

/// The exact expected metrics of one query when the guess is uniform over its `n`
/// candidates and the ranking a uniformly random permutation of them.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct QueryExpectation {
    /// Number of candidates `n`.
    pub candidates: usize,
    /// `1/n`.
    pub hits_at_1: f64,
    /// Fraction of candidates strictly closer than the threshold to the target (the
    /// target itself included).
    pub close: f64,
    /// Fraction of candidates in the target's region; `None` when the target has none.
    pub same_room: Option<f64>,
    /// Fraction of candidates that are the target, close, or in its region.
    pub success: f64,
    /// Mean finite distance from the candidates to the target, over reachable candidates
    /// (the target is one, so this is `Some` whenever there are candidates).
    pub error_m: Option<f64>,
    /// Fraction of candidates that can reach the target.
    pub reachable: f64,
    /// `H_n / n`: the expected reciprocal rank under a uniform random ranking.
    pub mrr: f64,
    /// Room accuracy@1 of a room guessed as the room of a uniformly random candidate: the
    /// fraction of candidates in the target's region, equal to `same_room`.
    pub room_hit: Option<f64>,
    /// Fraction of candidates within each of [`WITHIN_M`] metres of the target (`<=`).
    pub within: [f64; 4],
    /// The finite distances from the candidates to the target, each of probability `1/n`
    /// (for the median error of the random row).
    #[serde(skip)]
    pub distances: Vec<f32>,
}

/// The expected metrics of a uniformly random guess among `candidates` for `target`
/// (exact, not sampled; see [`QueryExpectation`]).
pub fn random_expectation(
    scan: &ScanData<'_>,
    candidates: &[usize],
    target: usize,
    options: &EvalOptions,
) -> Result<QueryExpectation, EvalError> {
    options.validate()?;
    check_candidates(scan, candidates, target)?;
    let n = candidates.len();
    let target_region = scan.regions[target];
    let (mut close, mut same, mut success, mut reachable) = (0usize, 0usize, 0usize, 0usize);
    let mut distance_sum = 0.0f64;
    let mut within_count = [0usize; 4];
    let mut distances = Vec::with_capacity(n);
    for &c in candidates {
        let d = scan.distances.get(c, target);
        let is_close = d.is_some_and(|d| d < options.close_threshold_m);
        let is_same = target_region.is_some_and(|r| scan.regions[c] == Some(r));
        if let Some(d) = d {
            reachable += 1;
            distance_sum += f64::from(d);
            distances.push(d);
        }
        for (count, inside) in within_count.iter_mut().zip(within(d)) {
            *count += usize::from(inside);
        }
        close += usize::from(is_close);
        same += usize::from(is_same);
        success += usize::from(c == target || is_close || is_same);
    }
    let nf = n as f64;
    Ok(QueryExpectation {
        candidates: n,
        hits_at_1: 1.0 / nf,
        close: close as f64 / nf,
        same_room: target_region.map(|_| same as f64 / nf),
        success: success as f64 / nf,
        error_m: (reachable > 0).then(|| distance_sum / reachable as f64),
        reachable: reachable as f64 / nf,
        mrr: harmonic(n) / nf,
        room_hit: target_region.map(|_| same as f64 / nf),
        within: within_count.map(|c| c as f64 / nf),
        distances,
    })
}

/// The median of values with weights (`> 0`): with `W` the total weight, the mean of the
/// smallest value whose cumulative weight reaches `W/2` and the smallest whose cumulative
/// weight exceeds it. With unit weights this is the usual median (the mean of the two middle
/// values of an even count). `None` when there are no values.
pub fn weighted_median(values: &[(f32, f64)]) -> Option<f64> {
    let mut sorted: Vec<(f32, f64)> = values.iter().copied().filter(|&(_, w)| w > 0.0).collect();
    if sorted.is_empty() {
        return None;
    }
    sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
    let total: f64 = sorted.iter().map(|&(_, w)| w).sum();
    let half = total / 2.0;
    // The expectations' weights are fractions 1/n: a cumulative sum that should equal W/2
    // may miss it by rounding.
    let eps = total * 1e-12;
    let (mut lower, mut upper) = (None, None);
    let mut cumulative = 0.0;
    for &(v, w) in &sorted {
        cumulative += w;
        if lower.is_none() && cumulative >= half - eps {
            lower = Some(f64::from(v));
        }
        if cumulative > half + eps {
            upper = Some(f64::from(v));
            break;
        }
    }
    let last = f64::from(sorted[sorted.len() - 1].0);
    let lower = lower.unwrap_or(last);
    Some((lower + upper.unwrap_or(lower)) / 2.0)
}

/// `H_n = Σ_{k=1..n} 1/k`.
pub fn harmonic(n: usize) -> f64 {
    (1..=n).map(|k| 1.0 / k as f64).sum()
}

/// Aggregate metrics, as fractions (not percent).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Metrics {
    /// Number of queries.
    pub n: usize,
    /// Fraction of successes (hit, close or same room).
    pub success: f64,
    /// Fraction of hits@1.
    pub hits_at_1: f64,
    /// Fraction of guesses strictly within the close threshold.
    pub close: f64,
    /// Fraction of same-room guesses among the `same_room_n` queries whose target has a
    /// region; `None` when there are none.
    pub same_room: Option<f64>,
    /// Queries whose target has a region (the same-room denominator).
    pub same_room_n: usize,
    /// Mean guess → target distance in metres over queries whose guess can reach the
    /// target; `None` when there are none.
    pub error_m: Option<f64>,
    /// Mean reciprocal rank of the target.
    pub mrr: f64,
    /// Queries whose guess cannot reach the target (for the random baseline: the expected
    /// number). They count as not close and are left out of `error_m`.
    pub unreachable: f64,
    /// Room accuracy@1 among the `room_n` queries whose target has a region; `None` when
    /// there are none.
    pub room_accuracy: Option<f64>,
    /// Queries whose target has a region (the room-accuracy denominator; equals
    /// `same_room_n`).
    pub room_n: usize,
    /// The WAY/LED accuracies: the fraction of all `n` queries whose guess is within each of
    /// [`WITHIN_M`] metres (`<=`; an unreachable guess is within none).
    pub within: [f64; 4],
    /// Median guess → target distance in metres over queries whose guess can reach the
    /// target (for the random baseline, the median of the pooled distribution); `None`
    /// when there are none.
    pub median_error_m: Option<f64>,
}

/// Sums [`QueryOutcome`]s (or [`QueryExpectation`]s) into [`Metrics`]. Sums are kept in
/// `f64` so that expectations (fractions) and outcomes (0 or 1) share one type.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Accumulator {
    n: usize,
    success: f64,
    hits: f64,
    close: f64,
    same_room: f64,
    same_room_n: usize,
    error_sum: f64,
    error_weight: f64,
    reciprocal_rank: f64,
    unreachable: f64,
    room_hits: f64,
    room_n: usize,
    within: [f64; 4],
    /// (distance, weight) of every reachable guess, for the median.
    errors: Vec<(f32, f64)>,
}

impl Accumulator {
    /// An empty accumulator.
    pub fn new() -> Accumulator {
        Accumulator::default()
    }

    /// Number of queries added.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether nothing was added.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Adds one model query.
    pub fn add(&mut self, o: &QueryOutcome) {
        self.n += 1;
        self.success += f64::from(u8::from(o.success));
        self.hits += f64::from(u8::from(o.hit));
        self.close += f64::from(u8::from(o.close));
        if let Some(same) = o.same_room {
            self.same_room_n += 1;
            self.same_room += f64::from(u8::from(same));
        }
        match o.distance {
            Some(d) => {
                self.error_sum += f64::from(d);
                self.error_weight += 1.0;
                self.errors.push((d, 1.0));
            }
            None => self.unreachable += 1.0,
        }
        self.reciprocal_rank += 1.0 / o.rank.max(1) as f64;
        if let Some(hit) = o.room_hit {
            self.room_n += 1;
            self.room_hits += f64::from(u8::from(hit));
        }
        for (sum, inside) in self.within.iter_mut().zip(o.within) {
            *sum += f64::from(u8::from(inside));
        }
    }

    /// Adds the random baseline of one query. The error mean over many queries is the
    /// ratio of expected sums, `Σ_q E[d·1(reachable)] / Σ_q P(reachable)`: the model rows'
    /// rule (mean over reachable guesses) with every count replaced by its expectation.
    pub fn add_expectation(&mut self, e: &QueryExpectation) {
        self.n += 1;
        self.success += e.success;
        self.hits += e.hits_at_1;
        self.close += e.close;
        if let Some(same) = e.same_room {
            self.same_room_n += 1;
            self.same_room += same;
        }
        if let Some(error) = e.error_m {
            self.error_sum += error * e.reachable;
            self.error_weight += e.reachable;
        }
        self.unreachable += 1.0 - e.reachable;
        self.reciprocal_rank += e.mrr;
        if let Some(hit) = e.room_hit {
            self.room_n += 1;
            self.room_hits += hit;
        }
        for (sum, fraction) in self.within.iter_mut().zip(e.within) {
            *sum += fraction;
        }
        // Each candidate is the guess with probability 1/n.
        let weight = 1.0 / e.candidates.max(1) as f64;
        self.errors.extend(e.distances.iter().map(|&d| (d, weight)));
    }

    /// Adds everything in `other`.
    pub fn merge(&mut self, other: &Accumulator) {
        self.n += other.n;
        self.success += other.success;
        self.hits += other.hits;
        self.close += other.close;
        self.same_room += other.same_room;
        self.same_room_n += other.same_room_n;
        self.error_sum += other.error_sum;
        self.error_weight += other.error_weight;
        self.reciprocal_rank += other.reciprocal_rank;
        self.unreachable += other.unreachable;
        self.room_hits += other.room_hits;
        self.room_n += other.room_n;
        for (sum, o) in self.within.iter_mut().zip(other.within) {
            *sum += o;
        }
        self.errors.extend_from_slice(&other.errors);
    }

    /// The aggregate, `None` when no query was added.
    pub fn metrics(&self) -> Option<Metrics> {
        if self.n == 0 {
            return None;
        }
        let n = self.n as f64;
        Some(Metrics {
            n: self.n,
            success: self.success / n,
            hits_at_1: self.hits / n,
            close: self.close / n,
            same_room: (self.same_room_n > 0).then(|| self.same_room / self.same_room_n as f64),
            same_room_n: self.same_room_n,
            error_m: (self.error_weight > 0.0).then(|| self.error_sum / self.error_weight),
            mrr: self.reciprocal_rank / n,
            unreachable: self.unreachable,
            room_accuracy: (self.room_n > 0).then(|| self.room_hits / self.room_n as f64),
            room_n: self.room_n,
            within: self.within.map(|w| w / n),
            median_error_m: weighted_median(&self.errors),
        })
    }
}

/// Overall, per-scan and per-kind accumulators for one row of a results table (one model
/// or baseline under one protocol and rerank mode).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Breakdown {
    /// Every query.
    pub overall: Accumulator,
    /// Queries by scan id, sorted.
    pub per_scan: BTreeMap<String, Accumulator>,
    /// Queries by kind (single, dialogue, negation), only the kinds that occur.
    pub per_kind: BTreeMap<QueryKind, Accumulator>,
}

impl Breakdown {
    /// An empty breakdown.
    pub fn new() -> Breakdown {
        Breakdown::default()
    }

    /// Adds a model query of `scan` of `kind`.
    pub fn add(&mut self, scan: &str, kind: QueryKind, o: &QueryOutcome) {
        self.overall.add(o);
        self.scan(scan).add(o);
        self.per_kind.entry(kind).or_default().add(o);
    }

    /// Adds a random-baseline query of `scan` of `kind`.
    pub fn add_expectation(&mut self, scan: &str, kind: QueryKind, e: &QueryExpectation) {
        self.overall.add_expectation(e);
        self.scan(scan).add_expectation(e);
        self.per_kind.entry(kind).or_default().add_expectation(e);
    }

    /// Adds everything in `other`.
    pub fn merge(&mut self, other: &Breakdown) {
        self.overall.merge(&other.overall);
        for (scan, acc) in &other.per_scan {
            self.scan(scan).merge(acc);
        }
        for (kind, acc) in &other.per_kind {
            self.per_kind.entry(*kind).or_default().merge(acc);
        }
    }

    fn scan(&mut self, scan: &str) -> &mut Accumulator {
        self.per_scan.entry(scan.to_string()).or_default()
    }
}
