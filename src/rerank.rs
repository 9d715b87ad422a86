//! Graph-distance reranking of a probability distribution over a scan's views.
//!
//! The model gives a distribution `P` over the views of one scan (softmax of the CLIP
//! scores); the argmax of `P` is the best guess only for hits@1. For the distance-based
//! metrics a better guess uses the scan's [`DistMatrix`] `D` (graph distance in metres).
//! `vlloc locate` calls [`rerank`] once per query and `vlloc eval` calls it (through
//! [`crate::eval`]) once per query and mode; neither this module nor its callers' hot path
//! does I/O here. Modes, with their CLI spellings ([`RerankMode`]'s `FromStr`/`Display`):
//!
//! | mode | criterion of view `v` | best | Bayes choice for |
//! |---|---|---|---|
//! | `none` | `P(v)` | highest | hits@1 |
//! | `expected-distance` | `E(v) = Σ_u P(u)·D'(u,v)` | lowest | mean error in metres |
//! | `within:R` | `W(v) = Σ_u P(u)·[D(u,v) < R]` | highest | "close" (R = 3 m) |
//! | `smooth:σ` | `S(v) = Σ_u P(u)·exp(−D(u,v)²/(2σ²))` | highest | a smoothed argmax |
//!
//! **Unreachable pairs** (views in different connected components, `D = INFINITY`):
//!
//! - `expected-distance` uses `D'(u,v) = min(D(u,v), penalty)`: an unreachable pair costs a
//!   finite **unreachable penalty** instead of infinity. With an infinite cost every view's
//!   expectation would be infinite as soon as any view of another component has `P > 0`,
//!   which softmax always gives, and the criterion would say nothing. The default penalty
//!   ([`default_unreachable_penalty`]) is the scan's diameter (largest finite distance)
//!   plus its longest nearest-neighbour step (the largest, over views, of the distance to
//!   the nearest other reachable view, i.e. one more hop): an unreachable view counts as
//!   strictly farther than the farthest reachable one, one step beyond it. When the scan
//!   has no finite distance between distinct views (one view, or only isolated views) the
//!   penalty is 1 m, which makes the criterion `1 − P(v)` (for `P` summing to 1): the
//!   argmax. [`rerank_with_penalty`] and [`Reranker::with_unreachable_penalty`] take an
//!   explicit penalty; `eval` computes it once from the whole scan so that a subset of
//!   candidates is scored with the same penalty as the full scan.
//! - `within:R`: unreachable is never within `R`.
//! - `smooth:σ`: an unreachable view contributes 0 (the kernel's limit at infinity).
//!
//! **Order** ([`Reranked::order`]): best criterion first; ties broken by higher `P`, then
//! by lower view index. The order is a total, deterministic function of the inputs.
//!
//! **Inputs**: `probs[v]` must be finite and non-negative ([`RerankError`] otherwise, never
//! a panic); they need not sum to 1 (every criterion is linear in `P`, so scaling `P`
//! scales the criterion and leaves the order unchanged). Probabilities that are all zero
//! carry no information and give view-index order. `R` and `σ` must be finite and positive.
//! Two numerical cut-offs, both far below f32 resolution: a probability below
//! `f32::MIN_POSITIVE` (~1.2e-38, i.e. 0 or subnormal) contributes nothing to the sums
//! (it still breaks ties), and a kernel weight that would be subnormal in f32 (beyond
//! ~13σ) is 0. Subnormal arithmetic is 10–100× slower on x86.
//!
//! **Cost**: every mode but `none` is one n×n matrix–vector product, written row by row:
//! `out += P(u) · f(row u)` over the row-major matrix (no allocation per element, no
//! symmetry assumed), a loop the compiler vectorises for `expected-distance` (a `min`) and
//! `within` (a compare and select); `smooth` sums in f64 so that products of small
//! probabilities and small weights are never subnormal. [`rerank`] computes `f` on the
//! fly, so `smooth` pays one `exp` per pair, and `expected-distance` one extra pass for the
//! default penalty; [`Reranker`] precomputes the transformed matrix once per scan and mode,
//! after which every mode is a plain multiply–add pass. Measured at n = 350 (release, one
//! core of this 2-core box, SSE2 baseline): `none` 8 µs, `within:3` 25 µs,
//! `expected-distance` 75 µs (36 µs with the penalty given, 28 µs prepared), `smooth:2`
//! 600–700 µs (53 µs prepared), the default penalty 40 µs.
use std::fmt;
use std::str::FromStr;

