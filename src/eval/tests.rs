use super::*;
use crate::dataset::Edge;
use crate::dataset::queries::QueryKind;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn edge(a: usize, b: usize, length: f64) -> Edge {
    Edge { a, b, length }
}

/// Six views: a path 0 -2m- 1 -2m- 2 -2m- 3 -5m- 4, and view 5 isolated.
/// Regions: 0 and 2 in room 0, 1 and 3 in room 1, 4 in no room, 5 in room 2.
fn toy() -> (DistMatrix, Vec<Option<usize>>) {
    let edges = [
        edge(0, 1, 2.0),
        edge(1, 2, 2.0),
        edge(2, 3, 2.0),
        edge(3, 4, 5.0),
    ];
    let d = DistMatrix::shortest_paths(6, &edges);
    let regions = vec![Some(0), Some(1), Some(0), Some(1), None, Some(2)];
    (d, regions)
}

const ALL6: [usize; 6] = [0, 1, 2, 3, 4, 5];

/// Logits that put view `best` first, then the others by index (all distinct).
fn logits_favouring(order: &[usize], n: usize) -> Vec<f32> {
    let mut l = vec![0.0; n];
    for (rank, &v) in order.iter().enumerate() {
        l[v] = 10.0 - rank as f32;
    }
    l
}

fn one(scan: &ScanData<'_>, candidates: &[usize], logits: &[f32], target: usize) -> QueryOutcome {
    evaluate_one(
        scan,
        candidates,
        Scores::Logits(logits),
        target,
        &RerankMode::None,
        &EvalOptions::default(),
    )
    .unwrap()
}

