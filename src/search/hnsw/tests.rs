//! Unit tests of the HNSW graph: parameters, the distance, build/save/load/search round
//! trips, views without vectors, [`super::build_for_live`]'s lifetime rules and damaged graphs.
use std::path::Path;

use hnsw_rs::anndists::dist::distances::Distance;

use super::{
    CosineDistance, HNSW_DIR, HnswError, HnswIndex, HnswParams, MANIFEST_FILE, build_for_live,
    generation_dir, open_for, search_all_scans_approx,
};
use crate::dataset::Scan;
use crate::graph::DistMatrix;
use crate::search::{Pooling, search_all_scans};
use crate::store::index_dir::{
    IndexConfig, IndexReader, ModelInfo, Snapshot, ViewEntry, ViewVectors, Writer,
};
use crate::store::synthetic::{Spec, normalize, write_store};
use crate::store::vectors::Dtype;

fn small(dtype: Dtype, crops: usize) -> Spec {
    Spec {
        scans: 4,
        views_per_scan: 30,
        rooms_per_scan: 3,
        dim: 16,
        vectors_per_view: crops,
        dtype,
        uniform: false,
        seed: 3,
        model: None,
    }
}

fn snapshot(root: &Path) -> Snapshot {
    IndexReader::open(root).unwrap().snapshot(None).unwrap()
}

#[test]
fn parameters_out_of_range_are_errors_not_exits() {
    for bad in [
        HnswParams {
            max_nb_connection: 300,
            ..HnswParams::default()
        },
        HnswParams {
            max_nb_connection: 1,
            ..HnswParams::default()
        },
        HnswParams {
            ef_search: 0,
            ..HnswParams::default()
        },
    ] {
        assert!(matches!(bad.validate(), Err(HnswError::Invalid(_))));
    }
    HnswParams::default().validate().unwrap();
}

#[test]
fn the_distance_never_goes_negative() {
    let mut v: Vec<f32> = (0..512).map(|i| ((i * 37 % 101) as f32).sin()).collect();
    normalize(&mut v);
    assert_eq!(CosineDistance.eval(&v, &v), 0.0);
    let (a, b) = ([1.0, 0.0], [0.0, 1.0]);
    assert_eq!(CosineDistance.eval(&a, &b), 1.0);
    assert_eq!(CosineDistance.eval(&a, &[-1.0, 0.0]), 2.0);
}

#[test]
fn build_save_load_search_round_trip_with_crops_and_f16() {
    for (dtype, crops) in [(Dtype::F32, 1), (Dtype::F16, 1), (Dtype::F32, 3)] {
        let dir = tempfile::tempdir().unwrap();
        write_store(dir.path(), &small(dtype, crops)).unwrap();
        let snap = snapshot(dir.path());
        let built = HnswIndex::build(&snap, &HnswParams::default()).unwrap();
        assert_eq!(built.rows(), 4 * 30 * crops);
        let gdir = dir.path().join("g");
        built.save(&gdir).unwrap();
        let loaded = HnswIndex::load(&gdir).unwrap();
        loaded.check(&snap, &gdir).unwrap();
        assert_eq!(loaded.scans(), built.scans());
        for (si, (scan, slice)) in snap.scans.iter().enumerate().take(2) {
            let q = slice.vectors.row(slice.rows[7].start);
            // A stored row finds its own view first, before and after the reload.
            for graph in [&built, &loaded] {
                let hits = graph.search(&q, 5);
                assert_eq!((hits[0].scan.as_str(), hits[0].view), (scan.as_str(), 7));
                assert!(hits.len() == 5 && hits.windows(2).all(|w| w[0].score >= w[1].score));
            }
            let (exact, exact_norm) = search_all_scans(&snap, &q, 10, Pooling::Max, 100.0);
            let (approx, norm) =
                search_all_scans_approx(&snap, &loaded, &q, 10, Pooling::Max, 100.0).unwrap();
            // 120 views, ef_search 64 rows: the graph finds nearly all of the exact top 10
            // (its build inserts in parallel, so which neighbour it may miss varies from run
            // to run), first the query's own view, each hit scored exactly.
            let what = format!("{dtype:?} crops {crops} scan {si}: {approx:?} against {exact:?}");
            assert_eq!(approx.len(), exact.len(), "{what}");
            assert_eq!(approx[0], exact[0], "{what}");
            let found = approx.iter().filter(|hit| exact.contains(hit)).count();
            assert!(found >= 9, "{found} of the exact top 10: {what}");
            let (every, _) = search_all_scans(&snap, &q, 4 * 30, Pooling::Max, 100.0);
            assert!(approx.iter().all(|hit| every.contains(hit)), "{what}");
            assert!(norm <= exact_norm + 1e-4);
            let (mean, _) =
                search_all_scans_approx(&snap, &loaded, &q, 3, Pooling::Mean, 100.0).unwrap();
            let (exact_mean, _) = search_all_scans(&snap, &q, 3, Pooling::Mean, 100.0);
            assert_eq!(mean, exact_mean, "mean pooling rescored exactly");
        }
    }
}

fn chain(id: &str, n: usize) -> Scan {
    crate::store::synthetic::chain_scan(id, n, 0.0, |i| format!("{id}{i}"))
}

