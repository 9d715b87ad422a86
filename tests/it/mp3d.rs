//! The real Matterport3D graphs (all 90 scans) against the independent networkx reference.
use std::collections::BTreeMap;

use serde::Deserialize;
use vlloc::dataset::Dataset;
use vlloc::graph::{DistMatrix, components};

use crate::util::{mp3d_dir, run_ok};

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Reference {
    records: usize,
    included: usize,
    edges: usize,
    components: usize,
    isolated_included: usize,
    pairs: Vec<(String, String, Option<f64>)>,
}

fn reference() -> BTreeMap<String, Reference> {
    let path = mp3d_dir().join("reference/distances.json");
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn all_90_scans_match_networkx_distances_and_counts() {
    let reference = reference();
    let dataset = Dataset::open(&mp3d_dir()).unwrap();
    let ids = dataset.scan_ids().unwrap();
    assert_eq!(ids.len(), 90);
    assert_eq!(ids, reference.keys().cloned().collect::<Vec<_>>());
    let (mut pairs, mut unreachable, mut worst) = (0, 0, 0.0f64);
    for id in &ids {
        let r = &reference[id];
        let scan = dataset.load_scan(id).unwrap();
        assert_eq!(scan.records, r.records, "{id} records");
        assert_eq!(scan.views.len(), r.included, "{id} included views");
        assert_eq!(scan.edges.len(), r.edges, "{id} edges");
        let isolated = (0..scan.views.len())
            .filter(|&v| !scan.edges.iter().any(|e| e.a == v || e.b == v))
            .count();
        assert_eq!(isolated, r.isolated_included, "{id} isolated views");
        assert_eq!(
            components(scan.views.len(), &scan.edges),
            r.components,
            "{id} components"
        );
        let d = DistMatrix::shortest_paths(scan.views.len(), &scan.edges);
        for (a, b, expected) in &r.pairs {
            let (ia, ib) = (scan.view_index(a).unwrap(), scan.view_index(b).unwrap());
            match (d.get(ia, ib), expected) {
                (Some(got), Some(want)) => {
                    let err = (got as f64 - want).abs();
                    worst = worst.max(err);
                    assert!(err <= 1e-4, "{id} {a} -> {b}: {got} vs networkx {want}");
                }
                (None, None) => unreachable += 1,
                (got, want) => panic!("{id} {a} -> {b}: got {got:?}, networkx says {want:?}"),
            }
            pairs += 1;
        }
    }
    eprintln!(
        "{pairs} reference pairs match ({unreachable} unreachable), worst error {worst:.2e} m"
    );
    assert!(
        unreachable > 0,
        "the reference has unreachable pairs; they must be exercised"
    );
}

#[test]
fn formats_md_check_values() {
    let dataset = Dataset::open(&mp3d_dir()).unwrap();
    let scan = dataset.load_scan("gZ6f7yhEvPG").unwrap();
    assert_eq!((scan.views.len(), scan.edges.len()), (8, 14));
    let d = DistMatrix::shortest_paths(8, &scan.edges);
    assert_eq!(scan.views[0].id, "80929af5cf234ae38ac3a2a4e60e4342");
    let expected = [
        1.393577, 5.317573, 2.631827, 4.059544, 2.941852, 5.087530, 3.780916,
    ];
    for (v, want) in expected.iter().enumerate() {
        assert!((d.get(0, v + 1).unwrap() as f64 - want).abs() < 1e-5);
    }
    let scan = dataset.load_scan("yqstnuAEVhm").unwrap();
    let d = DistMatrix::shortest_paths(scan.views.len(), &scan.edges);
    let a = scan.view_index("74fa14159f9e4b33abfe3feff0505cbd").unwrap();
    let b = scan.view_index("05c99a0c0828453fb460132398d1f66a").unwrap();
    assert!(
        (d.get(a, b).unwrap() as f64 - 9.885186708026103).abs() < 1e-5,
        "3-D, not 2-D distance"
    );
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct InfoJson {
    scans: Vec<InfoScan>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct InfoScan {
    scan: String,
    views: usize,
    excluded: usize,
    edges: usize,
    regions: usize,
    components: usize,
}

#[test]
fn info_json_reports_real_counts() {
    let reference = reference();
    let data = mp3d_dir();
    let out = run_ok(&["info", "--data", data.to_str().unwrap(), "--json"]);
    let info: InfoJson = serde_json::from_str(&out).unwrap();
    assert_eq!(info.scans.len(), 90);
    let (mut views, mut edges, mut excluded) = (0, 0, 0);
    for s in &info.scans {
        let r = &reference[&s.scan];
        assert_eq!(
            (s.views, s.excluded, s.edges, s.components),
            (r.included, r.records - r.included, r.edges, r.components)
        );
        assert_eq!(s.regions, 0, "graphs-only dataset has no regions");
        (views, edges, excluded) = (views + s.views, edges + s.edges, excluded + s.excluded);
    }
    assert_eq!(
        (views, edges, excluded),
        (10_567, 21_468, 233),
        "formats.md totals"
    );
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DistancesJson {
    scan: String,
    views: Vec<String>,
    distances: Vec<Vec<Option<f64>>>,
}

#[test]
fn info_distances_json_includes_nulls_for_unreachable() {
    let reference = reference();
    let data = mp3d_dir();
    // B6ByNegPMKs has 3 isolated included views.
    let out = run_ok(&[
        "info",
        "--data",
        data.to_str().unwrap(),
        "--scan",
        "B6ByNegPMKs",
        "--distances",
    ]);
    let doc: DistancesJson = serde_json::from_str(&out).unwrap();
    assert_eq!(doc.scan, "B6ByNegPMKs");
    let n = doc.views.len();
    assert_eq!(n, reference["B6ByNegPMKs"].included);
    assert!(doc.distances.iter().all(|row| row.len() == n));
    let nulls = doc
        .distances
        .iter()
        .flatten()
        .filter(|d| d.is_none())
        .count();
    assert!(nulls > 0);
    for (a, b, want) in &reference["B6ByNegPMKs"].pairs {
        let ia = doc.views.iter().position(|v| v == a).unwrap();
        let ib = doc.views.iter().position(|v| v == b).unwrap();
        match (doc.distances[ia][ib], want) {
            (Some(got), Some(want)) => assert!((got - want).abs() <= 1e-4),
            (None, None) => {}
            other => panic!("{a} -> {b}: {other:?}"),
        }
    }
}

#[test]
fn ingesting_all_real_scans_is_idempotent() {
    use vlloc::store::catalog::{Catalog, Ingested};
    let dataset = Dataset::open(&mp3d_dir()).unwrap();
    let dir = crate::util::tempdir();
    let path = dir.path().join("catalog.sqlite");
    let mut catalog = Catalog::open(&path).unwrap();
    let ids = dataset.scan_ids().unwrap();
    let scans: Vec<_> = ids
        .iter()
        .map(|id| dataset.load_scan(id).unwrap())
        .collect();
    for scan in &scans {
        let d = DistMatrix::shortest_paths(scan.views.len(), &scan.edges);
        assert_eq!(catalog.ingest_scan(scan, &d).unwrap(), Ingested::Inserted);
    }
    drop(catalog);
    let mut catalog = Catalog::open(&path).unwrap();
    for scan in &scans {
        let d = DistMatrix::shortest_paths(scan.views.len(), &scan.edges);
        assert_eq!(
            catalog.ingest_scan(scan, &d).unwrap(),
            Ingested::Unchanged,
            "{}",
            scan.id
        );
        assert_eq!(catalog.load_scan(&scan.id).unwrap().as_ref(), Some(scan));
        assert_eq!(catalog.distances(&scan.id).unwrap(), Some(d));
    }
    assert_eq!(catalog.scan_ids().unwrap(), ids);
}