fn close_to(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

#[test]
fn hit_is_close_same_room_and_rank_one() {
    let (d, r) = toy();
    let scan = ScanData::new(&d, &r).unwrap();
    let o = one(&scan, &ALL6, &logits_favouring(&[2, 1, 0, 3, 4, 5], 6), 2);
    assert_eq!(o.guess, 2);
    assert_eq!(o.rank, 1);
    assert!(o.hit && o.close && o.success);
    assert_eq!(o.same_room, Some(true));
    assert_eq!(o.distance, Some(0.0));
    assert_eq!(o.top, [2, 1, 0, 3, 4]);
    assert_eq!(o.candidates, 6);
    let json = serde_json::to_value(&o).unwrap();
    assert_eq!(json["mode"], "none");
    assert_eq!(json["distance"], 0.0);
    assert_eq!(json["same_room"], true);
}

#[test]
fn target_not_among_the_top() {
    let (d, r) = toy();
    let scan = ScanData::new(&d, &r).unwrap();
    // Guess 1 (2 m away, other room): close, so success; target ranked 5th.
    let o = one(&scan, &ALL6, &logits_favouring(&[1, 3, 4, 5, 0, 2], 6), 0);
    assert_eq!((o.guess, o.rank, o.hit), (1, 5, false));
    assert_eq!(o.distance, Some(2.0));
    assert!(o.close && o.success);
    assert_eq!(o.same_room, Some(false));
    assert_eq!(o.top, [1, 3, 4, 5, 0]);
    // Guess 2 (4 m away, same room): not close, but success through same room.
    let o = one(&scan, &ALL6, &logits_favouring(&[2, 0], 6), 0);
    assert_eq!((o.guess, o.rank), (2, 2));
    assert!(!o.close && o.same_room == Some(true) && o.success);
    // Guess 3 (6 m, other room): failure.
    let o = one(&scan, &ALL6, &logits_favouring(&[3, 4, 5, 1, 2, 0], 6), 0);
    assert_eq!((o.guess, o.rank), (3, 6));
    assert!(!o.close && !o.success);
    assert_eq!(o.distance, Some(6.0));
    // The threshold is strict: at exactly 2 m, a 2 m guess is not close.
    let strict = EvalOptions {
        close_threshold_m: 2.0,
        ..EvalOptions::default()
    };
    let o = evaluate_one(
        &scan,
        &ALL6,
        Scores::Logits(&logits_favouring(&[1], 6)),
        0,
        &RerankMode::None,
        &strict,
    )
    .unwrap();
    assert!(!o.close && !o.success);
}

#[test]
fn same_room_without_region_data_is_undefined() {
    let (d, r) = toy();
    let scan = ScanData::new(&d, &r).unwrap();
    // Target 4 has no room.
    let o = one(&scan, &ALL6, &logits_favouring(&[3], 6), 4);
    assert_eq!(o.same_room, None);
    assert_eq!(o.distance, Some(5.0));
    assert!(!o.close && !o.success);
    // A scan without any region data: success uses hits and close only.
    let none = vec![None; 6];
    let bare = ScanData::new(&d, &none).unwrap();
    let o = one(&bare, &ALL6, &logits_favouring(&[2], 6), 0);
    assert_eq!(o.same_room, None);
    assert!(
        !o.success,
        "same room cannot make it a success without region data"
    );
    let mut acc = Accumulator::new();
    acc.add(&o);
    acc.add(&one(&bare, &ALL6, &logits_favouring(&[1], 6), 0));
    let m = acc.metrics().unwrap();
    assert_eq!((m.n, m.same_room_n, m.same_room), (2, 0, None));
    assert_eq!(m.success, 0.5);
    // A guess without a room is never in the target's room.
    let o = one(&scan, &ALL6, &logits_favouring(&[4], 6), 3);
    assert_eq!(o.same_room, Some(false));
}

#[test]
fn unreachable_guess_is_not_close_and_counted() {
    let (d, r) = toy();
    let scan = ScanData::new(&d, &r).unwrap();
    let o = one(&scan, &ALL6, &logits_favouring(&[5], 6), 0);
    assert_eq!(o.guess, 5);
    assert_eq!(o.distance, None);
    assert!(!o.close && !o.success);
    assert_eq!(o.same_room, Some(false));
    let mut acc = Accumulator::new();
    acc.add(&o);
    acc.add(&one(&scan, &ALL6, &logits_favouring(&[3], 6), 0));
    let m = acc.metrics().unwrap();
    assert_eq!(m.unreachable, 1.0);
    assert_eq!(m.error_m, Some(6.0), "only the reachable guess is averaged");
    assert_eq!(m.close, 0.0);
    // Every guess unreachable: no error mean at all.
    let mut acc = Accumulator::new();
    acc.add(&o);
    assert_eq!(acc.metrics().unwrap().error_m, None);
}

#[test]
fn tied_scores_use_the_stable_rank() {
    let (d, r) = toy();
    let scan = ScanData::new(&d, &r).unwrap();
    // Views 0 and 1 tie at the top; the target is 1: the lower index wins the guess and
    // the target gets rank 2 (stable rank, consistent with hits@1 = 0).
    let logits = [5.0, 5.0, 1.0, 1.0, 1.0, 1.0];
    let o = one(&scan, &ALL6, &logits, 1);
    assert_eq!((o.guess, o.rank, o.hit), (0, 2, false));
    // The target tied with the guess and listed first in the input: no advantage, the
    // candidates are sorted by view index before ranking.
    let cands = [1, 0, 2, 3, 4, 5];
    let o = one(&scan, &cands, &logits, 1);
    assert_eq!((o.guess, o.rank), (0, 2));
    // Tied with the guess, target 0 is rank 1.
    assert_eq!(one(&scan, &ALL6, &logits, 0).rank, 1);
    // A tie among the low scores: target 4 after 2 and 3.
    assert_eq!(one(&scan, &ALL6, &logits, 4).rank, 5);
    // Uniform scores: view-index order.
    let o = one(&scan, &ALL6, &[0.0; 6], 3);
    assert_eq!((o.guess, o.rank), (0, 4));
}

#[test]
fn unsorted_candidates_keep_their_scores() {
    let (d, r) = toy();
    let scan = ScanData::new(&d, &r).unwrap();
    let sorted = one(&scan, &[0, 2, 3], &[1.0, 3.0, 2.0], 3);
    let shuffled = one(&scan, &[3, 0, 2], &[2.0, 1.0, 3.0], 3);
    assert_eq!(sorted, shuffled);
    assert_eq!((sorted.guess, sorted.rank), (2, 2));
}

#[test]
fn probabilities_are_renormalised_over_the_candidates() {
    let (d, r) = toy();
    let scan = ScanData::new(&d, &r).unwrap();
    // Softmax over the whole scan, restricted to candidates {0, 2, 3}: same outcome as
    // the softmax of those candidates' logits.
    let logits = [1.0f32, 4.0, 0.5, 2.0, 3.0, -1.0];
    let max = 4.0f32;
    let z: f32 = logits.iter().map(|l| (l - max).exp()).sum();
    let p: Vec<f32> = logits.iter().map(|l| (l - max).exp() / z).collect();
    let cands = [0, 2, 3];
    let sub_logits = [1.0, 0.5, 2.0];
    let sub_p = [p[0], p[2], p[3]];
    for mode in RerankMode::STANDARD {
        let a = evaluate_one(
            &scan,
            &cands,
            Scores::Logits(&sub_logits),
            0,
            &mode,
            &EvalOptions::default(),
        )
        .unwrap();
        let b = evaluate_one(
            &scan,
            &cands,
            Scores::Probabilities(&sub_p),
            0,
            &mode,
            &EvalOptions::default(),
        )
        .unwrap();
        assert_eq!(
            (a.guess, a.rank, &a.top),
            (b.guess, b.rank, &b.top),
            "{mode}"
        );
    }
    let dist = Scores::Probabilities(&sub_p).distribution().unwrap();
    assert!(close_to(
        dist.iter().map(|&x| f64::from(x)).sum(),
        1.0,
        1e-6
    ));
    let dist = Scores::Logits(&sub_logits).distribution().unwrap();
    assert!(close_to(
        dist.iter().map(|&x| f64::from(x)).sum(),
        1.0,
        1e-6
    ));
    // Huge logits do not overflow.
    let dist = Scores::Logits(&[1e30, 0.0]).distribution().unwrap();
    assert_eq!(dist, [1.0, 0.0]);
}

#[test]
fn reranking_over_a_subset_uses_the_subsets_distances() {
    let (d, r) = toy();
    let scan = ScanData::new(&d, &r).unwrap();
    // Candidates {0, 1, 3, 4}: P peaks at 0, but 1, 3 and 4 carry more mass together.
    // By hand: E(0) = 0.2·2 + 0.25·6 + 0.25·11 = 4.65, E(1) = 0.3·2 + 0.25·4 + 0.25·9
    // = 3.85, E(3) = 0.3·6 + 0.2·4 + 0.25·5 = 3.85, E(4) = 0.3·11 + 0.2·9 + 0.25·5
    // = 6.35: a tie between 1 and 3 (broken by P: view 3), never view 0.
    let cands = [0, 1, 3, 4];
    let p = [0.3, 0.2, 0.25, 0.25];
    let o = evaluate(
        &scan,
        &cands,
        Scores::Probabilities(&p),
        0,
        &[RerankMode::None, RerankMode::ExpectedDistance],
        &EvalOptions::default(),
    )
    .unwrap();
    assert_eq!(o[0].guess, 0);
    let e = |v: usize| -> f32 {
        cands
            .iter()
            .zip(&p)
            .map(|(&u, &pu)| pu * d.get(u, v).unwrap())
            .sum()
    };
    let best = *cands
        .iter()
        .min_by(|&&a, &&b| e(a).total_cmp(&e(b)))
        .unwrap();
    assert_eq!(o[1].guess, best);
    assert_ne!(best, 0);
    assert_eq!(o[1].mode, RerankMode::ExpectedDistance);
}

#[test]
fn prepared_scan_gives_identical_outcomes() {
    let (d, r) = toy();
    let plain = ScanData::new(&d, &r).unwrap();
    let mut prepared = ScanData::new(&d, &r).unwrap();
    prepared.prepare(&RerankMode::STANDARD).unwrap();
    let logits = [0.3, 2.0, 1.1, 1.9, 0.2, 2.2];
    for target in 0..6 {
        let a = evaluate(
            &plain,
            &ALL6,
            Scores::Logits(&logits),
            target,
            &RerankMode::STANDARD,
            &EvalOptions::default(),
        )
        .unwrap();
        let b = evaluate(
            &prepared,
            &ALL6,
            Scores::Logits(&logits),
            target,
            &RerankMode::STANDARD,
            &EvalOptions::default(),
        )
        .unwrap();
        assert_eq!(a, b);
    }
}

#[test]
fn accumulator_by_hand() {
    let (d, r) = toy();
    let scan = ScanData::new(&d, &r).unwrap();
    let outcomes = [
        one(&scan, &ALL6, &logits_favouring(&[2], 6), 2), // hit: rank 1, 0 m
        one(&scan, &ALL6, &logits_favouring(&[1, 0], 6), 0), // close, rank 2, 2 m
        one(&scan, &ALL6, &logits_favouring(&[3, 4, 5, 1, 2, 0], 6), 0), // fail, rank 6, 6 m
        one(&scan, &ALL6, &logits_favouring(&[3, 4], 6), 4), // no room, rank 2, 5 m
        one(&scan, &ALL6, &logits_favouring(&[5, 0], 6), 0), // unreachable, rank 2
    ];
    let mut acc = Accumulator::new();
    let mut breakdown = Breakdown::new();
    for (i, o) in outcomes.iter().enumerate() {
        acc.add(o);
        breakdown.add(if i < 2 { "a" } else { "b" }, QueryKind::Single, o);
    }
    let m = acc.metrics().unwrap();
    assert_eq!(m.n, 5);
    assert!(close_to(m.hits_at_1, 1.0 / 5.0, 1e-12));
    assert!(close_to(m.close, 2.0 / 5.0, 1e-12));
    assert!(close_to(m.success, 2.0 / 5.0, 1e-12));
    assert_eq!(m.same_room_n, 4);
    assert!(close_to(m.same_room.unwrap(), 1.0 / 4.0, 1e-12));
    assert!(close_to(
        m.error_m.unwrap(),
        (0.0 + 2.0 + 6.0 + 5.0) / 4.0,
        1e-12
    ));
    assert!(close_to(
        m.mrr,
        (1.0 + 0.5 + 1.0 / 6.0 + 0.5 + 0.5) / 5.0,
        1e-12
    ));
    assert_eq!(m.unreachable, 1.0);
    assert_eq!(breakdown.overall.metrics().unwrap(), m);
    assert_eq!(breakdown.per_scan.len(), 2);
    assert_eq!(breakdown.per_scan["a"].len(), 2);
    assert_eq!(breakdown.per_scan["a"].metrics().unwrap().hits_at_1, 0.5);
    let mut merged = breakdown.per_scan["a"].clone();
    merged.merge(&breakdown.per_scan["b"]);
    let mm = merged.metrics().unwrap();
    assert!(close_to(mm.mrr, m.mrr, 1e-12) && mm.n == m.n && mm.same_room_n == 4);
    assert_eq!(Accumulator::new().metrics(), None);
    // The WAY/LED metrics: distances 0, 2, 6, 5 and one unreachable guess.
    assert_eq!(m.within, [0.2, 0.4, 0.6, 0.8]);
    assert_eq!(m.median_error_m, Some(3.5));
    assert_eq!(mm.within, m.within);
    assert_eq!(mm.median_error_m, m.median_error_m);
    // Room accuracy over the four targets with a region.
    assert_eq!(m.room_n, 4);
    let room_hits = outcomes.iter().filter(|o| o.room_hit == Some(true)).count();
    assert!(close_to(
        m.room_accuracy.unwrap(),
        room_hits as f64 / 4.0,
        1e-12
    ));
    // One kind only: the per-kind row is the overall one.
    assert_eq!(breakdown.per_kind.len(), 1);
    assert_eq!(breakdown.per_kind[&QueryKind::Single].metrics().unwrap(), m);
}

#[test]
fn within_radii_are_inclusive_and_unreachable_is_within_none() {
    let (d, r) = toy();
    let scan = ScanData::new(&d, &r).unwrap();
    let within = |guess: usize, target: usize| {
        one(&scan, &ALL6, &logits_favouring(&[guess], 6), target).within
    };
    assert_eq!(within(0, 0), [true; 4]); // a hit is 0 m away
    assert_eq!(within(1, 0), [false, true, true, true]); // 2 m
    assert_eq!(within(3, 0), [false, false, false, true]); // 6 m
    assert_eq!(within(4, 0), [false; 4]); // 11 m
    assert_eq!(within(5, 0), [false; 4]); // unreachable
    // At exactly 5 m: within 5 m (<=), as the LED benchmark counts it.
    assert_eq!(within(4, 3), [false, false, true, true]);
    // At exactly 3 m: within 3 m, but not close (< 3 m, the paper's rule).
    let d3 = DistMatrix::shortest_paths(2, &[edge(0, 1, 3.0)]);
    let regions = [None, None];
    let two = ScanData::new(&d3, &regions).unwrap();
    let o = one(&two, &[0, 1], &[1.0, 0.0], 1);
    assert_eq!(o.distance, Some(3.0));
    assert!(!o.close);
    assert_eq!(o.within, [false, true, true, true]);
}

#[test]
fn room_hit_is_the_room_with_the_most_probability() {
    let (d, r) = toy();
    let scan = ScanData::new(&d, &r).unwrap();
    let modes = [
        RerankMode::None,
        RerankMode::ExpectedDistance,
        RerankMode::Within { radius_m: 3.0 },
        RerankMode::Smooth { sigma_m: 2.0 },
    ];
    let opts = EvalOptions::default();
    let run = |probs: &[f32], target: usize| {
        evaluate(
            &scan,
            &ALL6,
            Scores::Probabilities(probs),
            target,
            &modes,
            &opts,
        )
        .unwrap()
    };
    // The best view (1) is in room 1, but room 0 (views 0 and 2) holds more: the top room is
    // room 0, the same under every mode.
    let probs = [0.3, 0.35, 0.3, 0.0, 0.05, 0.0];
    let outcomes = run(&probs, 0);
    assert_eq!(outcomes[0].guess, 1);
    assert_eq!(outcomes[0].same_room, Some(false));
    for o in &outcomes {
        assert_eq!(o.room_hit, Some(true), "{}", o.mode);
    }
    assert!(run(&probs, 3).iter().all(|o| o.room_hit == Some(false)));
    // A target without a region: undefined.
    assert!(run(&probs, 4).iter().all(|o| o.room_hit.is_none()));
    // Rooms of equal mass (0.4 each): the room of the best view wins.
    let tied = [0.2, 0.4, 0.2, 0.0, 0.1, 0.1];
    assert!(run(&tied, 0).iter().all(|o| o.room_hit == Some(false)));
    assert!(run(&tied, 3).iter().all(|o| o.room_hit == Some(true)));
    // A view without a region is a room of its own: view 4 alone (0.5) ties room 0 (0.25 +
    // 0.25) and is the best view, so it is the top room and room 0 is not.
    let alone = [0.25, 0.0, 0.25, 0.0, 0.5, 0.0];
    assert!(run(&alone, 0).iter().all(|o| o.room_hit == Some(false)));
    let alone_less = [0.3, 0.0, 0.3, 0.0, 0.4, 0.0];
    assert!(run(&alone_less, 2).iter().all(|o| o.room_hit == Some(true)));
    // Over a subset of candidates only the candidates' mass counts: without view 2, room 1
    // (view 1) beats room 0 (view 0).
    let o = evaluate_one(
        &scan,
        &[0, 1, 3],
        Scores::Probabilities(&[0.3, 0.35, 0.0]),
        0,
        &RerankMode::None,
        &opts,
    )
    .unwrap();
    assert_eq!(o.room_hit, Some(false));
}

#[test]
fn weighted_median_by_hand() {
    assert_eq!(weighted_median(&[]), None);
    assert_eq!(weighted_median(&[(4.0, 1.0)]), Some(4.0));
    let unit = |v: &[f32]| weighted_median(&v.iter().map(|&x| (x, 1.0)).collect::<Vec<_>>());
    assert_eq!(unit(&[5.0, 1.0, 3.0]), Some(3.0));
    assert_eq!(unit(&[6.0, 0.0, 2.0, 5.0]), Some(3.5));
    assert_eq!(unit(&[1.0, 1.0, 1.0, 9.0]), Some(1.0));
    // Weights: 2 holds more than half.
    assert_eq!(
        weighted_median(&[(1.0, 0.2), (2.0, 0.6), (3.0, 0.2)]),
        Some(2.0)
    );
    // Exactly half below: the mean of the two sides, like an even count. Thirds of a
    // sixth do not add up exactly in binary.
    let sixth = 1.0 / 6.0;
    let v: Vec<(f32, f64)> = [0.0, 2.0, 4.0, 6.0, 8.0, 10.0]
        .iter()
        .map(|&d| (d, sixth))
        .collect();
    assert_eq!(weighted_median(&v), Some(5.0));
    // Zero weights are ignored.
    assert_eq!(weighted_median(&[(1.0, 0.0), (7.0, 1.0)]), Some(7.0));
}

#[test]
fn breakdown_reports_each_kind_apart() {
    let (d, r) = toy();
    let scan = ScanData::new(&d, &r).unwrap();
    let opts = EvalOptions::default();
    let mut b = Breakdown::new();
    let hit = one(&scan, &ALL6, &logits_favouring(&[2], 6), 2);
    let miss = one(&scan, &ALL6, &logits_favouring(&[3], 6), 0);
    b.add("a", QueryKind::Single, &hit);
    b.add("a", QueryKind::Dialogue, &miss);
    b.add("b", QueryKind::Dialogue, &hit);
    let e = random_expectation(&scan, &ALL6, 0, &opts).unwrap();
    let mut random = Breakdown::new();
    random.add_expectation("a", QueryKind::Negation, &e);
    assert_eq!(random.per_kind.len(), 1);
    assert_eq!(
        b.per_kind.keys().copied().collect::<Vec<_>>(),
        [QueryKind::Single, QueryKind::Dialogue]
    );
    assert_eq!(
        b.per_kind[&QueryKind::Single].metrics().unwrap().hits_at_1,
        1.0
    );
    assert_eq!(
        b.per_kind[&QueryKind::Dialogue]
            .metrics()
            .unwrap()
            .hits_at_1,
        0.5
    );
    let mut merged = Breakdown::new();
    merged.merge(&b);
    merged.merge(&b);
    assert_eq!(merged.per_kind[&QueryKind::Dialogue].len(), 4);
    assert_eq!(merged.overall.len(), 6);
}

#[test]
fn random_expectation_by_hand() {
    let (d, r) = toy();
    let scan = ScanData::new(&d, &r).unwrap();
    let e = random_expectation(&scan, &ALL6, 0, &EvalOptions::default()).unwrap();
    assert_eq!(e.candidates, 6);
    assert!(close_to(e.hits_at_1, 1.0 / 6.0, 1e-12));
    assert!(close_to(e.close, 2.0 / 6.0, 1e-12)); // views 0 and 1
    assert!(close_to(e.same_room.unwrap(), 2.0 / 6.0, 1e-12)); // views 0 and 2
    assert!(close_to(e.success, 3.0 / 6.0, 1e-12)); // views 0, 1, 2
    assert!(close_to(
        e.error_m.unwrap(),
        (0.0 + 2.0 + 4.0 + 6.0 + 11.0) / 5.0,
        1e-9
    ));
    assert!(close_to(e.reachable, 5.0 / 6.0, 1e-12));
    let h6 = 1.0 + 1.0 / 2.0 + 1.0 / 3.0 + 1.0 / 4.0 + 1.0 / 5.0 + 1.0 / 6.0;
    assert!(close_to(e.mrr, h6 / 6.0, 1e-12));
    // Room accuracy of a random candidate's room is the same-room fraction.
    assert_eq!(e.room_hit, e.same_room);
    // Distances from 0: 0, 2, 4, 6, 11 and one unreachable.
    let sixths = |k: f64| k / 6.0;
    assert_eq!(
        e.within,
        [sixths(1.0), sixths(2.0), sixths(3.0), sixths(4.0)]
    );
    let mut acc = Accumulator::new();
    acc.add_expectation(&e);
    let m = acc.metrics().unwrap();
    assert_eq!(m.median_error_m, Some(4.0));
    assert_eq!(m.room_accuracy, m.same_room);
    assert_eq!(m.room_n, 1);
    // Target without a room.
    let e = random_expectation(&scan, &ALL6, 4, &EvalOptions::default()).unwrap();
    assert_eq!(e.same_room, None);
    assert_eq!(e.room_hit, None);
    assert!(close_to(e.success, 1.0 / 6.0, 1e-12)); // only itself within 3 m
    // One candidate: certain hit.
    let e = random_expectation(&scan, &[5], 5, &EvalOptions::default()).unwrap();
    assert_eq!(
        (e.hits_at_1, e.mrr, e.success, e.error_m),
        (1.0, 1.0, 1.0, Some(0.0))
    );
}

fn permutations(items: &[usize]) -> Vec<Vec<usize>> {
    if items.len() <= 1 {
        return vec![items.to_vec()];
    }
    let mut out = Vec::new();
    for i in 0..items.len() {
        let mut rest = items.to_vec();
        let first = rest.remove(i);
        for mut p in permutations(&rest) {
            p.insert(0, first);
            out.push(p);
        }
    }
    out
}

#[test]
fn random_expectation_equals_brute_force_enumeration() {
    // Every ranking of the candidates equally likely: averaging the model metrics over all
    // n! rankings must give the expectation exactly (same aggregation rules), including
    // an unreachable candidate and a target without a room.
    let (d, r) = toy();
    let scan = ScanData::new(&d, &r).unwrap();
    let opts = EvalOptions::default();
    for (cands, targets) in [
        (vec![0, 1, 2, 4, 5], vec![0, 1, 4, 5]),
        (vec![1, 2, 3], vec![2]),
    ] {
        let mut brute = Accumulator::new();
        let mut exact = Accumulator::new();
        for &t in &targets {
            for perm in permutations(&cands) {
                let mut logits = vec![0.0f32; cands.len()];
                for (rank, v) in perm.iter().enumerate() {
                    let i = cands.iter().position(|c| c == v).unwrap();
                    logits[i] = -(rank as f32);
                }
                brute.add(&one(&scan, &cands, &logits, t));
                exact.add_expectation(&random_expectation(&scan, &cands, t, &opts).unwrap());
            }
        }
        let (b, e) = (brute.metrics().unwrap(), exact.metrics().unwrap());
        assert_eq!((b.n, b.same_room_n), (e.n, e.same_room_n));
        for (name, x, y) in [
            ("success", b.success, e.success),
            ("hits", b.hits_at_1, e.hits_at_1),
            ("close", b.close, e.close),
            ("same room", b.same_room.unwrap(), e.same_room.unwrap()),
            ("error", b.error_m.unwrap(), e.error_m.unwrap()),
            ("mrr", b.mrr, e.mrr),
            ("unreachable", b.unreachable, e.unreachable),
            ("within 0 m", b.within[0], e.within[0]),
            ("within 3 m", b.within[1], e.within[1]),
            ("within 5 m", b.within[2], e.within[2]),
            ("within 10 m", b.within[3], e.within[3]),
            (
                "median error",
                b.median_error_m.unwrap(),
                e.median_error_m.unwrap(),
            ),
        ] {
            assert!(close_to(x, y, 1e-9), "{name}: brute {x} vs exact {y}");
        }
    }
}

#[test]
fn random_expectation_matches_monte_carlo() {
    // Uniform random logits through the real pipeline, under `choices:4` on the toy scan.
    let (d, r) = toy();
    let scan = ScanData::new(&d, &r).unwrap();
    let opts = EvalOptions::default();
    let protocol = Protocol::Choices { n: 4 };
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let (mut sampled, mut exact) = (Accumulator::new(), Accumulator::new());
    let trials = 20_000;
    for q in 0..trials {
        let target = q % 6;
        let cands = protocol
            .candidates(5, &format!("mc-{q}"), target, &ALL6)
            .unwrap();
        let logits: Vec<f32> = cands.iter().map(|_| rng.random::<f32>()).collect();
        sampled.add(&one(&scan, &cands, &logits, target));
        exact.add_expectation(&random_expectation(&scan, &cands, target, &opts).unwrap());
    }
    let (s, e) = (sampled.metrics().unwrap(), exact.metrics().unwrap());
    eprintln!("monte carlo {s:?}\nexact       {e:?}");
    for (name, x, y, tol) in [
        ("success", s.success, e.success, 0.015),
        ("hits", s.hits_at_1, e.hits_at_1, 0.015),
        ("close", s.close, e.close, 0.015),
        (
            "same room",
            s.same_room.unwrap(),
            e.same_room.unwrap(),
            0.015,
        ),
        ("error", s.error_m.unwrap(), e.error_m.unwrap(), 0.1),
        ("mrr", s.mrr, e.mrr, 0.01),
    ] {
        assert!(close_to(x, y, tol), "{name}: sampled {x} vs exact {y}");
    }
    assert!((s.unreachable - e.unreachable).abs() < 0.05 * trials as f64);
}

#[test]
fn invalid_inputs_are_errors_not_panics() {
    let (d, r) = toy();
    let scan = ScanData::new(&d, &r).unwrap();
    let opts = EvalOptions::default();
    let eval = |cands: &[usize], scores: Scores<'_>, target: usize, opts: &EvalOptions| {
        evaluate_one(&scan, cands, scores, target, &RerankMode::None, opts)
    };
    let l3 = [1.0, 2.0, 3.0];
    assert_eq!(
        eval(&[], Scores::Logits(&[]), 0, &opts),
        Err(EvalError::NoCandidates)
    );
    assert_eq!(
        eval(&[0, 1, 2], Scores::Logits(&l3), 3, &opts),
        Err(EvalError::TargetNotCandidate { target: 3 })
    );
    assert_eq!(
        eval(&[0, 1, 9], Scores::Logits(&l3), 0, &opts),
        Err(EvalError::ViewOutOfRange { index: 9, views: 6 })
    );
    assert_eq!(
        eval(&[0, 1, 2], Scores::Logits(&l3), 7, &opts),
        Err(EvalError::ViewOutOfRange { index: 7, views: 6 })
    );
    assert_eq!(
        eval(&[0, 1, 1], Scores::Logits(&l3), 0, &opts),
        Err(EvalError::DuplicateCandidate(1))
    );
    assert_eq!(
        eval(&[0, 1], Scores::Logits(&l3), 0, &opts),
        Err(EvalError::ScoreCount {
            scores: 3,
            candidates: 2
        })
    );
    let e = eval(&[0, 1, 2], Scores::Logits(&[1.0, f32::NAN, 0.0]), 0, &opts).unwrap_err();
    assert!(matches!(e, EvalError::InvalidScore { index: 1, .. }));
    assert!(e.to_string().contains("finite"));
    assert!(
        eval(
            &[0, 1, 2],
            Scores::Logits(&[1.0, f32::INFINITY, 0.0]),
            0,
            &opts
        )
        .is_err()
    );
    assert!(matches!(
        eval(
            &[0, 1, 2],
            Scores::Probabilities(&[0.5, -0.1, 0.6]),
            0,
            &opts
        ),
        Err(EvalError::InvalidScore { index: 1, .. })
    ));
    assert_eq!(
        eval(&[0, 1, 2], Scores::Probabilities(&[0.0; 3]), 0, &opts),
        Err(EvalError::ZeroProbability)
    );
    let bad = EvalOptions {
        close_threshold_m: f32::NAN,
        ..opts
    };
    assert!(matches!(
        eval(&[0, 1, 2], Scores::Logits(&l3), 0, &bad),
        Err(EvalError::InvalidThreshold(t)) if t.is_nan()
    ));
    let zero = EvalOptions {
        close_threshold_m: 0.0,
        ..opts
    };
    assert!(eval(&[0, 1, 2], Scores::Logits(&l3), 0, &zero).is_err());
    assert!(matches!(
        ScanData::new(&d, &r[..3]),
        Err(EvalError::RegionCount {
            regions: 3,
            views: 6
        })
    ));
    assert!(
        ScanData::new(&d, &r)
            .unwrap()
            .with_unreachable_penalty(0.0)
            .is_err()
    );
    let bad_mode = RerankMode::Smooth { sigma_m: -1.0 };
    assert!(matches!(
        evaluate_one(&scan, &ALL6, Scores::Logits(&[0.0; 6]), 0, &bad_mode, &opts),
        Err(EvalError::Rerank(_))
    ));
    assert!(random_expectation(&scan, &[], 0, &opts).is_err());
    assert!(random_expectation(&scan, &[1, 2], 0, &opts).is_err());
    // Empty scan: every query is an error.
    let empty = DistMatrix::shortest_paths(0, &[]);
    let empty_scan = ScanData::new(&empty, &[]).unwrap();
    assert!(
        evaluate_one(
            &empty_scan,
            &[0],
            Scores::Logits(&[0.0]),
            0,
            &RerankMode::None,
            &opts
        )
        .is_err()
    );
}