use crate::graph::DistMatrix;

/// How to turn a distribution over views into a ranking (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RerankMode {
    /// Rank by probability (`none`).
    None,
    /// Minimise the expected graph distance to the target (`expected-distance`).
    ExpectedDistance,
    /// Maximise the probability mass strictly within `radius_m` metres (`within:R`).
    Within {
        /// Radius in metres, finite and positive.
        radius_m: f32,
    },
    /// Maximise the Gaussian-smoothed probability (`smooth:SIGMA`).
    Smooth {
        /// Kernel width in metres, finite and positive.
        sigma_m: f32,
    },
}

impl RerankMode {
    /// The modes `vlloc eval` reports side by side by default: `none`,
    /// `expected-distance`, `within:3` (the paper's "close" radius) and `smooth:2`
    /// (about one view spacing, ~2.2 m in Matterport3D).
    pub const STANDARD: [RerankMode; 4] = [
        RerankMode::None,
        RerankMode::ExpectedDistance,
        RerankMode::Within { radius_m: 3.0 },
        RerankMode::Smooth { sigma_m: 2.0 },
    ];

    /// Whether a lower criterion is better (only `expected-distance`).
    pub fn lower_is_better(&self) -> bool {
        matches!(self, RerankMode::ExpectedDistance)
    }

    /// What the criterion value means, for table headers.
    pub fn criterion_name(&self) -> &'static str {
        match self {
            RerankMode::None => "probability",
            RerankMode::ExpectedDistance => "expected distance (m)",
            RerankMode::Within { .. } => "probability within radius",
            RerankMode::Smooth { .. } => "smoothed probability",
        }
    }

    /// Checks the mode's parameter (finite and positive).
    pub fn validate(&self) -> Result<(), RerankError> {
        let (name, value) = match *self {
            RerankMode::None | RerankMode::ExpectedDistance => return Ok(()),
            RerankMode::Within { radius_m } => ("radius", radius_m),
            RerankMode::Smooth { sigma_m } => ("sigma", sigma_m),
        };
        if value.is_finite() && value > 0.0 {
            Ok(())
        } else {
            Err(RerankError::InvalidParameter {
                mode: *self,
                name,
                value,
            })
        }
    }
}

impl fmt::Display for RerankMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RerankMode::None => f.write_str("none"),
            RerankMode::ExpectedDistance => f.write_str("expected-distance"),
            RerankMode::Within { radius_m } => write!(f, "within:{radius_m}"),
            RerankMode::Smooth { sigma_m } => write!(f, "smooth:{sigma_m}"),
        }
    }
}

impl serde::Serialize for RerankMode {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.collect_str(self)
    }
}

const EXPECTED_MODES: &str = "expected one of `none`, `expected-distance`, `within:R` \
     (R in metres, e.g. `within:3`) or `smooth:SIGMA` (SIGMA in metres, e.g. `smooth:2`)";

/// Why a rerank mode did not parse; its message says what was expected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid rerank mode `{input}`: {problem}")]
pub struct ParseRerankModeError {
    input: String,
    problem: String,
}

impl FromStr for RerankMode {
    type Err = ParseRerankModeError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = |problem: String| ParseRerankModeError {
            input: s.to_string(),
            problem,
        };
        let (name, arg) = match s.split_once(':') {
            Some((name, arg)) => (name, Some(arg)),
            None => (s, None),
        };
        let metres = |what: &str, example: &str| -> Result<f32, ParseRerankModeError> {
            let Some(arg) = arg else {
                return Err(err(format!(
                    "`{name}` needs {what} in metres: `{name}:{example}`"
                )));
            };
            match arg.trim().parse::<f32>() {
                Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
                Ok(_) => Err(err(format!(
                    "{what} must be a positive, finite number of metres, e.g. `{name}:{example}`"
                ))),
                Err(_) => Err(err(format!(
                    "{what} `{arg}` is not a number (metres, e.g. `{name}:{example}`)"
                ))),
            }
        };
        let no_arg = |mode: RerankMode| match arg {
            None => Ok(mode),
            Some(_) => Err(err(format!("`{name}` takes no parameter"))),
        };
        match name.trim() {
            "none" => no_arg(RerankMode::None),
            "expected-distance" => no_arg(RerankMode::ExpectedDistance),
            "within" => Ok(RerankMode::Within {
                radius_m: metres("a radius", "3")?,
            }),
            "smooth" => Ok(RerankMode::Smooth {
                sigma_m: metres("a kernel width", "2")?,
            }),
            _ => Err(err(EXPECTED_MODES.to_string())),
        }
    }
}

