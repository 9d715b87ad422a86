//! Several turns fused into one posterior over a scan's views, and that posterior summed per
//! room.
//!
//! **The model.** Each turn k (an utterance, or a part of one that [`super::split`] cut to
//! fit the context) gives every view v a CLIP score s_k(v), the cosine of the turn's text
//! vector with the view's. Turns are independent evidence about the same place (naive
//! Bayes) over a uniform prior on the views, so
//!
//! ```text
//! log p(v | t_1..t_n) = Σ_k λ s_k(v) − log Z,   λ = logit_scale / T,
//! ```
//!
//! with Z the sum over the views that have a vector. One turn is the paper's softmax.
//! [`log_posterior`] computes it in f64 with a log-sum-exp, so a posterior sharpened by many
//! turns neither overflows nor loses its order: answers are ranked by log-probability
//! ([`ranked_by_log_probability`]), which stays distinct where probabilities underflow to 0.
//!
//! **The temperature.** λ carries the caller's temperature and, for a query of several
//! descriptions, the model's fitted turn temperature ([`super::calibration`]): fused turns
//! over-count evidence that repeats itself, so T for several turns is fitted on synthetic
//! *validation* buildings by maximising the log-likelihood of the true view over dialogue
//! queries. Evidence against (a phrase said to be absent) enters as its own log-likelihood
//! term ([`log_posterior`], [`super::evidence`]).
//!
//! **Rooms.** [`room_masses`] sums the posterior per room: P(r) = Σ_{v in r} p(v). A view
//! without a room is a room of its own (the caller gives it a key of its own). The answer is
//! [`ambiguous`] when the runner-up room holds at least half the top room's mass.
//!
//! Pure arithmetic: nothing here encodes, reads the index or prints.
use std::collections::HashMap;
use std::hash::Hash;

/// The normalised log-posterior of every view from each piece of evidence's log-likelihood
/// of it (`terms[k][v]`, up to a constant per k): `Σ_k terms[k][v] − log Z`. A view that any
/// piece leaves without a term is `None` and takes no part in Z.
pub fn log_posterior(terms: &[Vec<Option<f64>>]) -> Vec<Option<f64>> {
    let views = terms.first().map_or(0, Vec::len);
    let fused: Vec<Option<f64>> = (0..views)
        .map(|v| terms.iter().map(|t| t.get(v).copied().flatten()).sum())
        .collect();
    let log_z = log_sum_exp(fused.iter().flatten().copied());
    fused.into_iter().map(|l| l.map(|l| l - log_z)).collect()
}

/// `ln Σ exp(x)`, shifted by the maximum so that no term overflows; −∞ for no terms.
pub fn log_sum_exp(values: impl Iterator<Item = f64> + Clone) -> f64 {
    let max = values.clone().fold(f64::NEG_INFINITY, f64::max);
    if !max.is_finite() {
        return max;
    }
    max + values.map(|x| (x - max).exp()).sum::<f64>().ln()
}

/// Probabilities from log-probabilities (0 for `None`), as f32 for the answer.
pub fn probabilities(log_posterior: &[Option<f64>]) -> Vec<f32> {
    log_posterior
        .iter()
        .map(|l| l.map_or(0.0, |l| l.exp() as f32))
        .collect()
}

/// View indices best first by log-probability, ties by index, views without one last.
pub fn ranked_by_log_probability(log_posterior: &[Option<f64>]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..log_posterior.len()).collect();
    let key = |v: usize| log_posterior[v].unwrap_or(f64::NEG_INFINITY);
    order.sort_by(|&a, &b| key(b).total_cmp(&key(a)).then(a.cmp(&b)));
    order
}

/// One room's share of a posterior.
#[derive(Debug, Clone, PartialEq)]
pub struct RoomMass<K> {
    /// The room, as the caller keyed it.
    pub room: K,
    /// The sum of its views' probabilities.
    pub probability: f64,
    /// Position, in the caller's ranked sequence, of the room's first (best-ranked) view.
    pub best: usize,
}

/// The probability mass of each room, best first (ties: the room whose best view ranks
/// first). `ranked` gives (room key, probability) per view in the answer's order, so a
/// room's best view is its best-ranked one under whatever reranking produced the order.
pub fn room_masses<K: Eq + Hash + Clone>(
    ranked: impl IntoIterator<Item = (K, f64)>,
) -> Vec<RoomMass<K>> {
    let mut rooms: Vec<RoomMass<K>> = Vec::new();
    let mut slot: HashMap<K, usize> = HashMap::new();
    for (position, (room, probability)) in ranked.into_iter().enumerate() {
        let i = *slot.entry(room.clone()).or_insert_with(|| {
            rooms.push(RoomMass {
                room,
                probability: 0.0,
                best: position,
            });
            rooms.len() - 1
        });
        rooms[i].probability += probability;
    }
    // Stable: equal masses keep the order of their best views.
    rooms.sort_by(|a, b| b.probability.total_cmp(&a.probability));
    rooms
}

