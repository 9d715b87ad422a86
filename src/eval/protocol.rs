//! Evaluation protocols: which views of the target's scan a query chooses among.
//!
//! - `all`: every view of the target's scan that has a vector (the paper's main task,
//!   Table 1).
//! - `choices:N`: the target plus `N − 1` other views of the same scan (among those with
//!   a vector) drawn uniformly without replacement (the human-baseline task, Table 2,
//!   `N = 20`). A scan with fewer than `N` such views gives all of them.
//! - `ask:K`: every view, as `all`, and after the query's own turns K questions asked by
//!   vlloc and answered by a simulated person, with a random-question and a no-question
//!   control beside them (see [`super::ask`]); at most [`MAX_FOLLOW_UPS`].
//!
//! The draw for a query depends only on `(seed, query id)`: a ChaCha8 generator seeded
//! with SHA-256 of a domain tag, the seed (little-endian) and the id's UTF-8 bytes, then a
//! partial Fisher–Yates shuffle with rejection-sampled indices (no modulo bias). Adding,
//! removing or reordering queries never changes another query's candidates, and the
//! sequence does not depend on `rand`'s own (version-dependent) sampling algorithms.
//!
//! Candidates are returned **sorted by view index**, whatever the protocol. This matters:
//! ties in the ranking are broken by lower view index, so the target's position in the
//! candidate list must not depend on its being the target.
use std::fmt;
use std::str::FromStr;

use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sha2::{Digest, Sha256};

/// Which views a query chooses among.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Protocol {
    /// Every view of the scan that has a vector (`all`).
    All,
    /// The target and `n − 1` random others of the same scan (`choices:N`).
    Choices {
        /// Number of candidates, at least 1.
        n: usize,
    },
    /// Every view, and `follow_ups` questions asked after the query's turns (`ask:K`).
    Ask {
        /// Questions asked, 1 to [`MAX_FOLLOW_UPS`].
        follow_ups: usize,
    },
}

/// The most questions `ask:K` asks: each is a turn, and a query's turns are bounded.
pub const MAX_FOLLOW_UPS: usize = 10;

impl Protocol {
    /// The paper's human-baseline protocol, `choices:20`.
    pub const HUMAN_BASELINE: Protocol = Protocol::Choices { n: 20 };

    /// The candidates for one query, sorted by view index.
    ///
    /// `available` lists the views of the target's scan that have a vector (indices into
    /// the scan's views, any order, duplicates ignored); `target` must be one of them.
    pub fn candidates(
        &self,
        seed: u64,
        query_id: &str,
        target: usize,
        available: &[usize],
    ) -> Result<Vec<usize>, ProtocolError> {
        let mut pool = available.to_vec();
        pool.sort_unstable();
        pool.dedup();
        if pool.binary_search(&target).is_err() {
            return Err(ProtocolError::TargetUnavailable { target });
        }
        let n = match *self {
            Protocol::All | Protocol::Ask { .. } => return Ok(pool),
            Protocol::Choices { n: 0 } => return Err(ProtocolError::ZeroChoices),
            Protocol::Choices { n } => n,
        };
        if pool.len() <= n {
            return Ok(pool);
        }
        pool.retain(|&v| v != target);
        let mut rng = query_rng(seed, query_id);
        let k = n - 1;
        for i in 0..k {
            let j = i + uniform_below(&mut rng, (pool.len() - i) as u64) as usize;
            pool.swap(i, j);
        }
        pool.truncate(k);
        pool.push(target);
        pool.sort_unstable();
        Ok(pool)
    }
}

impl fmt::Display for Protocol {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Protocol::All => f.write_str("all"),
            Protocol::Choices { n } => write!(f, "choices:{n}"),
            Protocol::Ask { follow_ups } => write!(f, "ask:{follow_ups}"),
        }
    }
}

impl serde::Serialize for Protocol {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.collect_str(self)
    }
}

/// Why a protocol did not parse; its message says what was expected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid protocol `{input}`: {problem}")]
pub struct ParseProtocolError {
    input: String,
    problem: String,
}

