//! A model's calibration for conversations: the temperature of fused turns and the curve that
//! turns a phrase's CLIP score into the probability that what it names is visible.
//!
//! Both are fitted per model on synthetic *validation* buildings (never the held-out ones the
//! quality figures come from) by `vlloc calibrate`, and stored beside the model as
//! `calibration.json` ([`CALIBRATION_FILE`]), with the fingerprint of the model they were
//! fitted for: a calibration of another model is not used.
//!
//! **Turn temperature.** Fused turns are treated as independent evidence
//! ([`super::fusion`]), which over-counts turns that repeat each other. One temperature T for
//! queries of several parts, λ = logit_scale / T, is fitted by maximising the log-likelihood
//! of the true view over dialogue queries ([`fit_turn_temperature`]: a golden-section search
//! on ln T, the log-likelihood being smooth and, in practice, unimodal in it). A query of one
//! part keeps the paper's softmax (T = 1).
//!
//! **Visibility.** q(c | v), the probability that c ("a piano") is visible from view v, is a
//! logistic curve over the phrase's score, q = σ(a·s + b) ([`Logistic`]), fitted by maximum
//! likelihood under a wide Gaussian prior ([`fit_logistic`]: Newton's method with step
//! halving; the prior keeps separable data, such as a thing annotated in exactly the rooms
//! where it is seen, from an infinitely steep curve) on pairs (score of "a c" against v, whether the synthetic renderer
//! drew c in v) from `facts.jsonl`. A category with enough pairs of both kinds
//! ([`MIN_PAIRS_PER_CLASS`]) gets a curve of its own; every other phrase uses the shared
//! curve fitted on all pairs. Where the validation buildings annotate their objects, the same
//! curves are also fitted with what the building's annotation says of c at v
//! ([`Calibration::annotated`], [`Placement`], [`super::annotation`]): whether its `.house`
//! objects put c in v's room, how near and how large the nearest and the largest-looking of
//! them are there; else whether one is in another room of v's level, and whether v has a
//! panorama of that room in sight (the connectivity's lines of sight: the doorways a view
//! looks through), and how near that panorama stands to it. A negated phrase then
//! weighs a view by 1 − q ([`Logistic::log_absent`]), a structured yes by q
//! ([`Logistic::log_present`]).
//!
//! Without a calibration (a model nobody calibrated) fused turns use T = 1 and negated phrases
//! are not used at all: a made-up curve could count a denial for what it denies.
use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// The calibration's file name in a model directory.
pub const CALIBRATION_FILE: &str = "calibration.json";

/// The format version written and understood.
pub const CALIBRATION_FORMAT: u32 = 1;

/// The fewest visible and the fewest not-visible pairs a category needs for a curve of its
/// own; with fewer, its curve would follow a handful of views.
pub const MIN_PAIRS_PER_CLASS: usize = 30;

/// The turn temperatures searched: far outside them the posterior is a point or uniform.
pub const TURN_TEMPERATURE_RANGE: (f64, f64) = (0.05, 50.0);

/// A model's calibration (`calibration.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// [`CALIBRATION_FORMAT`].
    pub format: u32,
    /// The content fingerprint of the model it was fitted for.
    pub model_fingerprint: String,
    /// T for queries of several parts (turns, or the parts of a long description).
    pub turn_temperature: f64,
    /// q(phrase | view) from the phrase's score alone.
    pub visibility: Visibility,
    /// q(phrase | view) from the score and the building's annotated objects, for scans that
    /// have them; fitted only when the validation buildings do.
    #[serde(default)]
    pub annotated: Option<Visibility>,
    /// What it was fitted on, for people.
    pub fitted_on: FittedOn,
}

impl Calibration {
    /// Why its values cannot be used (another format, a temperature outside
    /// [`TURN_TEMPERATURE_RANGE`], a curve that is not finite or out of range), if so.
    pub fn check(&self) -> Result<(), String> {
        if self.format != CALIBRATION_FORMAT {
            return Err(format!(
                "calibration format {} is not the {CALIBRATION_FORMAT} this vlloc reads; refit \
                 it with vlloc calibrate",
                self.format
            ));
        }
        let (lo, hi) = TURN_TEMPERATURE_RANGE;
        if !(lo..=hi).contains(&self.turn_temperature) {
            return Err(format!(
                "turn_temperature {} is outside {lo}..={hi}",
                self.turn_temperature
            ));
        }
        for visibility in std::iter::once(&self.visibility).chain(&self.annotated) {
            let curves = std::iter::once(("shared", &visibility.shared))
                .chain(visibility.categories.iter().map(|(c, l)| (c.as_str(), l)));
            for (name, curve) in curves {
                if !curve.is_sane() {
                    return Err(format!(
                        "the visibility curve of {name:?} (a {}, b {}, room {}) is not finite \
                         or has a parameter over {MAX_CURVE_PARAMETER:e} in size; refit it with \
                         vlloc calibrate",
                        curve.a, curve.b, curve.room
                    ));
                }
            }
        }
        Ok(())
    }
}