/// Whether the runner-up room holds at least half the top room's mass (`masses` are the
/// rooms' probabilities, best first).
pub fn ambiguous(mut masses: impl Iterator<Item = f64>) -> bool {
    match (masses.next(), masses.next()) {
        (Some(top), Some(second)) => top > 0.0 && second >= 0.5 * top,
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each turn's descriptions' log-likelihood terms: its scores times λ.
    fn scaled(scores: &[Vec<Option<f32>>], scale: f64) -> Vec<Vec<Option<f64>>> {
        scores
            .iter()
            .map(|turn| {
                turn.iter()
                    .map(|s| s.map(|s| scale * f64::from(s)))
                    .collect()
            })
            .collect()
    }

    #[test]
    fn fusion_is_the_renormalised_product_of_per_turn_softmaxes() {
        let turns = vec![
            vec![Some(0.30f32), Some(0.10), None, Some(0.25)],
            vec![Some(0.05f32), Some(0.20), None, Some(0.15)],
        ];
        let scale = 100.0;
        let log_p = log_posterior(&scaled(&turns, scale));
        let softmax = |t: &[Option<f32>]| -> Vec<f64> {
            let e: Vec<f64> = t
                .iter()
                .map(|s| s.map_or(0.0, |s| (scale * s as f64).exp()))
                .collect();
            let z: f64 = e.iter().sum();
            e.iter().map(|x| x / z).collect()
        };
        let (a, b) = (softmax(&turns[0]), softmax(&turns[1]));
        let product: Vec<f64> = a.iter().zip(&b).map(|(x, y)| x * y).collect();
        let z: f64 = product.iter().sum();
        for v in 0..4 {
            let want = product[v] / z;
            let got = log_p[v].map_or(0.0, f64::exp);
            assert!((got - want).abs() < 1e-12, "view {v}: {got} vs {want}");
        }
        assert_eq!(log_p[2], None);
        assert_eq!(ranked_by_log_probability(&log_p), vec![3, 0, 1, 2]);
    }

    #[test]
    fn many_sharp_turns_keep_their_order_where_probabilities_underflow() {
        let turn = vec![Some(0.9f32), Some(0.5), Some(0.1)];
        let log_p = log_posterior(&scaled(&vec![turn; 30], 100.0));
        let p = probabilities(&log_p);
        assert_eq!(p, vec![1.0, 0.0, 0.0]);
        assert_eq!(ranked_by_log_probability(&log_p), vec![0, 1, 2]);
        assert!(log_p.iter().flatten().all(|l| l.is_finite()));
        assert!(
            log_posterior(&scaled(&[vec![None, None]], 1.0))
                .iter()
                .all(Option::is_none)
        );
        assert!(log_posterior(&[]).is_empty());
    }

    #[test]
    fn room_mass_sums_views_best_first_and_names_ambiguity() {
        // (room, p) in ranked order; None keys stand for views of their own.
        let ranked = [
            ("bath0", 0.30),
            ("bath1", 0.25),
            ("bath0", 0.11),
            ("hall", 0.34),
        ];
        let rooms = room_masses(ranked);
        let got: Vec<(&str, f64, usize)> = rooms
            .iter()
            .map(|r| (r.room, r.probability, r.best))
            .collect();
        assert_eq!(got[0].0, "bath0");
        assert!((got[0].1 - 0.41).abs() < 1e-12);
        assert_eq!(got[0].2, 0);
        assert_eq!((got[1].0, got[1].2), ("hall", 3));
        assert_eq!((got[2].0, got[2].2), ("bath1", 1));
        let masses = |rooms: &[RoomMass<&str>]| -> Vec<f64> {
            rooms.iter().map(|r| r.probability).collect()
        };
        assert!(ambiguous(masses(&rooms).into_iter()), "0.34 >= 0.41 / 2");
        let clear = room_masses([("a", 0.8), ("b", 0.2)]);
        assert!(!ambiguous(masses(&clear).into_iter()));
        assert!(!ambiguous([1.0].into_iter()));
        // Exactly half is ambiguous; equal masses keep ranked order.
        let half = room_masses([("b", 0.25), ("a", 0.5), ("c", 0.25)]);
        assert!(ambiguous(masses(&half).into_iter()));
        assert_eq!(
            half.iter().map(|r| r.room).collect::<Vec<_>>(),
            ["a", "b", "c"]
        );
    }
}