/// Why a distribution could not be reranked.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RerankError {
    /// `probs` and the distance matrix disagree on the number of views.
    #[error("{probs} probabilities for a distance matrix of {views} views")]
    LengthMismatch {
        /// Length of `probs`.
        probs: usize,
        /// Views in the matrix.
        views: usize,
    },
    /// A probability is NaN, infinite or negative.
    #[error("probability of view {index} is {value}: probabilities must be finite and >= 0")]
    InvalidProbability {
        /// View index.
        index: usize,
        /// The offending value.
        value: f32,
    },
    /// A mode's radius or sigma is not a positive finite number.
    #[error("rerank mode {mode}: {name} must be a positive, finite number of metres, got {value}")]
    InvalidParameter {
        /// The mode.
        mode: RerankMode,
        /// `radius` or `sigma`.
        name: &'static str,
        /// The value given.
        value: f32,
    },
    /// The unreachable penalty is not a positive finite number.
    #[error("unreachable penalty must be a positive, finite number of metres, got {0}")]
    InvalidPenalty(f32),
}

/// A reranked distribution: the criterion per view and the views best first.
#[derive(Debug, Clone, PartialEq)]
pub struct Reranked {
    /// The mode that produced it.
    pub mode: RerankMode,
    /// Criterion value per view, indexed like the input (see [`RerankMode`]; lower is
    /// better only for `expected-distance`).
    pub criterion: Vec<f32>,
    /// View indices, best first (ties: higher probability, then lower index).
    pub order: Vec<usize>,
}

impl Reranked {
    /// The chosen view, `None` for an empty scan.
    pub fn best(&self) -> Option<usize> {
        self.order.first().copied()
    }

    /// 1-based position of `view` in [`Reranked::order`] (its stable rank).
    pub fn rank_of(&self, view: usize) -> Option<usize> {
        self.order.iter().position(|&v| v == view).map(|i| i + 1)
    }

    /// Whether a lower criterion is better.
    pub fn lower_is_better(&self) -> bool {
        self.mode.lower_is_better()
    }
}

/// The default unreachable penalty of a scan in metres: its diameter (largest finite
/// distance) plus its longest nearest-neighbour step; 1 m when no two distinct views are
/// connected (see the module docs). One O(n²) pass.
pub fn default_unreachable_penalty(distances: &DistMatrix) -> f32 {
    let n = distances.len();
    let (mut diameter, mut step) = (0.0f32, 0.0f32);
    for a in 0..n {
        let row = distances.row(a);
        diameter = diameter.max(max_finite(row));
        let nearest = min_value(&row[..a]).min(min_value(&row[a + 1..]));
        if nearest.is_finite() {
            step = step.max(nearest);
        }
    }
    let penalty = diameter + step;
    if penalty.is_finite() && penalty > 0.0 {
        penalty
    } else {
        1.0
    }
}

const LANES: usize = 8;

/// Largest finite value (0 if none), in independent lanes so that it vectorises.
fn max_finite(values: &[f32]) -> f32 {
    let mut lanes = [0.0f32; LANES];
    let chunks = values.chunks_exact(LANES);
    let rest = chunks.remainder();
    for chunk in chunks {
        for (m, &d) in lanes.iter_mut().zip(chunk) {
            let x = if d < f32::INFINITY { d } else { 0.0 };
            *m = if x > *m { x } else { *m };
        }
    }
    for &d in rest {
        let x = if d < f32::INFINITY { d } else { 0.0 };
        lanes[0] = if x > lanes[0] { x } else { lanes[0] };
    }
    lanes.into_iter().fold(0.0, f32::max)
}

/// Smallest value (`INFINITY` if none), in independent lanes.
fn min_value(values: &[f32]) -> f32 {
    let mut lanes = [f32::INFINITY; LANES];
    let chunks = values.chunks_exact(LANES);
    let rest = chunks.remainder();
    for chunk in chunks {
        for (m, &d) in lanes.iter_mut().zip(chunk) {
            *m = if d < *m { d } else { *m };
        }
    }
    for &d in rest {
        lanes[0] = if d < lanes[0] { d } else { lanes[0] };
    }
    lanes.into_iter().fold(f32::INFINITY, f32::min)
}