/// One scan of `n` views, `failed` of which have no vector.
fn write_with_failures(root: &Path, n: usize, failed: &[usize]) {
    let config = IndexConfig {
        model: ModelInfo {
            name: "t".into(),
            fingerprint: hex::encode([1u8; 32]),
            dim: 4,
            logit_scale: 100.0,
        },
        view_mode: "pano".into(),
        vectors_per_view: 1,
        dtype: Dtype::F32,
    };
    let scan = chain("S", n);
    let mut w = Writer::begin(root, config).unwrap();
    let entries = (0..n)
        .map(|i| ViewEntry {
            content_hash: Some(format!("h{i}")),
            vectors: if failed.contains(&i) {
                ViewVectors::Failed {
                    path: None,
                    reason: "missing".into(),
                }
            } else {
                let mut v = vec![1.0, i as f32, (i * i) as f32 * 0.1, 0.5];
                normalize(&mut v);
                ViewVectors::Encoded(v)
            },
        })
        .collect();
    w.write_scan(&scan, DistMatrix::shortest_paths(n, &scan.edges), entries)
        .unwrap();
    w.commit(&serde_json::json!({})).unwrap();
}

#[test]
fn views_without_vectors_map_rows_back_and_an_empty_index_works() {
    let dir = tempfile::tempdir().unwrap();
    write_with_failures(dir.path(), 6, &[0, 3]);
    let snap = snapshot(dir.path());
    let graph = HnswIndex::build(&snap, &HnswParams::default()).unwrap();
    assert_eq!(graph.rows(), 4);
    let q = snap.scans["S"].vectors.row(snap.scans["S"].rows[4].start);
    let (hits, _) = search_all_scans_approx(&snap, &graph, &q, 10, Pooling::Max, 100.0).unwrap();
    let views: Vec<usize> = hits.iter().map(|h| h.view).collect();
    assert_eq!(views[0], 4);
    let mut sorted = views.clone();
    sorted.sort();
    assert_eq!(sorted, vec![1, 2, 4, 5], "failed views are never answers");

    let dir = tempfile::tempdir().unwrap();
    write_with_failures(dir.path(), 2, &[0, 1]);
    let report = build_for_live(dir.path(), &HnswParams::default()).unwrap();
    assert_eq!((report.rows, report.action), (0, "built"));
    let snap = snapshot(dir.path());
    let graph = open_for(dir.path(), &snap).unwrap();
    assert!(graph.search(&[1.0, 0.0, 0.0, 0.0], 3).is_empty());
    let (hits, _) =
        search_all_scans_approx(&snap, &graph, &[1.0, 0.0, 0.0, 0.0], 3, Pooling::Max, 1.0)
            .unwrap();
    assert!(hits.is_empty());
}

#[test]
fn build_for_live_writes_once_cleans_up_and_respects_the_writer_lock() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    write_store(root, &small(Dtype::F32, 1)).unwrap();
    let hdir = root.join(HNSW_DIR);
    std::fs::create_dir_all(hdir.join(".g1.tmp-99999")).unwrap();
    std::fs::create_dir_all(hdir.join("g0")).unwrap();
    let first = build_for_live(root, &HnswParams::default()).unwrap();
    assert_eq!((first.generation, first.action), (1, "built"));
    let names = |d: &Path| {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };
    assert_eq!(names(&hdir), vec!["g1"]);
    assert_eq!(
        names(&hdir.join("g1")),
        vec!["graph.hnsw.data", "graph.hnsw.graph", "manifest.json"]
    );
    let again = build_for_live(root, &HnswParams::default()).unwrap();
    assert_eq!(again.action, "present");
    // Other parameters: rebuilt, not kept.
    let other = HnswParams {
        max_nb_connection: 8,
        ..HnswParams::default()
    };
    assert_eq!(build_for_live(root, &other).unwrap().action, "built");
    let snap = snapshot(root);
    assert_eq!(open_for(root, &snap).unwrap().params(), &other);
    // A writer holds the lock: refused, nothing touched.
    let writer = Writer::begin(root, snap.config.clone()).unwrap();
    let e = build_for_live(root, &HnswParams::default()).err().unwrap();
    assert!(e.to_string().contains("another `vlloc index`"), "{e}");
    drop(writer);
}

#[test]
fn damaged_or_foreign_graphs_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    write_store(root, &small(Dtype::F32, 1)).unwrap();
    build_for_live(root, &HnswParams::default()).unwrap();
    let snap = snapshot(root);
    let g1 = generation_dir(root, 1);
    // Truncated graph file.
    let graph_file = g1.join("graph.hnsw.graph");
    let bytes = std::fs::read(&graph_file).unwrap();
    std::fs::write(&graph_file, &bytes[..bytes.len() / 2]).unwrap();
    let e = open_for(root, &snap).err().unwrap().to_string();
    assert!(
        e.contains("graph.hnsw.graph") && e.contains("corrupt"),
        "{e}"
    );
    std::fs::write(&graph_file, &bytes).unwrap();
    open_for(root, &snap).unwrap();
    // A manifest from the future, or not JSON.
    let manifest = g1.join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&manifest).unwrap();
    std::fs::write(&manifest, text.replace("\"format\": 1", "\"format\": 9")).unwrap();
    let e = open_for(root, &snap).err().unwrap().to_string();
    assert!(e.contains("manifest.json") && e.contains("format 9"), "{e}");
    std::fs::write(&manifest, "{").unwrap();
    let e = open_for(root, &snap).err().unwrap().to_string();
    assert!(e.contains("not JSON"), "{e}");
    std::fs::write(&manifest, &text).unwrap();
    // A graph of other vectors (a generation whose scan changed) is stale.
    let other = tempfile::tempdir().unwrap();
    write_store(
        other.path(),
        &Spec {
            seed: 4,
            ..small(Dtype::F32, 1)
        },
    )
    .unwrap();
    let foreign = snapshot(other.path());
    let e = HnswIndex::load(&g1)
        .unwrap()
        .check(&foreign, &g1)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("does not match the index"), "{e}");
    // No graph at all.
    std::fs::remove_dir_all(&g1).unwrap();
    assert!(matches!(
        open_for(root, &snap),
        Err(HnswError::Missing { generation: 1, .. })
    ));
}