// ---------------------------------------------------------------------------------------
// Simulation: spatially correlated noise, where reranking with distances should help.

/// A `w × h` grid of views `spacing` metres apart (4-connected).
fn grid(w: usize, h: usize, spacing: f64) -> DistMatrix {
    let mut edges = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let v = y * w + x;
            if x + 1 < w {
                edges.push(edge(v, v + 1, spacing));
            }
            if y + 1 < h {
                edges.push(edge(v, v + w, spacing));
            }
        }
    }
    DistMatrix::shortest_paths(w * h, &edges)
}

/// Real Matterport3D graphs when the shared data is present, else two grids.
fn simulation_scans() -> Vec<(String, DistMatrix)> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/mp3d");
    let mut scans = Vec::new();
    if let Ok(dataset) = crate::dataset::Dataset::open(&root) {
        for id in [
            "17DRP5sb8fy",
            "1LXtFkjw3qL",
            "1pXnuDYAj8r",
            "2azQ1b91cZZ",
            "5LpN3gDmAk7",
        ] {
            if let Ok(scan) = dataset.load_scan(id) {
                let d = DistMatrix::shortest_paths(scan.views.len(), &scan.edges);
                scans.push((id.to_string(), d));
            }
        }
    }
    if scans.is_empty() {
        scans.push(("grid-12x10".into(), grid(12, 10, 2.2)));
        scans.push(("grid-20x6".into(), grid(20, 6, 2.2)));
    }
    scans
}

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn kernel_matrix(d: &DistMatrix, length: f64) -> Vec<f64> {
    d.as_slice()
        .iter()
        .map(|&x| {
            if x.is_finite() {
                (-(f64::from(x).powi(2)) / (2.0 * length * length)).exp()
            } else {
                0.0
            }
        })
        .collect()
}