impl FromStr for Protocol {
    type Err = ParseProtocolError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = |problem: &str| ParseProtocolError {
            input: s.to_string(),
            problem: problem.to_string(),
        };
        match s.trim().split_once(':') {
            None if s.trim() == "all" => Ok(Protocol::All),
            Some(("choices", n)) => match n.trim().parse::<usize>() {
                Ok(0) => Err(err(
                    "the number of choices must be at least 1, e.g. `choices:20`",
                )),
                Ok(n) => Ok(Protocol::Choices { n }),
                Err(_) => Err(err(
                    "the number of choices must be a whole number, e.g. `choices:20`",
                )),
            },
            Some(("ask", k)) => match k.trim().parse::<usize>() {
                Ok(k) if (1..=MAX_FOLLOW_UPS).contains(&k) => Ok(Protocol::Ask { follow_ups: k }),
                _ => Err(err(&format!(
                    "the number of questions must be a whole number from 1 to {MAX_FOLLOW_UPS}, e.g. `ask:3`"
                ))),
            },
            None if s.trim() == "ask" => Err(err(
                "`ask` needs the number of questions: `ask:K`, e.g. `ask:3`",
            )),
            None if s.trim() == "choices" => Err(err(
                "`choices` needs the number of candidates: `choices:N`, e.g. `choices:20`",
            )),
            _ => Err(err(
                "expected `all` (every view of the scan), `choices:N` (the target and N-1 random views, e.g. `choices:20`) or `ask:K` (every view, and K questions answered from facts.jsonl, e.g. `ask:3`)",
            )),
        }
    }
}

/// Why a query's candidates could not be drawn.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ProtocolError {
    /// The target view has no vector (or is not a view of the scan).
    #[error("target view {target} is not among the scan's views with a vector")]
    TargetUnavailable {
        /// The target's view index.
        target: usize,
    },
    /// `choices:0`.
    #[error("choices:0 has no candidates; use choices:N with N >= 1")]
    ZeroChoices,
}

fn query_rng(seed: u64, query_id: &str) -> ChaCha8Rng {
    seeded_rng(b"vlloc/eval/choices/v1\0", seed, query_id)
}

/// A generator for one draw of one query: ChaCha8 seeded with SHA-256 of a domain tag, the
/// seed (little-endian) and the query id, so that no draw depends on another query.
pub(crate) fn seeded_rng(domain: &[u8], seed: u64, query_id: &str) -> ChaCha8Rng {
    let mut h = Sha256::new();
    h.update(domain);
    h.update(seed.to_le_bytes());
    h.update(query_id.as_bytes());
    ChaCha8Rng::from_seed(h.finalize().into())
}

