//! Exact search speed through the store's real code, one thread unless said otherwise.
//!
//! On 10,000 rows x 512 (a 10,000-view building set: 20 MB of f32, 10 MB of f16), each
//! written as a real vector file and memory-mapped:
//!
//! - `search/dot_rows/{f32,f16}`: `VectorFile::dot_rows` over every row with the kernel
//!   the CPU dispatches to; criterion's throughput line is bytes/s of rows read.
//! - `search/kernel/{portable,avx2,avx512}-{f32,f16}`: each kernel this CPU can run on the
//!   same mapped rows (`Kernel::dot_many`, `Kernel::dot_many_f16`).
//! - `search/softmax_10000` and `search/rank_10000`: `probabilities` (softmax of
//!   `logit_scale * cosine`) and `ranked` (the full ordering `locate --scan` uses) over
//!   10,000 scores.
//! - `search/all_scans_top10/{f32,f16}`: `search_all_scans` (top-10 and log-sum-exp over
//!   100 scans of 100 views, clustered vectors through the real index writer), on rayon's
//!   global pool (every core).
//! - `search/segments_dot_rows/{f32,f16}`: the kernel alone over the same store's per-scan
//!   segments, one after the other on one thread: what `all_scans_top10` costs beyond the dot
//!   products (run that with `RAYON_NUM_THREADS=1` to compare).
//!
//! `cargo bench --bench search`; one benchmark: `cargo bench --bench search -- kernel`.
use std::hint::black_box;
use std::time::Duration;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use half::f16;
use vlloc::search::{Pooling, probabilities, ranked, search_all_scans};
use vlloc::store::index_dir::IndexReader;
use vlloc::store::kernels::Kernel;
use vlloc::store::synthetic::{Spec, queries, write_store};
use vlloc::store::vectors::{Dtype, VectorFile, VectorWriter};

const ROWS: usize = 10_000;
const DIM: usize = 512;

/// Deterministic unit vectors (xorshift; the values do not change the speed).
fn unit_rows(n: usize, dim: usize, seed: u64) -> Vec<Vec<f32>> {
    let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    (0..n)
        .map(|_| {
            let mut v: Vec<f32> = (0..dim)
                .map(|_| {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5
                })
                .collect();
            let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            v.iter_mut().for_each(|x| *x /= norm);
            v
        })
        .collect()
}

fn write_file(dir: &std::path::Path, dtype: Dtype, rows: &[Vec<f32>]) -> VectorFile {
    let path = dir.join(format!("rows-{}.vec", dtype.name()));
    let mut w = VectorWriter::create(&path, DIM, dtype, [0; 32]).expect("create");
    for r in rows {
        w.push(r).expect("push");
    }
    w.finish().expect("finish");
    VectorFile::open(&path).expect("open")
}

fn bench_kernels(c: &mut Criterion) {
    let tmp = tempfile::tempdir().expect("tempdir");
    let rows = unit_rows(ROWS, DIM, 1);
    let query = unit_rows(1, DIM, 2).remove(0);
    let files = [
        write_file(tmp.path(), Dtype::F32, &rows),
        write_file(tmp.path(), Dtype::F16, &rows),
    ];
    let mut out = vec![0f32; ROWS];
    let mut g = c.benchmark_group("search");
    g.sample_size(30)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    for file in &files {
        let dtype = file.header().dtype;
        g.throughput(Throughput::Bytes((ROWS * DIM * dtype.size()) as u64));
        g.bench_function(BenchmarkId::new("dot_rows", dtype.name()), |b| {
            b.iter(|| file.dot_rows(0, ROWS, black_box(&query), &mut out))
        });
        for kernel in Kernel::available() {
            let id = BenchmarkId::new("kernel", format!("{}-{}", kernel.name(), dtype.name()));
            match dtype {
                Dtype::F32 => {
                    let r: &[f32] = file.f32_rows(0, ROWS).expect("f32 rows");
                    g.bench_function(id, |b| {
                        b.iter(|| kernel.dot_many(black_box(r), black_box(&query), &mut out))
                    });
                }
                Dtype::F16 => {
                    let r: &[f16] = file.f16_rows(0, ROWS).expect("f16 rows");
                    g.bench_function(id, |b| {
                        b.iter(|| kernel.dot_many_f16(black_box(r), black_box(&query), &mut out))
                    });
                }
            }
        }
    }
    // Softmax and ranking over one building-set's worth of scores.
    files[0].dot_rows(0, ROWS, &query, &mut out);
    let scores: Vec<Option<f32>> = out.iter().map(|&s| Some(s)).collect();
    g.throughput(Throughput::Elements(ROWS as u64));
    g.bench_function("softmax_10000", |b| {
        b.iter(|| probabilities(black_box(&scores), 100.0))
    });
    let probs = probabilities(&scores, 100.0);
    g.bench_function("rank_10000", |b| b.iter(|| ranked(black_box(&probs))));
    g.finish();
}

fn bench_all_scans(c: &mut Criterion) {
    let mut g = c.benchmark_group("search");
    g.sample_size(30)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    for dtype in [Dtype::F32, Dtype::F16] {
        let tmp = tempfile::tempdir().expect("tempdir");
        let spec = Spec {
            dtype,
            ..Spec::default()
        };
        write_store(tmp.path(), &spec).expect("synthetic store");
        let snap = IndexReader::open(tmp.path())
            .and_then(|r| r.snapshot(None))
            .expect("snapshot");
        let qs = queries(&snap, 16, 1.0, 9);
        let mut i = 0;
        g.throughput(Throughput::Bytes(
            (spec.scans * spec.views_per_scan * DIM * dtype.size()) as u64,
        ));
        g.bench_function(BenchmarkId::new("all_scans_top10", dtype.name()), |b| {
            b.iter(|| {
                i = (i + 1) % qs.len();
                search_all_scans(&snap, black_box(&qs[i]), 10, Pooling::Max, 100.0)
            })
        });
        let longest = snap.scans.values().map(|s| s.row_end).max().unwrap_or(0);
        let mut dots = vec![0f32; longest];
        g.bench_function(BenchmarkId::new("segments_dot_rows", dtype.name()), |b| {
            b.iter(|| {
                i = (i + 1) % qs.len();
                for slice in snap.scans.values() {
                    let end = slice.row_end;
                    slice
                        .vectors
                        .dot_rows(0, end, black_box(&qs[i]), &mut dots[..end]);
                }
                black_box(&dots);
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench_kernels, bench_all_scans);
criterion_main!(benches);