/// The data a calibration was fitted on (the default: nothing, for a calibration made by hand).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FittedOn {
    /// The index and the facts file, as given.
    pub data: String,
    /// Views with facts and a vector.
    pub views: usize,
    /// Dialogue queries the temperature was fitted on.
    pub dialogues: usize,
    /// Mean log-likelihood of the true view over them at T = 1 and at the fitted T.
    pub dialogue_log_likelihood: [f64; 2],
    /// (score, visible) pairs the curves were fitted on.
    pub pairs: usize,
    /// Mean log-loss of the shared curve over them.
    pub visibility_log_loss: f64,
    /// Mean log-loss of the annotated shared curve over them (when fitted).
    #[serde(default)]
    pub annotated_log_loss: Option<f64>,
    /// Mean log-loss of the base rate alone (the same q for every view): what the scores add
    /// is the gap to it.
    pub visibility_base_log_loss: f64,
}

/// q(c | v) = σ(a·s + b + w·x) over the score s of c's phrase against v and, for the curves
/// that use the building's annotation, what its `.house` objects and lines of sight say of c
/// at v ([`Placement`]: whether c is in v's room, how near and how large it looks
/// there, whether it is elsewhere on v's level and in sight through a doorway); every weight
/// of w is 0 for the curves of the score alone.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Logistic {
    /// Slope per unit of cosine.
    pub a: f64,
    /// Intercept.
    pub b: f64,
    /// Weight of "the annotation puts it in the view's room" (0: not used).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub room: f64,
    /// Weight per metre from the view to the nearest of them in its room, capped at
    /// [`MAX_DISTANCE_M`] (0: not used; negative when nearer things are seen more often).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub distance: f64,
    /// Weight of the apparent size of the largest-looking of them in the view's room
    /// ([`apparent_size`]).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub size: f64,
    /// Weight of "not in the view's room, but in another room on its level".
    #[serde(default, skip_serializing_if = "is_zero")]
    pub on_level: f64,
    /// Weight of the apparent size of the largest-looking of those on the level.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub on_level_size: f64,
    /// Weight of "the view sees a panorama of such a room" (the connectivity's `visible`).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub in_sight: f64,
    /// Weight per metre from such a thing to the nearest panorama of its room in sight,
    /// capped at [`MAX_DISTANCE_M`].
    #[serde(default, skip_serializing_if = "is_zero")]
    pub sight_distance: f64,
}

/// Distances to an annotated thing count up to this many metres: beyond, a thing in the same
/// room is as (un)likely to be seen as at this distance.
pub const MAX_DISTANCE_M: f64 = 10.0;

/// The number of a curve's parameters: a, b and the weights of the placement's features.
const PARAMETERS: usize = 2 + FEATURES;

/// The number of a placement's features (`Placement::features`).
const FEATURES: usize = 7;

/// What a building's annotation says about a thing at a view ([`super::annotation`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Placement {
    /// The annotation puts the thing in the view's room.
    pub in_room: bool,
    /// Metres (horizontal) from the view to the nearest of them in its room; 0 when not in
    /// it (and for a room type: a person in the room is in it).
    pub distance_m: f64,
    /// [`apparent_size`] of the largest-looking of them in the view's room or, when none is
    /// there, on its level; 0 when neither.
    pub apparent: f64,
    /// Not in the view's room, but in another room on the view's level.
    pub on_level: bool,
    /// Of those, the metres from one to the nearest panorama of its room that the view has
    /// in sight, the least such; `None` when the view sees none of their rooms' panoramas.
    pub in_sight_m: Option<f64>,
}

impl Placement {
    /// Not in the view's room nor on its level (or: no annotation to tell).
    pub const OUTSIDE: Placement = Placement {
        in_room: false,
        distance_m: 0.0,
        apparent: 0.0,
        on_level: false,
        in_sight_m: None,
    };

    /// In the view's room, the nearest `distance_m` away, of apparent size 0 (about a chair
    /// 0.9 m away; for tests and for curves fitted before sizes were, which do not weigh it).
    pub fn inside(distance_m: f64) -> Placement {
        Placement {
            in_room: true,
            distance_m,
            ..Placement::OUTSIDE
        }
    }

    /// The room itself, for a room type the person is in: 0 m away and as large as anything
    /// looks (the top of [`APPARENT_SIZE_RANGE`], a box seen from inside).
    pub fn in_the_room() -> Placement {
        Placement {
            apparent: APPARENT_SIZE_RANGE.1,
            ..Placement::inside(0.0)
        }
    }