/// Parameters of the simulated model (see [`simulate`]).
#[derive(Debug, Clone, Copy)]
struct SimParams {
    /// Width (m) of the signal bump around the target.
    signal_width: f64,
    /// Correlation length (m) of the smooth noise.
    noise_length: f64,
    /// Standard deviation of the smooth noise (signal peak = 1).
    smooth_noise: f64,
    /// Standard deviation of the per-view white noise.
    white_noise: f64,
    /// Logit scale: logits = beta · score.
    beta: f64,
    queries_per_scan: usize,
    seed: u64,
}

const MODES: [RerankMode; 5] = [
    RerankMode::None,
    RerankMode::ExpectedDistance,
    RerankMode::Within { radius_m: 3.0 },
    RerankMode::Smooth { sigma_m: 2.0 },
    RerankMode::Smooth { sigma_m: 1.0 },
];

/// Simulated queries on `scans`: per query a uniform target, scores = a Gaussian bump of
/// height 1 and width `signal_width` at the target + smooth noise (white noise convolved
/// with a Gaussian kernel of `noise_length` over graph distance, standardised, times
/// `smooth_noise`) + white noise; logits = `beta` · scores; protocol `all`. Returns the
/// metrics per mode of [`MODES`], then the random baseline.
fn simulate(scans: &[(String, DistMatrix)], p: SimParams) -> (Vec<Metrics>, Metrics) {
    let opts = EvalOptions::default();
    let mut rng = ChaCha8Rng::seed_from_u64(p.seed);
    let mut rows: Vec<Accumulator> = vec![Accumulator::new(); MODES.len()];
    let mut random = Accumulator::new();
    for (_, d) in scans {
        let n = d.len();
        let regions = vec![None; n];
        let mut scan = ScanData::new(d, &regions).unwrap();
        scan.prepare(&MODES).unwrap();
        let signal_k = kernel_matrix(d, p.signal_width);
        let noise_k = kernel_matrix(d, p.noise_length);
        let candidates: Vec<usize> = (0..n).collect();
        for _ in 0..p.queries_per_scan {
            let target = (rng.random::<u64>() % n as u64) as usize;
            let z: Vec<f64> = (0..n).map(|_| gaussian(&mut rng)).collect();
            let mut smooth = vec![0.0f64; n];
            for (u, &zu) in z.iter().enumerate() {
                for (s, &k) in smooth.iter_mut().zip(&noise_k[u * n..(u + 1) * n]) {
                    *s += k * zu;
                }
            }
            let mean = smooth.iter().sum::<f64>() / n as f64;
            let sd = (smooth.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64)
                .sqrt()
                .max(1e-12);
            let logits: Vec<f32> = (0..n)
                .map(|v| {
                    let score = signal_k[target * n + v]
                        + p.smooth_noise * (smooth[v] - mean) / sd
                        + p.white_noise * gaussian(&mut rng);
                    (p.beta * score) as f32
                })
                .collect();
            let outcomes = evaluate(
                &scan,
                &candidates,
                Scores::Logits(&logits),
                target,
                &MODES,
                &opts,
            )
            .unwrap();
            for (row, o) in rows.iter_mut().zip(&outcomes) {
                row.add(o);
            }
            random.add_expectation(&random_expectation(&scan, &candidates, target, &opts).unwrap());
        }
    }
    (
        rows.iter().map(|a| a.metrics().unwrap()).collect(),
        random.metrics().unwrap(),
    )
}