/// Uniform integer in `0..bound` (`bound >= 1`) by rejection, without modulo bias.
pub(crate) fn uniform_below(rng: &mut impl RngCore, bound: u64) -> u64 {
    // Accept x below the largest multiple of `bound` that fits in u64.
    let limit = u64::MAX - u64::MAX % bound;
    loop {
        let x = rng.next_u64();
        if x < limit {
            return x % bound;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    #[test]
    fn parse_and_display() {
        assert_eq!("all".parse::<Protocol>().unwrap(), Protocol::All);
        assert_eq!(
            "choices:20".parse::<Protocol>().unwrap(),
            Protocol::HUMAN_BASELINE
        );
        for p in [
            Protocol::All,
            Protocol::Choices { n: 7 },
            Protocol::Ask { follow_ups: 3 },
        ] {
            assert_eq!(p.to_string().parse::<Protocol>().unwrap(), p);
        }
        let msg = |s: &str| s.parse::<Protocol>().unwrap_err().to_string();
        assert!(msg("choices").contains("choices:N"));
        assert!(msg("choices:0").contains("at least 1"));
        assert!(msg("choices:x").contains("whole number"));
        assert!(msg("choices:-3").contains("whole number"));
        assert!(msg("random").contains("expected `all`"));
        assert!(msg("all:3").contains("expected `all`"));
        assert!(msg("ask").contains("ask:K"));
        assert!(msg("ask:0").contains("from 1 to"));
        assert!(msg("ask:11").contains("from 1 to"));
    }

    #[test]
    fn all_is_every_available_view_sorted() {
        let c = Protocol::All
            .candidates(1, "q", 4, &[9, 4, 2, 2, 7])
            .unwrap();
        assert_eq!(c, [2, 4, 7, 9]);
    }

    #[test]
    fn choices_always_contain_the_target_and_only_the_scans_views() {
        let available: Vec<usize> = (0..50).filter(|v| v % 3 != 0).collect();
        for q in 0..200 {
            let target = available[q % available.len()];
            let id = format!("q{q}");
            let c = Protocol::HUMAN_BASELINE
                .candidates(42, &id, target, &available)
                .unwrap();
            assert_eq!(c.len(), 20);
            assert!(c.contains(&target));
            assert!(c.iter().all(|v| available.contains(v)), "{c:?}");
            assert!(c.windows(2).all(|w| w[0] < w[1]), "sorted and distinct");
        }
    }

    #[test]
    fn choices_are_deterministic_per_seed_and_id_not_position() {
        let available: Vec<usize> = (0..100).collect();
        let draw = |seed, id: &str| {
            Protocol::HUMAN_BASELINE
                .candidates(seed, id, 5, &available)
                .unwrap()
        };
        assert_eq!(draw(7, "abc"), draw(7, "abc"));
        assert_ne!(draw(7, "abc"), draw(8, "abc"));
        assert_ne!(draw(7, "abc"), draw(7, "abd"));
        // Pinned: the stream must not change across releases (eval results would move).
        let golden = draw(0, "q1");
        assert_eq!(
            golden, GOLDEN_Q1,
            "choices:20 draw for (seed 0, id q1) changed"
        );
        // The available list's order does not matter.
        let mut shuffled = available.clone();
        shuffled.reverse();
        assert_eq!(
            Protocol::HUMAN_BASELINE
                .candidates(0, "q1", 5, &shuffled)
                .unwrap(),
            golden
        );
    }

    const GOLDEN_Q1: [usize; 20] = [
        0, 4, 5, 6, 9, 15, 18, 20, 22, 23, 26, 30, 33, 44, 51, 54, 69, 82, 93, 98,
    ];

    #[test]
    fn small_scans_give_every_view() {
        let c = Protocol::HUMAN_BASELINE
            .candidates(3, "q", 2, &[0, 1, 2, 3])
            .unwrap();
        assert_eq!(c, [0, 1, 2, 3]);
        let exactly = (0..20).collect::<Vec<_>>();
        assert_eq!(
            Protocol::HUMAN_BASELINE
                .candidates(3, "q", 2, &exactly)
                .unwrap(),
            exactly
        );
        let one = Protocol::Choices { n: 1 }
            .candidates(3, "q", 2, &exactly)
            .unwrap();
        assert_eq!(one, [2]);
    }

    #[test]
    fn errors_instead_of_panics() {
        assert_eq!(
            Protocol::All.candidates(0, "q", 5, &[1, 2]),
            Err(ProtocolError::TargetUnavailable { target: 5 })
        );
        assert_eq!(
            Protocol::HUMAN_BASELINE.candidates(0, "q", 0, &[]),
            Err(ProtocolError::TargetUnavailable { target: 0 })
        );
        assert_eq!(
            Protocol::Choices { n: 0 }.candidates(0, "q", 1, &[1, 2]),
            Err(ProtocolError::ZeroChoices)
        );
    }

    #[test]
    fn others_are_drawn_uniformly() {
        // 10 views, target 0, choices:4: each of the 9 others is drawn with probability 3/9.
        let available: Vec<usize> = (0..10).collect();
        let trials = 9000;
        let mut counts: BTreeMap<usize, usize> = BTreeMap::new();
        for q in 0..trials {
            let c = Protocol::Choices { n: 4 }
                .candidates(11, &format!("query-{q}"), 0, &available)
                .unwrap();
            for v in c.into_iter().filter(|&v| v != 0) {
                *counts.entry(v).or_default() += 1;
            }
        }
        assert_eq!(counts.len(), 9);
        let expected = trials as f64 / 3.0;
        for (v, n) in counts {
            // sd = sqrt(9000 · 1/3 · 2/3) ≈ 44.7; allow 5 sd.
            assert!(
                (n as f64 - expected).abs() < 225.0,
                "view {v}: {n} vs {expected}"
            );
        }
    }

    #[test]
    fn uniform_below_stays_in_range() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for bound in [1u64, 2, 3, 7, 1 << 40, u64::MAX] {
            for _ in 0..100 {
                assert!(uniform_below(&mut rng, bound) < bound);
            }
        }
    }
}