    /// The curve's inputs beside the score, in the order of [`Logistic`]'s weights.
    fn features(&self) -> [f64; FEATURES] {
        let capped = |d: f64| d.clamp(0.0, MAX_DISTANCE_M);
        if self.in_room {
            [
                1.0,
                capped(self.distance_m),
                self.apparent,
                0.0,
                0.0,
                0.0,
                0.0,
            ]
        } else if self.on_level {
            let (seen, metres) = self.in_sight_m.map_or((0.0, 0.0), |d| (1.0, capped(d)));
            [0.0, 0.0, 0.0, 1.0, self.apparent, seen, metres]
        } else {
            [0.0; FEATURES]
        }
    }
}

/// The smallest and largest [`apparent_size`]: a box with no extent, or one seen from inside.
pub const APPARENT_SIZE_RANGE: (f64, f64) = (-12.0, 4.0);

/// How large a box looks from a camera `offset` from its centre (metres, camera to box), as
/// the log of its projected area over the squared distance (a solid angle, up to a constant
/// the curve's weights absorb), the distance at least half a metre: the renderer of a
/// panorama draws what covers enough of its sphere, and so does a camera. The box has radii
/// `half_extents` along `axes` (its first two; `None`: the building's x and y), so a flat
/// thing on a wall is large face on and a sliver from beside it.
pub fn apparent_size(half_extents: [f64; 3], axes: Option<[[f64; 3]; 2]>, offset: [f64; 3]) -> f64 {
    apparent_size_of(BoxFaces::new(half_extents, axes).projected_over_squared_distance(offset))
}

/// A box's three axes and the areas of its faces across them, for
/// [`BoxFaces::projected_over_squared_distance`] from many cameras.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxFaces {
    axes: [[f64; 3]; 3],
    areas: [f64; 3],
}