fn print_table(rows: &[Metrics], random: &Metrics) {
    eprintln!("mode               n     hits@1  close  success error(m)  mrr    unreachable");
    let print = |name: &str, m: &Metrics| {
        eprintln!(
            "{name:<18} {:<5} {:.3}   {:.3}  {:.3}   {:6.2}   {:.3}  {}",
            m.n,
            m.hits_at_1,
            m.close,
            m.success,
            m.error_m.unwrap_or(f64::NAN),
            m.mrr,
            m.unreachable
        )
    };
    print("random", random);
    for (mode, m) in MODES.iter().zip(rows) {
        print(&mode.to_string(), m);
    }
}

/// A parameter sweep, for exploring where reranking helps (`cargo test --release --lib
/// simulation_sweep -- --ignored --nocapture`).
#[test]
#[ignore]
fn simulation_sweep() {
    let scans = simulation_scans();
    for signal_width in [2.0, 4.0] {
        for noise_length in [1.5, 3.0, 6.0] {
            for (smooth_noise, white_noise) in [(0.5, 0.0), (0.35, 0.35), (0.2, 0.5)] {
                for beta in [3.0, 6.0, 12.0] {
                    let p = SimParams {
                        signal_width,
                        noise_length,
                        smooth_noise,
                        white_noise,
                        beta,
                        queries_per_scan: 200,
                        seed: 7,
                    };
                    let (rows, _) = simulate(&scans, p);
                    eprintln!(
                        "sw {signal_width} nl {noise_length} sn {smooth_noise} wn {white_noise} beta {beta}: \
                         hits {:.3} | error none {:.2} exp {:.2} | close none {:.3} within {:.3} smooth2 {:.3}",
                        rows[0].hits_at_1,
                        rows[0].error_m.unwrap(),
                        rows[1].error_m.unwrap(),
                        rows[0].close,
                        rows[2].close,
                        rows[3].close,
                    );
                }
            }
        }
    }
}

