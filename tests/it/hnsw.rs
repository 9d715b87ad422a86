//! `locate --approx` and the HNSW graph built at index time: approx against exact on the
//! small real scans with the tiny CLIP, recall@10 on a 10,000-view synthetic store, old
//! graphs removed, a missing graph falling back to exact search, a killed build.
use std::collections::HashSet;
use std::time::Instant;

use vlloc::search::hnsw::{self, HnswIndex, HnswParams, synthetic};
use vlloc::search::{Pooling, ScanHit, search_all_scans};
use vlloc::store::index_dir::IndexReader;

/// recall@10 of `approx` against `exact`: the share of exact top-10 views found.
fn recall(exact: &[ScanHit], approx: &[ScanHit]) -> f64 {
    let truth: HashSet<(&str, usize)> = exact.iter().map(|h| (h.scan.as_str(), h.view)).collect();
    let found = approx
        .iter()
        .filter(|h| truth.contains(&(h.scan.as_str(), h.view)))
        .count();
    found as f64 / truth.len().max(1) as f64
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// The figures of issue 5: recall@10 and median query time, approx vs exact, and the build
/// time, on a 10,000-view synthetic store. Run with
/// `cargo test --release --test it hnsw::measure -- --ignored --nocapture`
/// (`HNSW_M`, `HNSW_EFC`, `HNSW_EF`, `HNSW_UNIFORM=1`, `HNSW_VIEWS` to vary it).
#[test]
#[ignore = "measurement: run in release with --ignored --nocapture"]
fn measure() {
    let dir = crate::util::tempdir();
    let spec = synthetic::Spec {
        uniform: std::env::var("HNSW_UNIFORM").is_ok_and(|v| v == "1"),
        scans: env_usize("HNSW_VIEWS", 10_000) / 100,
        ..synthetic::Spec::default()
    };
    let rooms = env_usize("HNSW_ROOMS", spec.rooms_per_scan);
    let spec = synthetic::Spec {
        rooms_per_scan: rooms,
        ..spec
    };
    let t = Instant::now();
    synthetic::write_store(dir.path(), &spec).unwrap();
    eprintln!("store written in {:.1} s", t.elapsed().as_secs_f64());
    let snap = IndexReader::open(dir.path())
        .unwrap()
        .snapshot(None)
        .unwrap();
    let noise = std::env::var("HNSW_QNOISE")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1.0f32);
    let queries = synthetic::queries(&snap, 200, noise, 11);
    let defaults = HnswParams::default();
    let configs = std::env::var("HNSW_CONFIGS").unwrap_or_else(|_| {
        format!(
            "{}:{}",
            defaults.max_nb_connection, defaults.ef_construction
        )
    });
    for config in configs.split(',') {
        let (m, efc) = config.split_once(':').unwrap();
        let params = HnswParams {
            max_nb_connection: m.parse().unwrap(),
            ef_construction: efc.parse().unwrap(),
            ef_search: env_usize("HNSW_EF", defaults.ef_search),
        };
        let t = Instant::now();
        let index = HnswIndex::build(&snap, &params).unwrap();
        let build_s = t.elapsed().as_secs_f64();
        let gdir = dir.path().join(format!("g-{m}-{efc}"));
        let t = Instant::now();
        index.save(&gdir).unwrap();
        let save_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let index = HnswIndex::load(&gdir).unwrap();
        let load_s = t.elapsed().as_secs_f64();
        println!(
            "rows {} uniform {} rooms/scan {rooms} query noise {noise}: M {m} ef_c {efc}: build {build_s:.2} s, save {save_s:.2} s, load {load_s:.3} s",
            index.rows(),
            spec.uniform
        );
        for ef in [16, 32, 64, params.ef_search, 192] {
            let (mut recalls, mut t_exact, mut t_approx) = (Vec::new(), Vec::new(), Vec::new());
            for q in &queries {
                let t = Instant::now();
                let (exact, _) = search_all_scans(&snap, q, 10, Pooling::Max, 100.0);
                t_exact.push(t.elapsed().as_secs_f64() * 1e3);
                let t = Instant::now();
                let (approx, _) =
                    hnsw::search_all_scans_approx_ef(&snap, &index, q, 10, Pooling::Max, 100.0, ef)
                        .unwrap();
                t_approx.push(t.elapsed().as_secs_f64() * 1e3);
                recalls.push(recall(&exact, &approx));
            }
            let mean_recall = recalls.iter().sum::<f64>() / recalls.len() as f64;
            println!(
                "  ef {ef:>3}: recall@10 {mean_recall:.4} (min {:.1}); median query exact {:.3} ms, approx {:.3} ms",
                recalls.iter().copied().fold(1.0, f64::min),
                median(t_exact),
                median(t_approx),
            );
        }
    }
}