/// Reranks `probs` (one value per view of `distances`) with `mode`, using the default
/// unreachable penalty for `expected-distance`.
pub fn rerank(
    probs: &[f32],
    distances: &DistMatrix,
    mode: &RerankMode,
) -> Result<Reranked, RerankError> {
    let penalty = match mode {
        RerankMode::ExpectedDistance => default_unreachable_penalty(distances),
        _ => 1.0,
    };
    rerank_with_penalty(probs, distances, mode, penalty)
}

/// [`rerank`] with an explicit unreachable penalty in metres (used by
/// `expected-distance` only, but checked for every mode).
pub fn rerank_with_penalty(
    probs: &[f32],
    distances: &DistMatrix,
    mode: &RerankMode,
    unreachable_penalty_m: f32,
) -> Result<Reranked, RerankError> {
    check_inputs(probs, distances.len(), mode, unreachable_penalty_m)?;
    let rows = |u: usize| distances.row(u);
    let criterion = match *mode {
        RerankMode::None => probs.to_vec(),
        RerankMode::ExpectedDistance => {
            let cap = unreachable_penalty_m;
            accumulate(probs, rows, |d| d.min(cap))
        }
        RerankMode::Within { radius_m } => accumulate(probs, rows, |d| within_weight(d, radius_m)),
        RerankMode::Smooth { sigma_m } => {
            let k = smooth_factor(sigma_m);
            accumulate_wide(probs, rows, |d| kernel(d, k))
        }
    };
    Ok(finish(*mode, probs, criterion))
}

/// A reranker prepared for one scan and mode: the transformed distance matrix is computed
/// once, so each [`Reranker::rerank`] is one multiply–add pass. Gives exactly (bit for
/// bit) the result of [`rerank_with_penalty`] with the same penalty.
#[derive(Debug, Clone)]
pub struct Reranker {
    mode: RerankMode,
    n: usize,
    penalty: f32,
    /// Row-major `f(D(u,v))` for the mode; empty for `none`.
    weights: Vec<f32>,
}

impl Reranker {
    /// Prepares `mode` on `distances` with the default unreachable penalty.
    pub fn new(distances: &DistMatrix, mode: &RerankMode) -> Result<Reranker, RerankError> {
        Reranker::with_unreachable_penalty(distances, mode, default_unreachable_penalty(distances))
    }

    /// Prepares `mode` on `distances` with an explicit unreachable penalty in metres.
    pub fn with_unreachable_penalty(
        distances: &DistMatrix,
        mode: &RerankMode,
        unreachable_penalty_m: f32,
    ) -> Result<Reranker, RerankError> {
        mode.validate()?;
        check_penalty(unreachable_penalty_m)?;
        let raw = distances.as_slice();
        let weights: Vec<f32> = match *mode {
            RerankMode::None => Vec::new(),
            RerankMode::ExpectedDistance => {
                raw.iter().map(|&d| d.min(unreachable_penalty_m)).collect()
            }
            RerankMode::Within { radius_m } => {
                raw.iter().map(|&d| within_weight(d, radius_m)).collect()
            }
            RerankMode::Smooth { sigma_m } => {
                let k = smooth_factor(sigma_m);
                raw.iter().map(|&d| kernel(d, k)).collect()
            }
        };
        Ok(Reranker {
            mode: *mode,
            n: distances.len(),
            penalty: unreachable_penalty_m,
            weights,
        })
    }

    /// The mode.
    pub fn mode(&self) -> RerankMode {
        self.mode
    }

    /// Number of views.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether it was prepared on an empty scan.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The unreachable penalty in metres it was prepared with.
    pub fn unreachable_penalty_m(&self) -> f32 {
        self.penalty
    }

    /// Reranks `probs` (one value per view).
    pub fn rerank(&self, probs: &[f32]) -> Result<Reranked, RerankError> {
        check_inputs(probs, self.n, &self.mode, self.penalty)?;
        let n = self.n;
        let rows = |u: usize| &self.weights[u * n..(u + 1) * n];
        let criterion = match self.mode {
            RerankMode::None => probs.to_vec(),
            RerankMode::ExpectedDistance | RerankMode::Within { .. } => {
                accumulate(probs, rows, |w| w)
            }
            RerankMode::Smooth { .. } => accumulate_wide(probs, rows, |w| w),
        };
        Ok(finish(self.mode, probs, criterion))
    }
}

