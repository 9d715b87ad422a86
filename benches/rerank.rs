//! Graph-distance reranking speed on real Matterport3D buildings.
//!
//! The scans are read from `../shared/data/mp3d` (the 90 real navigation graphs) through the
//! crate's dataset reader, and their all-pairs distances computed by `DistMatrix`: the
//! median-sized scan (a typical per-scan candidate set: every view of the building) and the
//! largest. The probabilities are a softmax of `100 * cosine` over scores like CLIP's (a few
//! views near the top, the rest far below), so `expected-distance` skips nothing and the
//! `smooth` kernel sees realistic weights.
//!
//! - `rerank/{mode}/{scan}-{n}`: `rerank()` as `vlloc locate` calls it (the default unreachable
//!   penalty and `smooth`'s kernel computed on the fly).
//! - `rerank/prepared-{mode}/{scan}-{n}`: `Reranker::rerank`, as `vlloc eval` calls it (the
//!   transformed matrix prepared once per scan).
//! - `rerank/default_penalty/{scan}-{n}` and `rerank/shortest_paths/{scan}-{n}`.
//!
//! `cargo bench --bench rerank`. Without `../shared` every benchmark is skipped with a message.
use std::hint::black_box;
use std::path::Path;
use std::time::Duration;

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use vlloc::dataset::{Dataset, Scan};
use vlloc::graph::DistMatrix;
use vlloc::rerank::{RerankMode, Reranker, default_unreachable_penalty, rerank};
use vlloc::search::probabilities;

/// The median-sized and the largest real scan, or nothing (with a message) without them.
fn real_scans() -> Vec<Scan> {
    let root = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/..")).join("../shared/data/mp3d");
    let dataset = match Dataset::open(&root) {
        Ok(d) => d,
        Err(e) => {
            eprintln!(
                "benches/rerank: the real Matterport3D graphs are not at {} ({e}); skipping",
                root.display()
            );
            return Vec::new();
        }
    };
    let mut scans: Vec<Scan> = dataset
        .scan_ids()
        .expect("scan ids")
        .iter()
        .map(|id| dataset.load_scan(id).expect("a real scan"))
        .collect();
    scans.sort_by_key(|s| (s.views.len(), s.id.clone()));
    let median = scans.len() / 2;
    let largest = scans.len().saturating_sub(1);
    let mut picked = vec![scans[median].clone()];
    if largest != median {
        picked.push(scans[largest].clone());
    }
    picked
}

/// Scores like CLIP's for one description: a handful of views near 0.3, most about 0.2 with
/// spread (deterministic xorshift), as probabilities `softmax(100 * score)`.
fn clip_like_probs(n: usize, seed: u64) -> Vec<f32> {
    let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let scores: Vec<Option<f32>> = (0..n)
        .map(|i| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let u = (state >> 40) as f32 / (1u64 << 24) as f32;
            Some(if i % 37 == 5 {
                0.28 + 0.04 * u
            } else {
                0.15 + 0.1 * u
            })
        })
        .collect();
    probabilities(&scores, 100.0)
}

fn bench_rerank(c: &mut Criterion) {
    let scans = real_scans();
    if scans.is_empty() {
        return;
    }
    let mut g = c.benchmark_group("rerank");
    g.sample_size(30)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2));
    for scan in &scans {
        let n = scan.views.len();
        let label = format!("{}-{n}", scan.id);
        let distances = DistMatrix::shortest_paths(n, &scan.edges);
        let probs = clip_like_probs(n, 3);
        g.bench_function(BenchmarkId::new("shortest_paths", &label), |b| {
            b.iter(|| DistMatrix::shortest_paths(n, black_box(&scan.edges)))
        });
        g.bench_function(BenchmarkId::new("default_penalty", &label), |b| {
            b.iter(|| default_unreachable_penalty(black_box(&distances)))
        });
        for mode in RerankMode::STANDARD {
            g.bench_function(BenchmarkId::new(mode.to_string(), &label), |b| {
                b.iter(|| rerank(black_box(&probs), &distances, &mode).expect("rerank"))
            });
            let prepared = Reranker::new(&distances, &mode).expect("prepare");
            g.bench_function(BenchmarkId::new(format!("prepared-{mode}"), &label), |b| {
                b.iter(|| prepared.rerank(black_box(&probs)).expect("rerank"))
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench_rerank);
criterion_main!(benches);