#[test]
fn simulation_distance_reranking_beats_argmax() {
    let scans = simulation_scans();
    for (id, d) in &scans {
        eprintln!("simulation scan {id}: {} views", d.len());
    }
    let p = SimParams {
        signal_width: 4.0,
        noise_length: 3.0,
        smooth_noise: 0.35,
        white_noise: 0.35,
        beta: 4.5,
        queries_per_scan: 300,
        seed: 2024,
    };
    eprintln!("{p:?}");
    let (metrics, random) = simulate(&scans, p);
    print_table(&metrics, &random);
    let (argmax, expected, within) = (&metrics[0], &metrics[1], &metrics[2]);
    let (e_arg, e_exp) = (argmax.error_m.unwrap(), expected.error_m.unwrap());
    assert!(
        e_exp < e_arg * 0.93,
        "expected-distance error {e_exp:.2} m should be at least 7% below argmax's {e_arg:.2} m"
    );
    assert!(
        within.close > argmax.close + 0.04,
        "within:3 close {:.3} should be at least 4 points above argmax's {:.3}",
        within.close,
        argmax.close
    );
    // The model is far better than random.
    assert!(argmax.hits_at_1 > 3.0 * random.hits_at_1);

    // For the record (no assertion): when the noise is only smooth, and correlated over
    // a longer distance than the signal's width, the mass of a broad noise bump outweighs
    // the narrow true peak and reranking by mass hurts (see `simulation_sweep`).
    let adverse = SimParams {
        signal_width: 2.0,
        noise_length: 6.0,
        smooth_noise: 0.5,
        white_noise: 0.0,
        ..p
    };
    eprintln!("{adverse:?}");
    let (metrics, random) = simulate(&scans, adverse);
    print_table(&metrics, &random);
}