fn check_penalty(penalty: f32) -> Result<(), RerankError> {
    if penalty.is_finite() && penalty > 0.0 {
        Ok(())
    } else {
        Err(RerankError::InvalidPenalty(penalty))
    }
}

fn check_inputs(
    probs: &[f32],
    views: usize,
    mode: &RerankMode,
    penalty: f32,
) -> Result<(), RerankError> {
    mode.validate()?;
    check_penalty(penalty)?;
    if probs.len() != views {
        return Err(RerankError::LengthMismatch {
            probs: probs.len(),
            views,
        });
    }
    if let Some((index, &value)) = probs
        .iter()
        .enumerate()
        .find(|(_, p)| !(p.is_finite() && **p >= 0.0))
    {
        return Err(RerankError::InvalidProbability { index, value });
    }
    Ok(())
}

#[inline(always)]
fn within_weight(d: f32, radius: f32) -> f32 {
    // INFINITY < radius is false: unreachable is never within.
    if d < radius { 1.0 } else { 0.0 }
}

fn smooth_factor(sigma: f32) -> f32 {
    -1.0 / (2.0 * sigma * sigma)
}

/// The Gaussian kernel weight of distance `d`; 0 when unreachable, and 0 where it would
/// be subnormal in f32 (`exp(−d²/2σ²) < f32::MIN_POSITIVE`, beyond ~13σ).
#[inline(always)]
fn kernel(d: f32, k: f32) -> f32 {
    let w = if d.is_finite() {
        (d * d * k).exp()
    } else {
        0.0
    };
    if w < f32::MIN_POSITIVE { 0.0 } else { w }
}

/// Rows with a probability below this contribute nothing (0 and subnormals: ≤ 1.2e-38 of
/// mass, far below f32 resolution of any criterion, and subnormal arithmetic is slow).
const NEGLIGIBLE: f32 = f32::MIN_POSITIVE;

/// `out[v] = Σ_u P(u) · f(M(u,v))` with `M` given row by row: accumulated as `out +=
/// P(u) · f(row u)` over the row-major matrix, so the inner loop is contiguous and
/// vectorisable (no symmetry of `M` is assumed).
#[inline(always)]
fn accumulate<'m>(
    probs: &[f32],
    rows: impl Fn(usize) -> &'m [f32],
    f: impl Fn(f32) -> f32,
) -> Vec<f32> {
    let mut out = vec![0.0f32; probs.len()];
    for (u, &p) in probs.iter().enumerate() {
        if p < NEGLIGIBLE {
            continue;
        }
        for (o, &m) in out.iter_mut().zip(rows(u)) {
            *o += p * f(m);
        }
    }
    out
}

/// [`accumulate`] with f64 sums, for the smoothing kernel: products of small
/// probabilities and small kernel weights would be subnormal (and slow) in f32.
#[inline(always)]
fn accumulate_wide<'m>(
    probs: &[f32],
    rows: impl Fn(usize) -> &'m [f32],
    f: impl Fn(f32) -> f32,
) -> Vec<f32> {
    let mut out = vec![0.0f64; probs.len()];
    for (u, &p) in probs.iter().enumerate() {
        if p < NEGLIGIBLE {
            continue;
        }
        let p = f64::from(p);
        for (o, &m) in out.iter_mut().zip(rows(u)) {
            *o += p * f64::from(f(m));
        }
    }
    out.into_iter().map(|x| x as f32).collect()
}

