//! What the building's annotation costs a scan's first suggestion: where each question's
//! thing is at every view ([`placements`], for every phrase the building's questions ask),
//! which `vlloc locate --suggest` computes once per scan and keeps.
//!
//! The building is `vlloc synth`'s furnishing of the largest real Matterport3D graph
//! (`B6ByNegPMKs`, 348 included views, its real lines of sight) from `../shared/data/mp3d`,
//! or of a generated one of 12 rooms without it.
//!
//! - `annotation/placements/{scan}-{n}`: every phrase, as the first suggestion computes them.
//! - `annotation/placements-without-sight/{scan}-{n}`: the same with the scan's lines of
//!   sight removed, side by side: what reading the doorways costs.
//!
//! `cargo bench --bench annotation`.
use std::hint::black_box;
use std::path::Path;
use std::time::Duration;

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use vlloc::conversation::annotation::placements;
use vlloc::conversation::asking::phrases;
use vlloc::dataset::{Dataset, Scan};

/// The largest real graph, furnished by `vlloc synth` (a generated building without it).
fn building(dir: &Path) -> Scan {
    let real = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
        .join("../shared/data/mp3d/connectivity/B6ByNegPMKs_connectivity.json");
    let opts = vlloc_synth::SynthOptions {
        graph_from: if real.exists() {
            vec![real]
        } else {
            Vec::new()
        },
        rooms: Some(12),
        width: 64,
        queries_per_view: 1,
        ..vlloc_synth::SynthOptions::default()
    };
    let summary = vlloc_synth::generate(&opts, dir).expect("vlloc synth");
    let dataset = Dataset::open(dir).expect("the synthetic dataset");
    dataset
        .load_scan(&summary.scans[0].id)
        .expect("the synthetic scan")
}

fn bench_placements(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let scan = building(dir.path());
    let asked = phrases(&scan, None);
    let mut blind = scan.clone();
    blind.sight.clear();
    let mut group = c.benchmark_group("annotation");
    group.measurement_time(Duration::from_secs(5));
    let label = format!("{}-{}", scan.id, scan.views.len());
    for (name, building) in [("placements", &scan), ("placements-without-sight", &blind)] {
        group.bench_with_input(BenchmarkId::new(name, &label), building, |b, scan| {
            b.iter(|| {
                for (_, phrase) in &asked {
                    black_box(placements(scan, phrase));
                }
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_placements);
criterion_main!(benches);