impl BoxFaces {
    /// The box of radii `half_extents` along `axes` (the first two, unit vectors; `None`: the
    /// building's x and y); the third axis is their cross product.
    pub fn new(half_extents: [f64; 3], axes: Option<[[f64; 3]; 2]>) -> BoxFaces {
        let [a0, a1] = axes.unwrap_or([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);
        let a2 = [
            a0[1] * a1[2] - a0[2] * a1[1],
            a0[2] * a1[0] - a0[0] * a1[2],
            a0[0] * a1[1] - a0[1] * a1[0],
        ];
        let [x, y, z] = half_extents;
        // The face across axis k is 2 r_i by 2 r_j; kept finite, so that a box too large to
        // measure, seen square on (its side faces at cosine 0), looks the largest, not NaN.
        BoxFaces {
            axes: [a0, a1, a2],
            areas: [4.0 * y * z, 4.0 * x * z, 4.0 * x * y].map(|a| a.clamp(0.0, f64::MAX)),
        }
    }

    /// The box's area projected along `offset` (camera to centre), over the squared length
    /// of `offset` (at least a quarter of a square metre), before [`apparent_size`] takes its
    /// log: monotonic in it, so the largest-looking of several boxes is the one of the
    /// largest ratio. A convex box's projection is the sum of its faces' areas times the
    /// cosines of the angles they make with the line of sight; from its very centre every
    /// face counts whole.
    pub fn projected_over_squared_distance(&self, offset: [f64; 3]) -> f64 {
        self.squared_ratio(offset).sqrt()
    }

    /// The square of [`BoxFaces::projected_over_squared_distance`], which needs no square
    /// root: the largest-looking of many boxes is found on it, and one root taken.
    pub fn squared_ratio(&self, offset: [f64; 3]) -> f64 {
        let squared: f64 = offset.iter().map(|x| x * x).sum();
        if squared <= 1e-18 {
            let whole: f64 = self.areas.iter().sum::<f64>() / 0.25;
            return whole * whole;
        }
        // Σ |a_k · offset| A_k is the projection times the offset's length.
        let scaled: f64 = self
            .axes
            .iter()
            .zip(self.areas)
            .map(|(a, area)| (a[0] * offset[0] + a[1] * offset[1] + a[2] * offset[2]).abs() * area)
            .sum();
        let floor = squared.max(0.25);
        scaled * scaled / (squared * floor * floor)
    }
}

/// [`apparent_size`] of a [`BoxFaces::projected_over_squared_distance`] ratio.
pub fn apparent_size_of(ratio: f64) -> f64 {
    let (lo, hi) = APPARENT_SIZE_RANGE;
    let size = ratio.ln();
    if size.is_nan() {
        lo
    } else {
        size.clamp(lo, hi)
    }
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl Logistic {
    /// The curve a·s + b of the score alone.
    pub fn of_score(a: f64, b: f64) -> Logistic {
        Logistic::from_parameters([a, b, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    }

    /// (a, b, then the features' weights).
    fn parameters(&self) -> [f64; PARAMETERS] {
        [
            self.a,
            self.b,
            self.room,
            self.distance,
            self.size,
            self.on_level,
            self.on_level_size,
            self.in_sight,
            self.sight_distance,
        ]
    }

    /// The curve of [`Logistic::parameters`].
    fn from_parameters(w: [f64; PARAMETERS]) -> Logistic {
        Logistic {
            a: w[0],
            b: w[1],
            room: w[2],
            distance: w[3],
            size: w[4],
            on_level: w[5],
            on_level_size: w[6],
            in_sight: w[7],
            sight_distance: w[8],
        }
    }

    fn logit(&self, s: f64, at: Placement) -> f64 {
        let w = self.parameters();
        let x = inputs(s, &at);
        w.iter().zip(x).map(|(w, x)| w * x).sum()
    }

    /// q at score `s`, where the annotation places the thing `at`.
    pub fn probability(&self, s: f64, at: Placement) -> f64 {
        sigmoid(self.logit(s, at))
    }

    /// ln(1 − q), exact where q is within rounding of 1.
    pub fn log_absent(&self, s: f64, at: Placement) -> f64 {
        -softplus(self.logit(s, at))
    }

    /// ln q, exact where q is within rounding of 0.
    pub fn log_present(&self, s: f64, at: Placement) -> f64 {
        -softplus(-self.logit(s, at))
    }
}

/// A curve's inputs in the order of its parameters: the score, 1, the features.
fn inputs(s: f64, at: &Placement) -> [f64; PARAMETERS] {
    let mut x = [0.0; PARAMETERS];
    x[0] = s;
    x[1] = 1.0;
    x[2..].copy_from_slice(&at.features());
    x
}

/// One fitting example: a phrase's score against a view, where the building's annotation
/// places the thing there ([`Placement`]), and whether the view shows it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pair {
    /// The phrase's cosine with the view.
    pub score: f64,
    /// What the annotation says about the thing at the view.
    pub at: Placement,
    /// The view shows it (the label).
    pub visible: bool,
}

/// The visibility curves: one per category with enough data, and a shared one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Visibility {
    /// Fitted on every pair.
    pub shared: Logistic,
    /// Per category name ("piano", "window", "kitchen"), where it had enough pairs.
    pub categories: BTreeMap<String, Logistic>,
}

/// A phrase without a leading article or quantifier, in lower case; `None` when that leaves
/// nothing.
fn category_of(phrase: &str) -> Option<String> {
    let lower = phrase.trim().to_lowercase();
    let bare = ["a ", "an ", "the ", "any ", "some "]
        .iter()
        .find_map(|a| lower.strip_prefix(a))
        .unwrap_or(&lower)
        .trim();
    (!bare.is_empty()).then(|| bare.to_string())
}

impl Visibility {
    /// The category names (as facts.jsonl spells them) a phrase may stand for, most literal
    /// first: without its article, then singulars of a plural ("boxes" → "boxe", "box").
    pub fn candidates(phrase: &str) -> Vec<String> {
        let Some(bare) = category_of(phrase) else {
            return Vec::new();
        };
        let mut out = vec![bare.clone()];
        for (suffix, replace) in [("ies", "y"), ("es", ""), ("s", "")] {
            if let Some(stem) = bare.strip_suffix(suffix) {
                out.push(format!("{stem}{replace}"));
            }
        }
        out
    }

    /// The curve for a phrase: its category's when the phrase names one ("a piano",
    /// "pianos", "the kitchen"; tried as [`Visibility::candidates`] gives them), else the
    /// shared one.
    pub fn curve(&self, phrase: &str) -> &Logistic {
        Self::candidates(phrase)
            .iter()
            .find_map(|c| self.categories.get(c))
            .unwrap_or(&self.shared)
    }
}

/// σ(z), without overflow for large |z|.
pub fn sigmoid(z: f64) -> f64 {
    if z >= 0.0 {
        1.0 / (1.0 + (-z).exp())
    } else {
        let e = z.exp();
        e / (1.0 + e)
    }
}

/// ln(1 + e^z), without overflow for large z and exact for very negative z.
pub fn softplus(z: f64) -> f64 {
    if z > 30.0 {
        z + (-z).exp()
    } else {
        z.exp().ln_1p()
    }
}

/// The standard deviations of the Gaussian prior on a curve's parameters (a, b, then the
/// features' weights): wide next to what the data fit (slopes of a few to a few tens per unit
/// of cosine, an annotation weight of a few), so that with 30 or more pairs of each kind the
/// data decide, yet finite when the pairs are separable (a thing annotated in exactly the
/// rooms where it is seen), where the maximum-likelihood curve is infinitely steep.
const PRIOR_SD: [f64; PARAMETERS] = [100.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0];

/// The largest curve parameter a calibration may carry: the prior keeps fitted ones far
/// below it, so a larger one is a damaged file (or a fit by another tool) and is refused.
pub const MAX_CURVE_PARAMETER: f64 = 1e4;

/// The maximum a-posteriori logistic curve over pairs, of the score alone or (`with_annotation`) of
/// the score and the annotation, under the Gaussian prior [`PRIOR_SD`]: Newton's method with
/// step halving, the penalised log-likelihood being strictly concave. `None` without pairs of
/// both kinds.
pub fn fit_logistic(pairs: &[Pair], with_annotation: bool) -> Option<Logistic> {
    let positives = pairs.iter().filter(|p| p.visible).count();
    if positives == 0 || positives == pairs.len() {
        return None;
    }
    let n = pairs.len() as f64;
    let dims = if with_annotation { PARAMETERS } else { 2 };
    let precision = PRIOR_SD.map(|sd| 1.0 / (sd * sd));
    let features: Vec<[f64; PARAMETERS]> = pairs.iter().map(|p| inputs(p.score, &p.at)).collect();
    let objective = |w: &[f64; PARAMETERS]| -> f64 {
        let fit: f64 = pairs
            .iter()
            .zip(&features)
            .map(|(p, x)| {
                let z: f64 = (0..dims).map(|k| w[k] * x[k]).sum();
                // ln σ(z) or ln(1 − σ(z)), without overflow.
                if p.visible {
                    -softplus(-z)
                } else {
                    -softplus(z)
                }
            })
            .sum();
        fit - (0..dims)
            .map(|k| 0.5 * precision[k] * w[k] * w[k])
            .sum::<f64>()
    };
    // Start at the base rate with no slope and no weights.
    let rate = positives as f64 / n;
    let mut w = [0.0; PARAMETERS];
    w[1] = (rate / (1.0 - rate)).ln();
    let mut current = objective(&w);
    for _ in 0..100 {
        let mut grad = [0.0; PARAMETERS];
        let mut hess = [[0.0; PARAMETERS]; PARAMETERS];
        for k in 0..dims {
            grad[k] = -precision[k] * w[k];
            hess[k][k] = precision[k];
        }
        for (p, x) in pairs.iter().zip(&features) {
            let z: f64 = (0..dims).map(|k| w[k] * x[k]).sum();
            let q = sigmoid(z);
            let r = f64::from(u8::from(p.visible)) - q;
            let h = q * (1.0 - q);
            for i in 0..dims {
                grad[i] += r * x[i];
                for j in 0..dims {
                    hess[i][j] += h * x[i] * x[j];
                }
            }
        }
        let Some(step) = solve(&hess, &grad, dims) else {
            break;
        };
        // A full Newton step can overshoot where the curve saturates: halve it until the
        // objective does not get worse.
        let mut scale = 1.0;
        let mut moved = false;
        for _ in 0..40 {
            let mut next = w;
            for k in 0..dims {
                next[k] += scale * step[k];
            }
            let value = objective(&next);
            if value >= current {
                w = next;
                current = value;
                moved = true;
                break;
            }
            scale *= 0.5;
        }
        if !moved || step[..dims].iter().all(|d| (scale * d).abs() < 1e-10) {
            break;
        }
    }
    let curve = Logistic::from_parameters(w);
    curve.is_sane().then_some(curve)
}

impl Logistic {
    /// Finite, and no parameter over [`MAX_CURVE_PARAMETER`] in size.
    pub fn is_sane(&self) -> bool {
        self.parameters()
            .iter()
            .all(|x| x.is_finite() && x.abs() <= MAX_CURVE_PARAMETER)
    }
}

/// The solution x of H x = g for the leading `dims` × `dims` block (Gaussian elimination with
/// partial pivoting); `None` when it is singular.
fn solve(
    h: &[[f64; PARAMETERS]; PARAMETERS],
    g: &[f64; PARAMETERS],
    dims: usize,
) -> Option<[f64; PARAMETERS]> {
    const COLUMNS: usize = PARAMETERS + 1;
    let mut m = [[0.0; COLUMNS]; PARAMETERS];
    for i in 0..dims {
        m[i][..dims].copy_from_slice(&h[i][..dims]);
        m[i][PARAMETERS] = g[i];
    }
    for col in 0..dims {
        let pivot = (col..dims).max_by(|&a, &b| m[a][col].abs().total_cmp(&m[b][col].abs()))?;
        if m[pivot][col].abs() <= 1e-300 || m[pivot][col].is_nan() {
            return None;
        }
        m.swap(col, pivot);
        let pivot_row = m[col];
        for (row, line) in m.iter_mut().enumerate().take(dims) {
            if row != col {
                let f = line[col] / pivot_row[col];
                for (x, p) in line.iter_mut().zip(pivot_row).skip(col) {
                    *x -= f * p;
                }
            }
        }
    }
    let mut x = [0.0; PARAMETERS];
    for i in 0..dims {
        x[i] = m[i][PARAMETERS] / m[i][i];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// The mean log-loss of the base rate over pairs: the entropy of the visible fraction.
pub fn base_rate_log_loss(pairs: &[Pair]) -> f64 {
    let n = pairs.len().max(1) as f64;
    let p = pairs.iter().filter(|p| p.visible).count() as f64 / n;
    if p <= 0.0 || p >= 1.0 {
        return 0.0;
    }
    -(p * p.ln() + (1.0 - p) * (1.0 - p).ln())
}

/// The mean log-loss of a curve over pairs (lower is better; ln 2 is a coin).
pub fn log_loss(curve: &Logistic, pairs: &[Pair]) -> f64 {
    let total: f64 = pairs
        .iter()
        .map(|p| {
            let z = curve.logit(p.score, p.at);
            // −ln σ(z) = softplus(−z); −ln(1 − σ(z)) = softplus(z).
            if p.visible { softplus(-z) } else { softplus(z) }
        })
        .sum();
    total / pairs.len().max(1) as f64
}

/// One dialogue for the temperature fit: each part's scores of the candidate views, and the
/// index of the true view among them.
#[derive(Debug, Clone)]
pub struct FusedExample {
    /// `scores[k][v]`: part k's cosine with candidate v.
    pub scores: Vec<Vec<f32>>,
    /// The true view's index in the candidates.
    pub target: usize,
}

/// The mean log-probability of the true view over `examples` at temperature `t`.
pub fn mean_log_likelihood(examples: &[FusedExample], logit_scale: f64, t: f64) -> f64 {
    let scale = logit_scale / t;
    let total: f64 = examples
        .iter()
        .map(|e| {
            let views = e.scores.first().map_or(0, Vec::len);
            let fused: Vec<f64> = (0..views)
                .map(|v| e.scores.iter().map(|p| scale * f64::from(p[v])).sum())
                .collect();
            fused[e.target] - super::fusion::log_sum_exp(fused.iter().copied())
        })
        .sum();
    total / examples.len().max(1) as f64
}

/// The temperature in [`TURN_TEMPERATURE_RANGE`] that maximises [`mean_log_likelihood`]:
/// a golden-section search on ln T to a relative precision of 1e-4. 1 without examples.
pub fn fit_turn_temperature(examples: &[FusedExample], logit_scale: f64) -> f64 {
    if examples.is_empty() {
        return 1.0;
    }
    let f = |ln_t: f64| -mean_log_likelihood(examples, logit_scale, ln_t.exp());
    let (mut lo, mut hi) = (TURN_TEMPERATURE_RANGE.0.ln(), TURN_TEMPERATURE_RANGE.1.ln());
    let g = (5f64.sqrt() - 1.0) / 2.0;
    let (mut x1, mut x2) = (hi - g * (hi - lo), lo + g * (hi - lo));
    let (mut f1, mut f2) = (f(x1), f(x2));
    while hi - lo > 1e-4 {
        if f1 <= f2 {
            hi = x2;
            x2 = x1;
            f2 = f1;
            x1 = hi - g * (hi - lo);
            f1 = f(x1);
        } else {
            lo = x1;
            x1 = x2;
            f1 = f2;
            x2 = lo + g * (hi - lo);
            f2 = f(x2);
        }
    }
    ((lo + hi) / 2.0).exp()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_curve_fitted_before_sizes_and_sight_reads_them_as_nothing() {
        let old: Logistic =
            serde_json::from_str(r#"{"a":10,"b":-2,"room":4,"distance":-0.5}"#).unwrap();
        assert_eq!((old.size, old.on_level, old.in_sight), (0.0, 0.0, 0.0));
        let seen_through_a_door = Placement {
            on_level: true,
            apparent: -1.0,
            in_sight_m: Some(1.0),
            ..Placement::OUTSIDE
        };
        assert_eq!(
            old.probability(0.2, seen_through_a_door),
            old.probability(0.2, Placement::OUTSIDE)
        );
        let large = Placement {
            apparent: 2.0,
            ..Placement::inside(3.0)
        };
        assert_eq!(
            old.probability(0.2, large),
            old.probability(0.2, Placement::inside(3.0))
        );
        // And a curve without them writes none of them.
        let text = serde_json::to_string(&old).unwrap();
        assert_eq!(text, r#"{"a":10.0,"b":-2.0,"room":4.0,"distance":-0.5}"#);
    }

    #[test]
    fn apparent_size_grows_with_the_box_and_falls_with_distance_within_its_range() {
        let chair = [0.25; 3];
        let away = |m: f64| [m, 0.0, 0.0];
        let size = |r, m| apparent_size(r, None, away(m));
        assert!(size(chair, 1.0) > size(chair, 3.0));
        assert!(size([0.5; 3], 3.0) > size(chair, 3.0));
        assert_eq!(size(chair, 0.1), size(chair, 0.5), "at least 0.5 m");
        let (lo, hi) = APPARENT_SIZE_RANGE;
        assert_eq!(size([0.0; 3], 2.0), lo, "no extent");
        assert_eq!(size([1e6; 3], 1.0), hi);
        assert_eq!(size([f64::NAN; 3], 1.0), lo);
    }

    #[test]
    fn a_flat_box_looks_large_face_on_and_thin_from_beside_it() {
        // A picture 1 m wide and 0.8 m high, 2 cm deep, its face across the x axis.
        let picture = [0.01, 0.5, 0.4];
        let face_on = apparent_size(picture, None, [3.0, 0.0, 0.0]);
        let beside = apparent_size(picture, None, [0.0, 3.0, 0.0]);
        assert!(face_on > beside + 3.0, "{face_on} {beside}");
        // Face on, it covers its face's area (1 x 0.8 m) over 9 m².
        assert!((face_on - (0.8f64 / 9.0).ln()).abs() < 1e-12);
        // The same picture turned a quarter about z, its axes given: face on from y.
        let turned = Some([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]);
        assert!((apparent_size(picture, turned, [0.0, 3.0, 0.0]) - face_on).abs() < 1e-12);
        // A cube turned about z shows two faces from x, at cosines 0.6 and 0.8 to the line of
        // sight: 1.4 times the one face it shows square on.
        let diagonal = Some([[0.6, 0.8, 0.0], [-0.8, 0.6, 0.0]]);
        let cube = |axes| apparent_size([0.3; 3], axes, [2.0, 0.0, 0.0]);
        assert!((cube(diagonal) - cube(None) - 1.4f64.ln()).abs() < 1e-12);
        // Radii run along the given axes and the third axis is their cross product: the
        // picture stood with its thin side along a0 x a1 = x faces x again.
        let stood = [0.5, 0.4, 0.01];
        let axes = Some([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
        assert!((apparent_size(stood, axes, [3.0, 0.0, 0.0]) - face_on).abs() < 1e-12);
        assert!((apparent_size(stood, axes, [0.0, 3.0, 0.0]) - beside).abs() < 1e-12);
    }

    #[test]
    fn a_box_too_large_to_measure_still_looks_the_largest() {
        let huge = BoxFaces::new([1e200; 3], None);
        let ratio = huge.squared_ratio([3.0, 0.0, 0.0]);
        assert!(!ratio.is_nan(), "{ratio}");
        assert_eq!(apparent_size_of(ratio.sqrt()), APPARENT_SIZE_RANGE.1);
    }

    #[test]
    fn the_fitted_curve_recovers_the_curve_that_drew_the_labels() {
        // Labels drawn deterministically at the curve's own rates: a fraction q(s) of the
        // pairs at each score are visible.
        let truth = Logistic {
            a: 20.0,
            b: -4.0,
            room: 3.0,
            distance: -0.5,
            size: 0.8,
            on_level: 0.5,
            on_level_size: 0.6,
            in_sight: 2.0,
            sight_distance: -0.4,
        };
        let inside = |distance_m, apparent| Placement {
            apparent,
            ..Placement::inside(distance_m)
        };
        let elsewhere = |apparent, in_sight_m| Placement {
            on_level: true,
            apparent,
            in_sight_m,
            ..Placement::OUTSIDE
        };
        let mut placements = vec![Placement::OUTSIDE];
        for d in [0.0, 2.0, 4.0, 8.0] {
            placements.extend([-3.0, -1.0, 1.0].map(|size| inside(d, size)));
        }
        for size in [-4.0, -2.0] {
            placements.extend([None, Some(1.0), Some(4.0)].map(|m| elsewhere(size, m)));
        }
        let mut pairs = Vec::new();
        for i in (0..=40).step_by(2) {
            let score = f64::from(i) / 100.0;
            for &at in &placements {
                let visible = (truth.probability(score, at) * 200.0).round() as usize;
                for k in 0..200 {
                    pairs.push(Pair {
                        score,
                        at,
                        visible: k < visible,
                    });
                }
            }
        }
        let fit = fit_logistic(&pairs, true).expect("both kinds");
        assert!((fit.a - truth.a).abs() < 0.5, "{fit:?}");
        assert!((fit.b - truth.b).abs() < 0.15, "{fit:?}");
        assert!((fit.room - truth.room).abs() < 0.15, "{fit:?}");
        assert!((fit.distance - truth.distance).abs() < 0.05, "{fit:?}");
        for (got, want) in [
            (fit.size, truth.size),
            (fit.on_level, truth.on_level),
            (fit.on_level_size, truth.on_level_size),
            (fit.in_sight, truth.in_sight),
            (fit.sight_distance, truth.sight_distance),
        ] {
            assert!((got - want).abs() < 0.15, "{fit:?}");
        }
        assert!(log_loss(&fit, &pairs) <= log_loss(&truth, &pairs) + 1e-6);
        let plain = fit_logistic(&pairs, false).expect("both kinds");
        assert_eq!((plain.room, plain.distance), (0.0, 0.0));
        assert!(
            log_loss(&fit, &pairs) < log_loss(&plain, &pairs),
            "the room helps"
        );
        let base = base_rate_log_loss(&pairs);
        assert!(log_loss(&plain, &pairs) < base && base <= 2f64.ln() + 1e-12);
        let one = Pair {
            score: 0.1,
            at: Placement::OUTSIDE,
            visible: true,
        };
        assert_eq!(base_rate_log_loss(&[one]), 0.0);
    }

    #[test]
    fn one_kind_of_label_has_no_curve_and_separable_labels_a_finite_one() {
        let pair = |score, visible| Pair {
            score,
            at: Placement::OUTSIDE,
            visible,
        };
        assert_eq!(
            fit_logistic(&[pair(0.1, true), pair(0.2, true)], false),
            None
        );
        assert_eq!(fit_logistic(&[], true), None);
        let separable = [
            pair(0.1, false),
            pair(0.2, false),
            pair(0.3, true),
            pair(0.4, true),
        ];
        let fit = fit_logistic(&separable, false).expect("both kinds");
        assert!(fit.a.is_finite() && fit.a > 10.0, "{fit:?}");
        let outside = Placement::OUTSIDE;
        assert!(fit.probability(0.4, outside) > 0.9 && fit.probability(0.1, outside) < 0.1);
    }

    #[test]
    fn pairs_the_annotation_separates_give_a_steep_bounded_curve() {
        // The thing is seen exactly where the annotation puts it, and rarely: maximum
        // likelihood would send the room weight to infinity and the intercept to minus
        // infinity (an unpenalised Newton's method overflowed to -2.5e41 on such data).
        let mut pairs = Vec::new();
        for i in 0..2000 {
            let in_room = i % 50 == 0;
            pairs.push(Pair {
                score: 0.2 + f64::from(i % 7) / 100.0,
                at: if in_room {
                    Placement::inside(1.0)
                } else {
                    Placement::OUTSIDE
                },
                visible: in_room,
            });
        }
        let fit = fit_logistic(&pairs, true).expect("both kinds");
        assert!(fit.is_sane(), "{fit:?}");
        assert!(fit.room > 5.0 && fit.room < 50.0, "{fit:?}");
        assert!(fit.a.abs() < 100.0 && fit.b.abs() < 50.0, "{fit:?}");
        assert!(fit.probability(0.22, Placement::inside(1.0)) > 0.9);
        assert!(fit.probability(0.22, Placement::OUTSIDE) < 0.01);
        assert!(!Logistic::of_score(1.0, -2.5e41).is_sane(), "out of range");
    }

    #[test]
    fn log_absent_is_exact_at_the_extremes() {
        let c = Logistic::of_score(1.0, 0.0);
        let (inside, outside) = (Placement::inside(2.0), Placement::OUTSIDE);
        assert!((c.log_absent(0.0, inside) - 0.5f64.ln()).abs() < 1e-15);
        assert!((c.log_absent(-50.0, outside) - (-(-50f64).exp())).abs() < 1e-30);
        assert!(
            (c.log_absent(800.0, outside) + 800.0).abs() < 1e-9,
            "no overflow"
        );
        assert!((sigmoid(-800.0)).abs() < 1e-300 && sigmoid(800.0) == 1.0);
    }

    #[test]
    fn a_phrase_finds_its_category_curve_through_articles_and_plurals() {
        let piano = Logistic::of_score(1.0, 1.0);
        let window = Logistic::of_score(2.0, 2.0);
        let shelf = Logistic::of_score(3.0, 3.0);
        let v = Visibility {
            shared: Logistic::of_score(9.0, 9.0),
            categories: [
                ("piano".to_string(), piano),
                ("window".to_string(), window),
                ("box".to_string(), shelf),
            ]
            .into(),
        };
        assert_eq!(v.curve("a piano"), &piano);
        assert_eq!(v.curve("The Piano"), &piano);
        assert_eq!(v.curve("windows"), &window);
        assert_eq!(v.curve("any boxes"), &shelf);
        assert_eq!(v.curve("a sofa"), &v.shared);
        assert_eq!(v.curve(""), &v.shared);
        assert_eq!(Visibility::candidates("  "), Vec::<String>::new());
    }

    #[test]
    fn the_fitted_temperature_maximises_the_true_views_likelihood() {
        // Two parts that each point at the target, one weakly: over-confident at T = 1
        // for the example whose second part points elsewhere.
        let examples = vec![
            FusedExample {
                scores: vec![vec![0.30, 0.25, 0.10], vec![0.28, 0.30, 0.12]],
                target: 0,
            },
            FusedExample {
                scores: vec![vec![0.20, 0.31, 0.10], vec![0.32, 0.30, 0.12]],
                target: 1,
            },
        ];
        let t = fit_turn_temperature(&examples, 100.0);
        let best = mean_log_likelihood(&examples, 100.0, t);
        for other in [t * 0.8, t * 1.25, 1.0, 0.1, 10.0] {
            assert!(
                mean_log_likelihood(&examples, 100.0, other) <= best + 1e-9,
                "T {other} beats the fitted {t}"
            );
        }
        assert_eq!(fit_turn_temperature(&[], 100.0), 1.0);
    }
}