fn finish(mode: RerankMode, probs: &[f32], criterion: Vec<f32>) -> Reranked {
    let mut order: Vec<usize> = (0..probs.len()).collect();
    let lower = mode.lower_is_better();
    order.sort_unstable_by(|&a, &b| {
        let by_criterion = if lower {
            criterion[a].total_cmp(&criterion[b])
        } else {
            criterion[b].total_cmp(&criterion[a])
        };
        by_criterion
            .then_with(|| probs[b].total_cmp(&probs[a]))
            .then_with(|| a.cmp(&b))
    });
    Reranked {
        mode,
        criterion,
        order,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Edge;

    fn edge(a: usize, b: usize, length: f64) -> Edge {
        Edge { a, b, length }
    }

    /// A path 0 - 1 - 2 - ... with unit spacing.
    fn path(n: usize, step: f64) -> DistMatrix {
        let edges: Vec<Edge> = (1..n).map(|i| edge(i - 1, i, step)).collect();
        DistMatrix::shortest_paths(n, &edges)
    }

    fn order(probs: &[f32], d: &DistMatrix, mode: RerankMode) -> Vec<usize> {
        rerank(probs, d, &mode).unwrap().order
    }

    #[test]
    fn modes_parse_and_display_round_trip() {
        for (s, mode) in [
            ("none", RerankMode::None),
            ("expected-distance", RerankMode::ExpectedDistance),
            ("within:3", RerankMode::Within { radius_m: 3.0 }),
            ("within:2.5", RerankMode::Within { radius_m: 2.5 }),
            ("smooth:2", RerankMode::Smooth { sigma_m: 2.0 }),
        ] {
            assert_eq!(s.parse::<RerankMode>().unwrap(), mode);
            assert_eq!(mode.to_string(), s);
        }
        for mode in RerankMode::STANDARD {
            assert_eq!(mode.to_string().parse::<RerankMode>().unwrap(), mode);
            mode.validate().unwrap();
        }
        assert_eq!(
            serde_json::to_string(&RerankMode::Within { radius_m: 3.0 }).unwrap(),
            "\"within:3\""
        );
    }

    #[test]
    fn bad_modes_say_what_was_expected() {
        let msg = |s: &str| s.parse::<RerankMode>().unwrap_err().to_string();
        assert!(msg("argmax").contains("expected one of `none`, `expected-distance`"));
        assert!(msg("within").contains("`within:3`"), "{}", msg("within"));
        assert!(msg("within:x").contains("not a number"));
        assert!(msg("within:0").contains("positive"));
        assert!(msg("within:-1").contains("positive"));
        assert!(msg("within:inf").contains("finite"));
        assert!(msg("smooth:NaN").contains("finite"));
        assert!(msg("smooth").contains("`smooth:2`"));
        assert!(msg("none:1").contains("takes no parameter"));
        assert!(msg("").contains("expected one of"));
    }

    #[test]
    fn none_ranks_by_probability_ties_by_index() {
        let d = path(4, 1.0);
        assert_eq!(
            order(&[0.1, 0.4, 0.1, 0.4], &d, RerankMode::None),
            [1, 3, 0, 2]
        );
    }

    #[test]
    fn expected_distance_differs_from_argmax() {
        // Path of 5 views 2 m apart. View 0 has the single largest probability, but most
        // of the mass sits around view 3: the expected-distance choice is view 3.
        let d = path(5, 2.0);
        let p = [0.30, 0.0, 0.25, 0.25, 0.20];
        assert_eq!(order(&p, &d, RerankMode::None)[0], 0);
        let r = rerank(&p, &d, &RerankMode::ExpectedDistance).unwrap();
        // E(v) = Σ_u P(u)|u-v|·2 by hand.
        let by_hand: Vec<f32> = (0..5)
            .map(|v| {
                p.iter()
                    .enumerate()
                    .map(|(u, pu)| pu * 2.0 * (u as f32 - v as f32).abs())
                    .sum()
            })
            .collect();
        for (a, b) in r.criterion.iter().zip(&by_hand) {
            assert!((a - b).abs() < 1e-5, "{:?} vs {:?}", r.criterion, by_hand);
        }
        // E = [4.4, 2.8, 2.2, 2.6, 4.0]: the weighted median, view 2.
        assert_eq!(r.best(), Some(2));
        assert_eq!(r.order, [2, 3, 1, 4, 0]);
        assert!(r.lower_is_better());
    }

    #[test]
    fn within_picks_the_dense_cluster() {
        // Views 0..=3 are a tight cluster (1 m apart); view 4 is 10 m away on its own and
        // holds the single largest probability.
        let edges = [
            edge(0, 1, 1.0),
            edge(1, 2, 1.0),
            edge(2, 3, 1.0),
            edge(3, 4, 10.0),
        ];
        let d = DistMatrix::shortest_paths(5, &edges);
        let p = [0.18, 0.19, 0.19, 0.14, 0.30];
        assert_eq!(order(&p, &d, RerankMode::None)[0], 4);
        let r = rerank(&p, &d, &RerankMode::Within { radius_m: 3.0 }).unwrap();
        // W(1) = W(2) = 0.70 (all four cluster views within 2 m); tie broken by P, then index.
        assert!((r.criterion[1] - 0.70).abs() < 1e-6);
        assert!((r.criterion[2] - 0.70).abs() < 1e-6);
        assert!((r.criterion[4] - 0.30).abs() < 1e-6);
        assert_eq!(&r.order[..2], &[1, 2]);
        // Radius is strict: at exactly 1 m, neighbours are not within.
        let strict = rerank(&p, &d, &RerankMode::Within { radius_m: 1.0 }).unwrap();
        assert_eq!(strict.criterion, p.to_vec());
    }

    #[test]
    fn smoothing_matches_the_kernel_by_hand() {
        let d = path(3, 2.0);
        let p = [0.5, 0.2, 0.3];
        let r = rerank(&p, &d, &RerankMode::Smooth { sigma_m: 2.0 }).unwrap();
        let k = |dist: f32| (-dist * dist / 8.0).exp();
        let s1 = 0.5 * k(2.0) + 0.2 + 0.3 * k(2.0);
        let s0 = 0.5 + 0.2 * k(2.0) + 0.3 * k(4.0);
        assert!((r.criterion[1] - s1).abs() < 1e-6);
        assert!((r.criterion[0] - s0).abs() < 1e-6);
        // The middle view collects its neighbours' mass.
        assert_eq!(r.best(), Some(1));
    }

    #[test]
    fn unreachable_views_are_handled_explicitly() {
        // Component A = {0, 1, 2} on a 2 m path, component B = {3} isolated.
        let edges = [edge(0, 1, 2.0), edge(1, 2, 2.0)];
        let d = DistMatrix::shortest_paths(4, &edges);
        // Diameter 4 m + longest nearest-neighbour step 2 m.
        assert_eq!(default_unreachable_penalty(&d), 6.0);
        let p = [0.2, 0.2, 0.2, 0.4];
        // Argmax: the isolated view.
        assert_eq!(order(&p, &d, RerankMode::None)[0], 3);
        // Expected distance is finite everywhere: E(1) = 0.2·2 + 0.2·2 + 0.4·6 = 3.2,
        // E(3) = 0.6·6 = 3.6: the centre of the big component wins.
        let r = rerank(&p, &d, &RerankMode::ExpectedDistance).unwrap();
        assert!(r.criterion.iter().all(|c| c.is_finite()));
        assert!((r.criterion[1] - 3.2).abs() < 1e-5);
        assert!((r.criterion[3] - 3.6).abs() < 1e-5);
        assert_eq!(r.best(), Some(1));
        // A huge explicit penalty moves the choice to the isolated view (0.6·P ≥ 0.4·P).
        let far = rerank_with_penalty(&p, &d, &RerankMode::ExpectedDistance, 100.0).unwrap();
        assert_eq!(far.best(), Some(1));
        let far = rerank_with_penalty(
            &[0.1, 0.1, 0.1, 0.7],
            &d,
            &RerankMode::ExpectedDistance,
            100.0,
        )
        .unwrap();
        assert_eq!(far.best(), Some(3));
        // Within: never within across components; W(3) = 0.4, W(1) = 0.6 (radius 3).
        let w = rerank(&p, &d, &RerankMode::Within { radius_m: 3.0 }).unwrap();
        assert_eq!(w.criterion, vec![0.4, 0.6, 0.4, 0.4]);
        // Ties at 0.4 broken by P: view 3 first among them.
        assert_eq!(w.order, [1, 3, 0, 2]);
        // Smooth: the isolated view only keeps its own mass.
        let s = rerank(&p, &d, &RerankMode::Smooth { sigma_m: 2.0 }).unwrap();
        assert_eq!(s.criterion[3], 0.4);
    }

    #[test]
    fn only_isolated_views_fall_back_to_argmax() {
        let d = DistMatrix::shortest_paths(3, &[]);
        assert_eq!(default_unreachable_penalty(&d), 1.0);
        let p = [0.2, 0.5, 0.3];
        for mode in RerankMode::STANDARD {
            assert_eq!(order(&p, &d, mode), [1, 2, 0], "{mode}");
        }
        let one = DistMatrix::shortest_paths(1, &[]);
        for mode in RerankMode::STANDARD {
            assert_eq!(order(&[1.0], &one, mode), [0]);
        }
    }

    #[test]
    fn empty_and_degenerate_inputs_do_not_panic() {
        let empty = DistMatrix::shortest_paths(0, &[]);
        for mode in RerankMode::STANDARD {
            let r = rerank(&[], &empty, &mode).unwrap();
            assert_eq!(r.best(), None);
            assert_eq!(r.rank_of(0), None);
            let prepared = Reranker::new(&empty, &mode).unwrap();
            assert!(prepared.rerank(&[]).unwrap().order.is_empty());
        }
        let d = path(3, 1.0);
        // All-zero probabilities: index order.
        for mode in RerankMode::STANDARD {
            assert_eq!(order(&[0.0; 3], &d, mode), [0, 1, 2]);
        }
        let e = rerank(&[0.5, f32::NAN, 0.5], &d, &RerankMode::None).unwrap_err();
        assert!(matches!(
            e,
            RerankError::InvalidProbability { index: 1, .. }
        ));
        assert!(e.to_string().contains("finite"));
        let e = rerank(&[0.5, -0.1, 0.5], &d, &RerankMode::ExpectedDistance).unwrap_err();
        assert!(matches!(
            e,
            RerankError::InvalidProbability { index: 1, .. }
        ));
        let e = rerank(
            &[0.5, f32::INFINITY, 0.5],
            &d,
            &RerankMode::ExpectedDistance,
        );
        assert!(e.is_err());
        let e = rerank(&[0.5, 0.5], &d, &RerankMode::None).unwrap_err();
        assert_eq!(e, RerankError::LengthMismatch { probs: 2, views: 3 });
        let bad = RerankMode::Within { radius_m: f32::NAN };
        assert!(matches!(
            rerank(&[0.2, 0.3, 0.5], &d, &bad),
            Err(RerankError::InvalidParameter { name: "radius", .. })
        ));
        assert!(Reranker::new(&d, &RerankMode::Smooth { sigma_m: 0.0 }).is_err());
        assert!(rerank_with_penalty(&[0.2, 0.3, 0.5], &d, &RerankMode::None, -1.0).is_err());
    }

    #[test]
    fn prepared_reranker_is_bit_identical() {
        // Two components and uneven probabilities.
        let edges = [
            edge(0, 1, 1.3),
            edge(1, 2, 2.1),
            edge(2, 3, 0.7),
            edge(1, 3, 2.5),
            edge(4, 5, 1.9),
        ];
        let d = DistMatrix::shortest_paths(7, &edges);
        let p = [0.05, 0.2, 0.1, 0.15, 0.3, 0.12, 0.08];
        for mode in RerankMode::STANDARD
            .into_iter()
            .chain([RerankMode::Within { radius_m: 2.2 }])
        {
            let prepared = Reranker::new(&d, &mode).unwrap();
            assert_eq!(
                prepared.rerank(&p).unwrap(),
                rerank(&p, &d, &mode).unwrap(),
                "{mode}"
            );
        }
    }

    #[test]
    fn scaling_probabilities_keeps_the_order() {
        let d = path(6, 1.7);
        let p = [0.1, 0.05, 0.3, 0.2, 0.25, 0.1];
        let scaled: Vec<f32> = p.iter().map(|x| x * 8.0).collect();
        for mode in RerankMode::STANDARD {
            assert_eq!(order(&p, &d, mode), order(&scaled, &d, mode), "{mode}");
        }
    }

    #[test]
    fn tiny_probabilities_and_far_views() {
        // Views 100 m apart and σ = 1 m: every cross weight is below f32's normal range.
        let d = path(3, 100.0);
        let p = [1e-40, 0.5, 0.5]; // a subnormal probability
        let s = rerank(&p, &d, &RerankMode::Smooth { sigma_m: 1.0 }).unwrap();
        assert_eq!(s.criterion, [0.0, 0.5, 0.5]);
        assert_eq!(s.order, [1, 2, 0]);
        let e = rerank(&p, &d, &RerankMode::ExpectedDistance).unwrap();
        assert_eq!(e.criterion, [150.0, 50.0, 50.0]);
        assert_eq!(e.order, [1, 2, 0]);
        // Only subnormal mass: ties everywhere, broken by P then index.
        let s = rerank(
            &[1e-40, 2e-40, 0.0],
            &d,
            &RerankMode::Within { radius_m: 3.0 },
        )
        .unwrap();
        assert_eq!(s.order, [1, 0, 2]);
    }
}
