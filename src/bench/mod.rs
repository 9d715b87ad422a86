//! `vlloc bench`: speed of every stage on this machine, as medians and percentiles.
//!
//! Sections (each optional): `memory` (the read-bandwidth bound exact search runs into),
//! `search` (exact search over a 10,000-view index and 1,000,000-row f32 and f16 stores, each
//! against its read bound: the fastest parallel read of the same mapped bytes on the same
//! threads, and HNSW on the 10,000-view index: build time, recall@10 against exact, query
//! time at the default `ef_search`), `text`
//! (one description's encode latency), `vision` (images/s per batch size), `index` (the
//! whole indexing pipeline on 1024x512 JPEG panoramas vs the vision encoder alone), and
//! `locate` (warm end-to-end latency split into encode / search / rerank, and the cold
//! one-shot CLI), and `serve` (kept-alive request latency of `vlloc serve` against the work
//! it reports, for several clients and answer sizes: [`keep_alive`]). Synthetic data is written under a temporary directory and removed.
//! [`probes`] serves the same measurements one at a time (`vlloc bench --serve`), for paired
//! comparisons with the Python baselines.
mod keep_alive;
pub mod probes;

use std::path::{Path, PathBuf};
use std::sync::{LazyLock, Mutex, OnceLock};
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use vlloc::dataset::{Dataset, Edge, Scan, View};
use vlloc::graph::DistMatrix;
use vlloc::index::{IndexOptions, Progress, ViewMode};
use vlloc::locate::{LocateRequest, Locator};
use vlloc::model::{EncoderOptions, ModelDir};
use vlloc::rerank::RerankMode;
use vlloc::search::Pooling;
use vlloc::search::exact::TopK;
use vlloc::store::index_dir::{IndexConfig, ModelInfo, ViewEntry, ViewVectors, Writer};
use vlloc::store::synthetic::{add, gaussian, normalize};
use vlloc::store::vectors::{Dtype, VectorFile, VectorWriter};

/// Realistic descriptions of 20-25 words, in the style of the paper's: the lines of
/// benches/descriptions.txt, which the criterion benches and the Python baseline read too.
pub static DESCRIPTIONS: LazyLock<Vec<&'static str>> = LazyLock::new(|| {
    include_str!("../../benches/descriptions.txt")
        .lines()
        .filter(|l| !l.trim().is_empty())
        .collect()
});

/// Latency statistics, milliseconds.
#[derive(Debug, Clone, Serialize)]
pub struct Latency {
    /// Number of timed runs.
    pub runs: usize,
    /// Median.
    pub p50_ms: f64,
    /// 90th percentile.
    pub p90_ms: f64,
    /// 99th percentile.
    pub p99_ms: f64,
}

impl Latency {
    /// From run times in milliseconds.
    pub fn of(mut ms: Vec<f64>) -> Latency {
        ms.sort_by(f64::total_cmp);
        let at = |q: f64| ms[((ms.len() as f64 - 1.0) * q).round() as usize];
        Latency {
            runs: ms.len(),
            p50_ms: at(0.5),
            p90_ms: at(0.9),
            p99_ms: at(0.99),
        }
    }
}

/// One line of results.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// Section.
    pub section: &'static str,
    /// What was measured.
    pub name: String,
    /// The figure.
    pub value: f64,
    /// Its unit.
    pub unit: &'static str,
    /// Extra detail.
    pub detail: String,
}

/// What to run.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Model directory (needed by text, vision, index, locate).
    pub model: Option<PathBuf>,
    /// Sections to run.
    pub sections: Vec<String>,
    /// ONNX Runtime threads (and search threads).
    pub threads: usize,
    /// Smaller sizes for a quick look.
    pub quick: bool,
    /// The `vlloc` binary for the cold-start measurement.
    pub exe: PathBuf,
    /// A dataset whose buildings (views, positions, graphs) the search and locate stores take
    /// their layout from; `None`: [`generated_layout`].
    pub layout: Option<PathBuf>,
}

/// All section names, in run order.
pub const SECTIONS: [&str; 7] = [
    "memory", "search", "text", "vision", "index", "locate", "serve",
];

/// Runs the benchmarks, calling `report` after each row.
pub fn run(opts: &BenchOptions, report: &mut dyn FnMut(&Row)) -> anyhow::Result<Vec<Row>> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.threads.max(1))
        .build()?;
    let tmp = tempfile::tempdir()?;
    let mut rows = Vec::new();
    let mut emit = |r: Row| {
        report(&r);
        rows.push(r);
    };
    let want = |s: &str| opts.sections.iter().any(|x| x == s);
    let model = match &opts.model {
        Some(dir) => Some(ModelDir::open(dir)?),
        None => None,
    };
    let need_model = |s: &str| -> anyhow::Result<&ModelDir> {
        model
            .as_ref()
            .ok_or_else(|| anyhow::anyhow!("section {s} needs --model DIR"))
    };
    let dim = model.as_ref().map_or(512, |m| m.dim());
    if want("memory") {
        let gb = pool.install(|| memory_bandwidth(if opts.quick { 256 } else { 1024 }));
        emit(Row {
            section: "memory",
            name: "read bandwidth (sum of f32)".into(),
            value: gb,
            unit: "GB/s",
            detail: format!("{} threads", opts.threads),
        });
    }
    if want("search") {
        for r in pool.install(|| search_bench(tmp.path(), dim, opts))? {
            emit(r);
        }
    }
    if want("text") {
        let m = need_model("text")?;
        let enc = m.text_encoder(&EncoderOptions {
            intra_threads: opts.threads,
            ..EncoderOptions::default()
        })?;
        for d in DESCRIPTIONS.iter().take(3) {
            enc.encode(d)?;
        }
        let l = Latency::of(text_times(&enc, if opts.quick { 16 } else { 64 })?);
        emit(Row {
            section: "text",
            name: "encode one 20-25 word description (p50)".into(),
            value: l.p50_ms,
            unit: "ms",
            detail: format!(
                "p90 {:.2} ms, p99 {:.2} ms, {} runs",
                l.p90_ms, l.p99_ms, l.runs
            ),
        });
    }
    if want("vision") {
        let m = need_model("vision")?;
        for batch in [1usize, 8, 32] {
            let rate = vision_rate(m, batch, opts.threads, if opts.quick { 2 } else { 4 })?;
            emit(Row {
                section: "vision",
                name: format!("vision encoder, batch {batch}"),
                value: rate,
                unit: "images/s",
                detail: "preprocessed tensors".into(),
            });
        }
    }
    if want("index") {
        let m = need_model("index")?;
        let views = if opts.quick { 24 } else { 64 };
        let batch = 8;
        let (pipeline, encoder) = index_bench(tmp.path(), m, views, batch, opts.threads)?;
        emit(Row {
            section: "index",
            name: "vision encoder alone, batch 8".into(),
            value: encoder,
            unit: "images/s",
            detail: "preprocessed tensors".into(),
        });
        emit(Row {
            section: "index",
            name: "vlloc index pipeline, pano mode".into(),
            value: pipeline,
            unit: "images/s",
            detail: format!(
                "{views} 1024x512 JPEGs, batch {batch}: {:.1}% of the encoder alone",
                100.0 * pipeline / encoder
            ),
        });
    }
    if want("locate") {
        let m = need_model("locate")?;
        for r in locate_bench(tmp.path(), m, opts)? {
            emit(r);
        }
    }
    if want("serve") {
        let m = need_model("serve")?;
        let (dir, largest) = bench_index(tmp.path(), m, opts)?;
        for r in keep_alive::serve_bench(&dir, m, &largest, opts)? {
            emit(r);
        }
    }
    Ok(rows)
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Read bandwidth in GB/s: summing a buffer of `mib` MiB in parallel chunks, median of 5.
pub fn memory_bandwidth(mib: usize) -> f64 {
    let n = mib * 1024 * 1024 / 4;
    let data: Vec<f32> = (0..n).map(|i| (i % 7) as f32).collect();
    let mut rates = Vec::new();
    for _ in 0..5 {
        let t = Instant::now();
        let s: f32 = data.par_chunks(1 << 16).map(sum_f32).sum();
        std::hint::black_box(s);
        rates.push((n * 4) as f64 / t.elapsed().as_secs_f64() / 1e9);
    }
    median(rates)
}

/// Sum in 16 lanes, AVX2 where available: a pure streaming read.
fn sum_f32(c: &[f32]) -> f32 {
    #[inline(always)]
    fn lanes(c: &[f32]) -> f32 {
        let mut a = [0f32; 16];
        for x in c.chunks_exact(16) {
            for k in 0..16 {
                a[k] += x[k];
            }
        }
        a.iter().sum()
    }
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2")]
        unsafe fn avx2(c: &[f32]) -> f32 {
            lanes(c)
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2.
            return unsafe { avx2(c) };
        }
    }
    lanes(c)
}

/// Milliseconds of each of `n` encodes, the DESCRIPTIONS in turn.
fn text_times(enc: &vlloc::model::TextEncoder, n: usize) -> anyhow::Result<Vec<f64>> {
    let mut times = Vec::with_capacity(n);
    for i in 0..n {
        let t = Instant::now();
        enc.encode(DESCRIPTIONS[i % DESCRIPTIONS.len()])?;
        times.push(ms(t));
    }
    Ok(times)
}

/// The 32 query vectors of the search benchmarks (seed 1).
fn bench_queries(dim: usize) -> Vec<Vec<f32>> {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    (0..32).map(|_| random_unit(&mut rng, dim)).collect()
}

/// Milliseconds of each of `n` exact all-scans top-10 searches, `queries` in turn.
fn all_scans_times(
    snap: &vlloc::store::index_dir::Snapshot,
    queries: &[Vec<f32>],
    n: usize,
) -> Vec<f64> {
    queries
        .iter()
        .cycle()
        .take(n)
        .map(|q| {
            let t = Instant::now();
            std::hint::black_box(vlloc::search::search_all_scans(
                snap,
                q,
                10,
                Pooling::Max,
                100.0,
            ));
            ms(t)
        })
        .collect()
}

/// Milliseconds of each top-10 scan over every row of `file`, one per query.
fn top_k_times(file: &VectorFile, queries: &[Vec<f32>]) -> Vec<f64> {
    queries
        .iter()
        .map(|q| {
            let t = Instant::now();
            std::hint::black_box(top_k_rows(file, q, 10));
            ms(t)
        })
        .collect()
}

/// A new vector file at `path` of `rows` random unit vectors (seed 2), opened for search.
fn write_random_store(
    path: &Path,
    rows: usize,
    dim: usize,
    dtype: Dtype,
) -> anyhow::Result<VectorFile> {
    let mut w = VectorWriter::create(path, dim, dtype, [0; 32])?;
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for _ in 0..rows {
        w.push(&random_unit(&mut rng, dim))?;
    }
    w.finish()?;
    Ok(VectorFile::open(path)?)
}

fn random_unit(rng: &mut ChaCha8Rng, dim: usize) -> Vec<f32> {
    let mut v: Vec<f32> = (0..dim).map(|_| rng.random::<f32>() - 0.5).collect();
    normalize(&mut v);
    v
}

/// Rows per parallel task of [`top_k_rows`] (and of the read-bound measurement).
const SCAN_CHUNK_ROWS: usize = 16 * 1024;
/// Rows scored into one buffer before the top-k update (16 KiB of f32 results).
const SCAN_BLOCK_ROWS: usize = 4096;

/// Exact top-k over every row of a vector file (best first, ties by row), parallel over
/// chunks of rows on the current rayon pool: each task scores blocks of rows into a small
/// buffer with the store's kernel and keeps its k best ([`TopK`]).
pub fn top_k_rows(file: &VectorFile, query: &[f32], k: usize) -> Vec<(usize, f32)> {
    let rows = file.rows();
    if k == 0 || rows == 0 {
        return Vec::new();
    }
    let partial: Vec<Vec<(f32, usize)>> = (0..rows.div_ceil(SCAN_CHUNK_ROWS))
        .into_par_iter()
        .map(|c| {
            let (start, end) = (c * SCAN_CHUNK_ROWS, ((c + 1) * SCAN_CHUNK_ROWS).min(rows));
            let mut dots = vec![0f32; SCAN_BLOCK_ROWS.min(end - start)];
            let mut best = TopK::new(k);
            let mut at = start;
            while at < end {
                let to = (at + SCAN_BLOCK_ROWS).min(end);
                let dots = &mut dots[..to - at];
                file.dot_rows(at, to, query, dots);
                best.offer_all(dots, at);
                at = to;
            }
            best.into_vec()
        })
        .collect();
    let mut all: Vec<(usize, f32)> = partial
        .into_iter()
        .flatten()
        .map(|(score, row)| (row, score))
        .collect();
    all.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    all.truncate(k);
    all
}

/// Read bandwidth in GB/s of streaming `parts` once on the current rayon pool, each part
/// split into tasks of at most `chunk` bytes (as the scan splits its rows): a wrapping sum
/// of the bytes as u64 words, so any content (f16 bit patterns included) reads at the same
/// speed. The fastest of `passes` (a bound is the best the machine does), after one untimed
/// pass (which also maps the pages).
pub fn read_bandwidth(parts: &[&[u8]], chunk: usize, passes: usize) -> f64 {
    let total: usize = parts.iter().map(|p| p.len()).sum();
    let tasks: Vec<&[u8]> = parts.iter().flat_map(|p| p.chunks(chunk.max(64))).collect();
    let mut rates = Vec::new();
    for pass in 0..=passes.max(1) {
        let t = Instant::now();
        let s = tasks
            .par_iter()
            .map(|c| sum_words(c))
            .reduce(|| 0, u64::wrapping_add);
        std::hint::black_box(s);
        if pass > 0 {
            rates.push(total as f64 / t.elapsed().as_secs_f64() / 1e9);
        }
    }
    rates.into_iter().fold(0.0, f64::max)
}

/// A wrapping sum of `bytes` as native-endian u64 words (the unaligned edges added byte by
/// byte), 64 bytes (one cache line) per step in 8 lanes, AVX-512 or AVX2 where available,
/// with a software prefetch 10 KiB ahead as the search kernels do (the hardware prefetcher
/// stops at 4 KiB page boundaries): the fastest plain streaming read of those bytes.
fn sum_words(bytes: &[u8]) -> u64 {
    #[inline(always)]
    fn lanes(bytes: &[u8]) -> u64 {
        let (head, words, tail) = bytemuck::pod_align_to::<u8, u64>(bytes);
        let mut a = [0u64; 8];
        let chunks = words.chunks_exact(8);
        let rest: u64 = chunks.remainder().iter().fold(0, |s, w| s.wrapping_add(*w));
        for x in chunks {
            #[cfg(target_arch = "x86_64")]
            {
                let ahead = x.as_ptr().cast::<i8>().wrapping_add(10 * 1024);
                // SAFETY: a prefetch is a hint; it never faults, whatever the address.
                unsafe {
                    std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(ahead)
                };
            }
            for k in 0..8 {
                a[k] = a[k].wrapping_add(x[k]);
            }
        }
        let edges = head
            .iter()
            .chain(tail)
            .fold(0u64, |s, b| s.wrapping_add(*b as u64));
        a.iter()
            .fold(rest.wrapping_add(edges), |s, w| s.wrapping_add(*w))
    }
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        fn avx512(bytes: &[u8]) -> u64 {
            lanes(bytes)
        }
        #[target_feature(enable = "avx2")]
        fn avx2(bytes: &[u8]) -> u64 {
            lanes(bytes)
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F.
            return unsafe { avx512(bytes) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2.
            return unsafe { avx2(bytes) };
        }
    }
    lanes(bytes)
}

/// The buildings of the search and locate stores without `--data`: a scan of 349 views (the
/// largest Matterport3D scan's size) and one of the rest, views on a 2 m grid joined to their
/// grid neighbours. tools/bench_python.py builds the same layout.
pub fn generated_layout(max_views: usize) -> Vec<Scan> {
    let sizes = [
        ("scan", 349.min(max_views)),
        ("rest", max_views.saturating_sub(349)),
    ];
    sizes
        .into_iter()
        .filter(|(_, n)| *n > 0)
        .map(|(id, n)| {
            const COLUMNS: usize = 20;
            let views: Vec<View> = (0..n)
                .map(|i| View {
                    id: format!("{id}_{i:05}"),
                    record: i,
                    position: [2.0 * (i % COLUMNS) as f64, 2.0 * (i / COLUMNS) as f64, 1.5],
                    height: None,
                    region: None,
                })
                .collect();
            let mut edges = Vec::new();
            for i in 0..n {
                for j in [i + 1, i + COLUMNS] {
                    if j < n && (j == i + COLUMNS || j % COLUMNS != 0) {
                        edges.push(Edge {
                            a: i,
                            b: j,
                            length: 2.0,
                        });
                    }
                }
            }
            Scan {
                id: id.to_string(),
                records: n,
                views,
                edges,
                levels: vec![],
                regions: vec![],
                objects: Vec::new(),
                sight: Vec::new(),
                region_source: None,
            }
        })
        .collect()
}

/// The scans of `layout` (a dataset directory; `None`: [`generated_layout`]) up to the first
/// that reaches `max_views` views.
fn layout_scans(layout: Option<&Path>, max_views: usize) -> anyhow::Result<Vec<Scan>> {
    let Some(data) = layout else {
        return Ok(generated_layout(max_views));
    };
    let dataset = Dataset::open(data)?;
    let mut scans = Vec::new();
    let mut total = 0;
    for id in dataset.scan_ids()? {
        if total >= max_views {
            break;
        }
        let scan = dataset.load_scan(&id)?;
        total += scan.views.len();
        scans.push(scan);
    }
    Ok(scans)
}

/// A 10,000-view index over the buildings of `layout` (the first scans of a dataset, e.g. the
/// 90 real Matterport3D graphs, or [`generated_layout`]); returns its directory. The vectors
/// are clustered as CLIP embeddings of a building are (as [`vlloc::store::synthetic`] makes
/// them): a direction shared by everything, one
/// per scan, one per "room" (a 5 m x 5 m x 3 m cell of view positions) and per-view noise,
/// so that the HNSW rows measure a graph on structured data; exact search does not depend
/// on the values.
fn build_index_of_random_vectors(
    root: &Path,
    dim: usize,
    model: ModelInfo,
    max_views: usize,
    model_dir: Option<&Path>,
    layout: Option<&Path>,
) -> anyhow::Result<PathBuf> {
    let scans = layout_scans(layout, max_views)?;
    // One directory per store: the search and locate sections each build one (under their
    // own model) in the same temporary root.
    let label: String = model
        .name
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect();
    let dir = root.join(format!("index-{label}-{max_views}"));
    let mut writer = Writer::begin(
        &dir,
        IndexConfig {
            model,
            view_mode: "pano".into(),
            vectors_per_view: 1,
            dtype: Dtype::F32,
        },
    )?;
    if let Some(location) = model_dir.and_then(|d| vlloc::model::ModelLocation::of(d).ok()) {
        // As `vlloc index` does: `locate` then trusts the model by its file metadata.
        writer.set_model_location(location);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let common = gaussian(&mut rng, dim, 0.6);
    for scan in &scans {
        let id = &scan.id;
        let d = DistMatrix::shortest_paths(scan.views.len(), &scan.edges);
        let scan_dir = add(&gaussian(&mut rng, dim, 0.8), &common);
        let mut rooms: std::collections::HashMap<[i64; 3], Vec<f32>> = Default::default();
        let entries = scan
            .views
            .iter()
            .enumerate()
            .map(|(i, view)| {
                let p = view.position;
                let cell = [
                    (p[0] / 5.0).floor() as i64,
                    (p[1] / 5.0).floor() as i64,
                    (p[2] / 3.0).floor() as i64,
                ];
                let room = rooms
                    .entry(cell)
                    .or_insert_with(|| add(&gaussian(&mut rng, dim, 0.8), &scan_dir));
                let mut v = add(&gaussian(&mut rng, dim, 0.6), room);
                normalize(&mut v);
                ViewEntry {
                    content_hash: Some(format!("{id}-{i}")),
                    vectors: ViewVectors::Encoded(v),
                }
            })
            .collect();
        writer.write_scan(scan, d, entries)?;
    }
    writer.commit(&serde_json::json!({ "bench": true }))?;
    Ok(dir)
}

fn fake_model(dim: usize) -> ModelInfo {
    ModelInfo {
        name: "bench-random-vectors".into(),
        fingerprint: "0".repeat(64),
        dim,
        logit_scale: 100.0,
    }
}

/// `detail` text and fraction of an achieved read rate against the measured bound.
fn against_bound(bytes: usize, ms_per_query: f64, bound_gbs: f64) -> (f64, String) {
    let achieved = bytes as f64 / ms_per_query / 1e6;
    let bound_ms = bytes as f64 / bound_gbs / 1e6;
    let fraction = achieved / bound_gbs;
    (
        fraction,
        format!(
            "{ms_per_query:.3} ms/query, {achieved:.1} GB/s; read bound {bound_ms:.3} ms ({:.1} MB at {bound_gbs:.1} GB/s): {:.0}% of it",
            bytes as f64 / 1e6,
            100.0 * fraction
        ),
    )
}

fn search_bench(tmp: &Path, dim: usize, opts: &BenchOptions) -> anyhow::Result<Vec<Row>> {
    let quick = opts.quick;
    let mut out = Vec::new();
    let threads = rayon::current_num_threads();
    let kernel = vlloc::store::kernels::Kernel::best().name();
    // 10,000 views across the real scans, through the index and snapshot like `locate`.
    let dir = build_index_of_random_vectors(
        tmp,
        dim,
        fake_model(dim),
        10_000,
        None,
        opts.layout.as_deref(),
    )?;
    let snap = vlloc::store::index_dir::IndexReader::open(&dir)?.snapshot(None)?;
    let views = snap.views();
    let parts: Vec<&[u8]> = snap
        .scans
        .values()
        .map(|s| s.vectors.encoded_rows(0, s.row_end))
        .collect();
    let store_bytes: usize = parts.iter().map(|p| p.len()).sum();
    let small_bound = read_bandwidth(&parts, usize::MAX, if quick { 20 } else { 50 });
    out.push(Row {
        section: "search",
        name: format!("read bound, all scans ({views} views)"),
        value: small_bound,
        unit: "GB/s",
        detail: format!(
            "every scan's segment body read once in parallel ({:.1} MB, {threads} threads)",
            store_bytes as f64 / 1e6
        ),
    });
    let queries = bench_queries(dim);
    all_scans_times(&snap, &queries, 8); // warm-up
    let exact_ms = median(all_scans_times(
        &snap,
        &queries,
        if quick { 64 } else { 256 },
    ));
    let (fraction, detail) = against_bound(store_bytes, exact_ms, small_bound);
    out.push(Row {
        section: "search",
        name: format!("exact top-10, all scans ({views} views)"),
        value: 1e3 / exact_ms,
        unit: "queries/s",
        detail: format!("{detail}; {kernel} kernel, {threads} threads"),
    });
    out.push(Row {
        section: "search",
        name: format!("exact top-10, all scans ({views} views): share of read bound"),
        value: fraction,
        unit: "fraction",
        detail: "achieved GB/s over the read bound's".into(),
    });
    out.extend(hnsw_bench(&snap, views, exact_ms, quick)?);
    // 1,000,000 rows in one vector file, f32 then f16: the raw kernel over a mapped file.
    let rows = if quick { 200_000 } else { 1_000_000 };
    for dtype in [Dtype::F32, Dtype::F16] {
        let path = tmp.join(format!("big-{}.vec", dtype.name()));
        let file = write_random_store(&path, rows, dim, dtype)?;
        let body = file.encoded_rows(0, rows);
        let bound = read_bandwidth(
            &[body],
            SCAN_CHUNK_ROWS * dim * dtype.size(),
            if quick { 3 } else { 7 },
        );
        out.push(Row {
            section: "search",
            name: format!("read bound, {rows} rows x {dim} {}", dtype.name()),
            value: bound,
            unit: "GB/s",
            detail: format!(
                "the mapped file's rows read once in parallel ({:.0} MB, {threads} threads)",
                body.len() as f64 / 1e6
            ),
        });
        let top = top_k_rows(&file, &queries[0], 10);
        check_top_k(&file, &queries[0], &top)?;
        let t = median(top_k_times(&file, &queries[..if quick { 5 } else { 15 }]));
        let (fraction, detail) = against_bound(body.len(), t, bound);
        out.push(Row {
            section: "search",
            name: format!("exact top-10, {rows} rows x {dim} {}", dtype.name()),
            value: body.len() as f64 / t / 1e6,
            unit: "GB/s",
            detail: format!(
                "{detail}; {:.2} queries/s, {kernel} kernel, {threads} threads",
                1e3 / t
            ),
        });
        out.push(Row {
            section: "search",
            name: format!(
                "exact top-10, {rows} rows x {dim} {}: share of read bound",
                dtype.name()
            ),
            value: fraction,
            unit: "fraction",
            detail: "achieved GB/s over the read bound's".into(),
        });
        drop(file);
        std::fs::remove_file(&path)?;
    }
    Ok(out)
}

/// Checks the scan's top-k against a plain loop over a sample of rows and its own order
/// (the benchmark must measure a correct search).
fn check_top_k(file: &VectorFile, query: &[f32], top: &[(usize, f32)]) -> anyhow::Result<()> {
    anyhow::ensure!(
        top.len() == 10.min(file.rows()),
        "top-k returned {} rows",
        top.len()
    );
    anyhow::ensure!(
        top.windows(2).all(|w| w[0].1 >= w[1].1),
        "top-k is not sorted"
    );
    let floor = top.last().map_or(f32::NEG_INFINITY, |t| t.1);
    for i in (0..file.rows()).step_by(997).chain(top.iter().map(|t| t.0)) {
        let plain: f32 = file.row(i).iter().zip(query).map(|(a, b)| a * b).sum();
        if let Some(t) = top.iter().find(|t| t.0 == i) {
            anyhow::ensure!(
                (t.1 - plain).abs() < 1e-4,
                "row {i}: kernel {} vs plain {plain}",
                t.1
            );
        } else {
            anyhow::ensure!(
                plain <= floor + 1e-4,
                "row {i} ({plain}) beats the top-k's last ({floor})"
            );
        }
    }
    Ok(())
}

/// HNSW over the same 10,000-view store, with the crate's default parameters: build time,
/// recall@10 of `--approx` against exact search, and its query time.
fn hnsw_bench(
    snap: &vlloc::store::index_dir::Snapshot,
    views: usize,
    exact_ms: f64,
    quick: bool,
) -> anyhow::Result<Vec<Row>> {
    use vlloc::search::hnsw::{self, HnswIndex, HnswParams};
    let params = HnswParams::default();
    let threads = rayon::current_num_threads();
    let t = Instant::now();
    let graph = HnswIndex::build(snap, &params)?;
    let build_s = t.elapsed().as_secs_f64();
    let mut out = vec![Row {
        section: "search",
        name: format!(
            "HNSW build, all scans ({views} views), M {} ef_construction {}",
            params.max_nb_connection, params.ef_construction
        ),
        value: build_s,
        unit: "s",
        detail: format!("{} rows, {threads} threads", graph.rows()),
    }];
    // Queries like descriptions of stored views: a stored row plus as much noise again.
    let queries = vlloc::store::synthetic::queries(snap, if quick { 100 } else { 400 }, 1.0, 5);
    let (mut recall, mut times) = (0.0, Vec::new());
    for q in &queries {
        let (exact, _) = vlloc::search::search_all_scans(snap, q, 10, Pooling::Max, 100.0);
        let t = Instant::now();
        let (approx, _) = hnsw::search_all_scans_approx(snap, &graph, q, 10, Pooling::Max, 100.0)?;
        times.push(ms(t));
        let found = approx
            .iter()
            .filter(|a| exact.iter().any(|e| e.scan == a.scan && e.view == a.view))
            .count();
        recall += found as f64 / exact.len().max(1) as f64;
    }
    let recall = recall / queries.len().max(1) as f64;
    out.push(Row {
        section: "search",
        name: format!("HNSW recall@10 vs exact, ef_search {}", params.ef_search),
        value: recall,
        unit: "fraction",
        detail: format!(
            "{} queries (a stored view plus noise of its size), views found of exact top-10",
            queries.len()
        ),
    });
    let t = median(times);
    out.push(Row {
        section: "search",
        name: format!(
            "HNSW top-10, all scans ({views} views), ef_search {}",
            params.ef_search
        ),
        value: 1e3 / t,
        unit: "queries/s",
        detail: format!(
            "{t:.3} ms/query (exact rescoring of the candidates included): {:.1}x exact's {exact_ms:.3} ms",
            exact_ms / t
        ),
    });
    Ok(out)
}

fn vision_rate(
    model: &ModelDir,
    batch: usize,
    threads: usize,
    repeats: usize,
) -> anyhow::Result<f64> {
    let enc = model.vision_encoder(&EncoderOptions {
        intra_threads: threads,
        max_batch: batch,
        ..EncoderOptions::default()
    })?;
    let pixels = random_pixels(&enc, batch);
    enc.encode_pixels(&pixels, batch)?;
    vision_rate_of(&enc, &pixels, batch, repeats)
}

/// `batch` preprocessed images of random pixels in [-1, 1] (the encoder's cost does not
/// depend on them).
fn random_pixels(enc: &vlloc::model::VisionEncoder, batch: usize) -> Vec<f32> {
    let per = enc.preprocessor().output_len();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    (0..batch * per)
        .map(|_| rng.random::<f32>() * 2.0 - 1.0)
        .collect()
}

/// Images/s of a warm encoder: the median over `repeats` timed batches.
fn vision_rate_of(
    enc: &vlloc::model::VisionEncoder,
    pixels: &[f32],
    batch: usize,
    repeats: usize,
) -> anyhow::Result<f64> {
    let mut rates = Vec::new();
    for _ in 0..repeats {
        let t = Instant::now();
        enc.encode_pixels(pixels, batch)?;
        rates.push(batch as f64 / t.elapsed().as_secs_f64());
    }
    Ok(median(rates))
}

/// When the indexer started encoding, and when each batch came out of the model.
#[derive(Default)]
struct Stamps {
    started: OnceLock<Instant>,
    batches: Mutex<Vec<(Instant, usize)>>,
}

impl Progress for Stamps {
    fn encoding(&self, _views: usize) {
        self.started.get_or_init(Instant::now);
    }
    fn advance(&self, n: usize, encoded: bool) {
        if encoded {
            self.batches
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .push((Instant::now(), n));
        }
    }
}

/// Images/s of the indexing pipeline (from the start of encoding, with the model loaded, to
/// the last batch: every image's reading, decoding and preprocessing is inside) and of the
/// encoder alone at the same batch size.
fn index_bench(
    tmp: &Path,
    model: &ModelDir,
    views: usize,
    batch: usize,
    threads: usize,
) -> anyhow::Result<(f64, f64)> {
    let data = index_data(tmp, views)?;
    let pipeline = index_pipeline_rate(tmp, model, &data, batch, threads)?;
    let encoder = vision_rate(model, batch, threads, 4)?;
    Ok((pipeline, encoder))
}

/// One building of about `views` 1024x512 JPEG panoramas (`vlloc synth`, seed 11; the
/// Python baseline indexes the same files).
fn index_data(tmp: &Path, views: usize) -> anyhow::Result<PathBuf> {
    let data = tmp.join("index-data");
    let synth = vlloc_synth::SynthOptions {
        scans: 1,
        seed: 11,
        width: 1024,
        rooms: Some((views / 4).max(4)),
        force: true,
        ..Default::default()
    };
    vlloc_synth::generate(&synth, &data)?;
    Ok(data)
}

/// Images/s of one `vlloc index` run over `data` into a fresh index, from the start of encoding
/// to the last batch. Model loading is left out; the hashing pass before it (every file read
/// and hashed once, to find what is already stored) too, a few ms for this data.
fn index_pipeline_rate(
    tmp: &Path,
    model: &ModelDir,
    data: &Path,
    batch: usize,
    threads: usize,
) -> anyhow::Result<f64> {
    let dataset = Dataset::open(data)?;
    let scans = dataset.scan_ids()?;
    let index = tmp.join("index-bench");
    if index.exists() {
        // A second run into the same index would resume: nothing left to encode.
        std::fs::remove_dir_all(&index)?;
    }
    let stamps = Stamps::default();
    let options = IndexOptions {
        data: data.to_path_buf(),
        scans,
        index,
        model: model.path().to_path_buf(),
        batch,
        view_mode: ViewMode::Pano,
        dtype: Dtype::F32,
        strict: false,
        threads,
        workers: threads,
        device: vlloc::model::Device::Cpu,
    };
    vlloc::index::run(&options, &stamps)?;
    let started = stamps.started.into_inner();
    let batches = stamps
        .batches
        .into_inner()
        .unwrap_or_else(|p| p.into_inner());
    let (Some(started), Some(&(last, _))) = (started, batches.last()) else {
        anyhow::bail!("the index run encoded nothing: no batch to time");
    };
    let images: usize = batches.iter().map(|b| b.1).sum();
    Ok(images as f64 / (last - started).as_secs_f64())
}

/// A 10,000-view index of random vectors under `model`, and the id of its largest scan.
fn bench_index(
    tmp: &Path,
    model: &ModelDir,
    opts: &BenchOptions,
) -> anyhow::Result<(PathBuf, String)> {
    let info = ModelInfo {
        name: model.name(),
        fingerprint: model.fingerprint()?.to_string(),
        dim: model.dim(),
        logit_scale: model.logit_scale(),
    };
    let dir = build_index_of_random_vectors(
        tmp,
        model.dim(),
        info,
        10_000,
        Some(model.path()),
        opts.layout.as_deref(),
    )?;
    let snapshot = vlloc::store::index_dir::IndexReader::open(&dir)?.snapshot(None)?;
    let (largest, _) = snapshot
        .scans
        .iter()
        .map(|(id, s)| (id.clone(), s.scan.views.len()))
        .max_by_key(|x| x.1)
        .unwrap_or_default();
    Ok((dir, largest))
}

/// A warm locator over [`bench_index`], and the id of its largest scan.
fn bench_locator(
    tmp: &Path,
    model: &ModelDir,
    opts: &BenchOptions,
) -> anyhow::Result<(PathBuf, Locator, String)> {
    let (dir, largest) = bench_index(tmp, model, opts)?;
    let locator = Locator::open(&dir, None, Some(model.path()), opts.threads)?;
    Ok((dir, locator, largest))
}

/// The bench's `i`-th locate request: DESCRIPTIONS in turn, top 5.
fn locate_request(i: usize, scan: Option<String>, rerank: RerankMode) -> LocateRequest {
    LocateRequest {
        scan,
        rerank,
        ..LocateRequest::new(DESCRIPTIONS[i % DESCRIPTIONS.len()])
    }
}

/// Warm locates of the requests `request(0..runs)`, the first two untimed: each timed one's
/// total and its stage timings.
fn warm_locates(
    locator: &Locator,
    runs: usize,
    request: impl Fn(usize) -> LocateRequest,
) -> anyhow::Result<Vec<(f64, vlloc::locate::Timings)>> {
    let mut out = Vec::with_capacity(runs);
    for i in 0..runs {
        let req = request(i);
        let t = Instant::now();
        let r = locator.locate(&req)?;
        if i >= 2 {
            out.push((ms(t), r.timings));
        }
    }
    Ok(out)
}

/// Medians of warm locates of `turns` turns on `scan`: the total, the text encodes, and the
/// rest (scoring, fusion, rerank).
struct TurnsTimes {
    total_ms: f64,
    encode_ms: f64,
    rest_ms: f64,
}

fn turns_times(
    locator: &Locator,
    scan: &str,
    turns: usize,
    opts: &BenchOptions,
) -> anyhow::Result<TurnsTimes> {
    let runs = warm_locates(locator, if opts.quick { 12 } else { 40 }, |i| {
        LocateRequest {
            turns: (0..turns)
                .map(|k| DESCRIPTIONS[(i + k) % DESCRIPTIONS.len()].to_string())
                .collect(),
            scan: Some(scan.to_string()),
            ..LocateRequest::new("")
        }
    })?;
    Ok(TurnsTimes {
        total_ms: median(runs.iter().map(|r| r.0).collect()),
        encode_ms: median(runs.iter().map(|r| r.1.encode_ms).collect()),
        rest_ms: median(runs.iter().map(|r| r.1.search_ms + r.1.rerank_ms).collect()),
    })
}

fn locate_bench(tmp: &Path, model: &ModelDir, opts: &BenchOptions) -> anyhow::Result<Vec<Row>> {
    let (dir, locator, largest) = bench_locator(tmp, model, opts)?;
    let views = locator.snapshot.views();
    let mut out = Vec::new();
    for (label, scan, rerank) in [
        (
            format!("locate --scan {largest} --rerank expected-distance"),
            Some(largest.clone()),
            RerankMode::ExpectedDistance,
        ),
        (
            format!("locate across all scans ({views} views)"),
            None,
            RerankMode::None,
        ),
    ] {
        let runs = warm_locates(&locator, if opts.quick { 12 } else { 40 }, |i| {
            locate_request(i, scan.clone(), rerank)
        })?;
        let l = Latency::of(runs.iter().map(|r| r.0).collect());
        let stage =
            |f: fn(&vlloc::locate::Timings) -> f64| median(runs.iter().map(|r| f(&r.1)).collect());
        let (e, s, r) = (
            stage(|t| t.encode_ms),
            stage(|t| t.search_ms),
            stage(|t| t.rerank_ms),
        );
        out.push(Row {
            section: "locate",
            name: format!("warm {label} (p50)"),
            value: l.p50_ms,
            unit: "ms",
            detail: format!("p99 {:.2} ms; encode {e:.2} + search {s:.3} + rerank {r:.3} ms: search+rerank {:.2}% of the total", l.p99_ms, 100.0 * (s + r) / l.p50_ms),
        });
    }
    // A conversation: what each further turn costs beyond its own text encode.
    let (one, three) = (
        turns_times(&locator, &largest, 1, opts)?,
        turns_times(&locator, &largest, 3, opts)?,
    );
    let per_turn = (three.rest_ms - one.rest_ms) / 2.0;
    out.push(Row {
        section: "locate",
        name: format!("warm locate --scan {largest}, 3 turns (p50)"),
        value: three.total_ms,
        unit: "ms",
        detail: format!(
            "encode {:.2} ms for 3 turns + fusion, search and rerank {:.3} ms (1 turn: {:.3} ms): {per_turn:.3} ms per further turn beyond its encode",
            three.encode_ms, three.rest_ms, one.rest_ms
        ),
    });
    // Suggestions on a building of about 350 views (a large house) and on the largest scan.
    let house = locator
        .snapshot
        .scans
        .iter()
        .min_by_key(|(_, s)| s.scan.views.len().abs_diff(350))
        .map(|(id, _)| id.clone())
        .unwrap_or_else(|| largest.clone());
    let mut asked = vec![house.as_str(), largest.as_str()];
    asked.dedup();
    out.extend(suggest_bench(&locator, &dir, &asked, opts)?);
    // Cold: the one-shot CLI, process start to answer.
    let mut times = Vec::new();
    for i in 0..if opts.quick { 3 } else { 7 } {
        let t = Instant::now();
        let status = std::process::Command::new(&opts.exe)
            .args(["locate", "--index"])
            .arg(&dir)
            .args(["--scan", &largest, "--model"])
            .arg(model.path())
            .arg(DESCRIPTIONS[i % DESCRIPTIONS.len()])
            .stdout(std::process::Stdio::null())
            .status()?;
        anyhow::ensure!(status.success(), "vlloc locate failed");
        times.push(ms(t));
    }
    let cold = Latency::of(times);
    out.push(Row {
        section: "locate",
        name: "cold one-shot `vlloc locate --scan` (p50)".into(),
        value: cold.p50_ms,
        unit: "ms",
        detail: format!(
            "process start to answer, {} runs, p90 {:.0} ms",
            cold.runs, cold.p90_ms
        ),
    });
    out.push(first_map_verification(&locator, &largest, &cold, opts)?);
    Ok(out)
}

/// The Matterport3D object categories (mpcat40) a bench calibration asks about.
const MPCAT40: [&str; 34] = [
    "chair",
    "door",
    "table",
    "picture",
    "cabinet",
    "cushion",
    "window",
    "sofa",
    "bed",
    "curtain",
    "chest_of_drawers",
    "plant",
    "sink",
    "stairs",
    "toilet",
    "stool",
    "towel",
    "mirror",
    "tv_monitor",
    "shower",
    "column",
    "bathtub",
    "counter",
    "fireplace",
    "lighting",
    "beam",
    "railing",
    "shelving",
    "blinds",
    "gym_equipment",
    "seating",
    "board_panel",
    "furniture",
    "appliances",
];

/// A calibration for a model nobody calibrated: a curve per mpcat40 category, for timing
/// the suggestions only (its values are not fitted).
fn bench_calibration(locator: &Locator) -> vlloc::conversation::calibration::Calibration {
    use vlloc::conversation::calibration::{
        CALIBRATION_FORMAT, Calibration, FittedOn, Logistic, Visibility,
    };
    Calibration {
        format: CALIBRATION_FORMAT,
        model_fingerprint: locator.snapshot.config.model.fingerprint.clone(),
        turn_temperature: 2.5,
        visibility: Visibility {
            shared: Logistic::of_score(10.0, -3.0),
            categories: MPCAT40
                .iter()
                .map(|c| (c.replace('_', " "), Logistic::of_score(10.0, -3.0)))
                .collect(),
        },
        annotated: None,
        fitted_on: FittedOn {
            data: "vlloc bench (not fitted)".into(),
            ..FittedOn::default()
        },
    }
}

/// What `--suggest 3` adds to a warm locate on each of `scans`: the first suggestion for a
/// scan computes its questions (encoding their phrases, or reading the vectors `vlloc index`
/// stores: both timed, stored second, on a fresh locator), every later one only their gains.
fn suggest_bench(
    locator: &Locator,
    index: &Path,
    scans: &[&str],
    opts: &BenchOptions,
) -> anyhow::Result<Vec<Row>> {
    let calibration = bench_calibration(locator);
    let request = |scan: &str, i: usize| LocateRequest {
        suggest: 3,
        ..locate_request(i, Some(scan.to_string()), RerankMode::None)
    };
    // The bench index is of random vectors: no `vlloc index` run stored its phrases.
    let encoding = locator.with_calibration(calibration.clone())?;
    let mut firsts = Vec::new();
    for &scan in scans {
        let first = encoding.locate(&request(scan, 0))?;
        anyhow::ensure!(
            !first.suggestions.is_empty(),
            "the bench calibration suggested nothing on {scan}: {:?}",
            first.warnings
        );
        firsts.push(first);
    }
    store_phrase_vectors(locator, index, scans, &calibration)?;
    let stored = locator.with_calibration(calibration)?;
    let mut out = Vec::new();
    for (&scan, first) in scans.iter().zip(firsts) {
        let from_index = stored.locate(&request(scan, 0))?;
        anyhow::ensure!(
            from_index.suggestions == first.suggestions,
            "stored phrase vectors suggested otherwise than encoded ones on {scan}"
        );
        let runs = warm_locates(&stored, if opts.quick { 12 } else { 40 }, |i| {
            request(scan, i)
        })?;
        let l = Latency::of(runs.iter().map(|r| r.1.suggest_ms).collect());
        let views = locator.snapshot.scans[scan].scan.views.len();
        out.push(Row {
            section: "locate",
            name: format!("suggest 3 questions, warm locate --scan {scan} ({views} views) (p50)"),
            value: l.p50_ms,
            unit: "ms",
            detail: format!(
                "the gains of {} questions over the posterior; p90 {:.3} ms; the scan's first \
                 suggestion {:.1} ms from the index's phrase vectors, {:.1} ms encoding them",
                MPCAT40.len(),
                l.p90_ms,
                from_index.timings.suggest_ms,
                first.timings.suggest_ms
            ),
        });
    }
    Ok(out)
}

/// Stores the text vectors of `scans`' question phrases in the bench index, as `vlloc
/// index` does for the buildings it indexes.
fn store_phrase_vectors(
    locator: &Locator,
    index: &Path,
    scans: &[&str],
    calibration: &vlloc::conversation::calibration::Calibration,
) -> anyhow::Result<()> {
    let phrases = vlloc::conversation::asking::phrases_of_buildings(
        scans.iter().map(|&scan| &locator.snapshot.scans[scan].scan),
        Some(calibration),
    );
    let (_, vectors) = locator.encoder().encode_texts(&phrases)?;
    let rows: Vec<(String, Vec<f32>)> = phrases
        .into_iter()
        .zip(vectors.rows().map(<[f32]>::to_vec))
        .collect();
    let catalog = vlloc::store::Catalog::open(&index.join("catalog.sqlite"))?;
    catalog.store_phrase_vectors(&locator.snapshot.config.model.fingerprint, &rows)?;
    Ok(())
}

/// What the one-shot locate above pays for verifying its segment the first time the process
/// maps it (`store::index_dir`'s `verify_once`: the CRC-32 of the body): timed on a fresh
/// mapping each run, so that its page faults count too, although the search that follows
/// would take them anyway. Also for every segment, which is what a one-shot locate without
/// `--scan` verifies.
fn first_map_verification(
    locator: &Locator,
    scan: &str,
    cold: &Latency,
    opts: &BenchOptions,
) -> anyhow::Result<Row> {
    let runs = if opts.quick { 5 } else { 21 };
    let time = |paths: &[&Path]| -> anyhow::Result<(Latency, u64)> {
        let mut times = Vec::new();
        let mut bytes = 0;
        for _ in 0..runs {
            let files = paths
                .iter()
                .map(|p| VectorFile::open(p))
                .collect::<Result<Vec<_>, _>>()?;
            bytes = paths
                .iter()
                .map(|p| std::fs::metadata(p).map_or(0, |m| m.len()))
                .sum();
            let t = Instant::now();
            for f in &files {
                f.verify()?;
            }
            times.push(ms(t));
        }
        Ok((Latency::of(times), bytes))
    };
    let slices = &locator.snapshot.scans;
    let one = slices
        .get(scan)
        .map(|s| s.vectors.path())
        .ok_or_else(|| anyhow::anyhow!("scan {scan} is not in the bench index"))?;
    let all: Vec<&Path> = slices.values().map(|s| s.vectors.path()).collect();
    let (scan_time, scan_bytes) = time(&[one])?;
    let (all_time, all_bytes) = time(&all)?;
    let mib = |b: u64| b as f64 / (1024.0 * 1024.0);
    let share = |l: &Latency| 100.0 * l.p50_ms / cold.p50_ms;
    Ok(Row {
        section: "locate",
        name: "first-map segment verification for `locate --scan` (p50)".into(),
        value: scan_time.p50_ms,
        unit: "ms",
        detail: format!(
            "CRC-32 of the scan's {:.2} MiB segment, {runs} runs, p90 {:.3} ms: {:.3} % of the cold one-shot locate; all {} segments ({:.1} MiB, a one-shot locate without --scan): p50 {:.2} ms, p90 {:.2} ms, {:.2} %",
            mib(scan_bytes),
            scan_time.p90_ms,
            share(&scan_time),
            all.len(),
            mib(all_bytes),
            all_time.p50_ms,
            all_time.p90_ms,
            share(&all_time),
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn top_k_rows_is_the_exact_top_k_with_ties_by_row() {
        let dir = tempfile::tempdir().unwrap();
        for (dtype, rows) in [
            (Dtype::F32, SCAN_CHUNK_ROWS + SCAN_BLOCK_ROWS + 5),
            (Dtype::F16, 777),
        ] {
            let path = dir.path().join(format!("t-{}.vec", dtype.name()));
            let dim = 24;
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            let mut w = VectorWriter::create(&path, dim, dtype, [0; 32]).unwrap();
            let dup = random_unit(&mut rng, dim);
            for i in 0..rows {
                // Repeated rows make exact ties, spread over blocks and chunks.
                let v = if i % 1001 == 3 {
                    dup.clone()
                } else {
                    random_unit(&mut rng, dim)
                };
                w.push(&v).unwrap();
            }
            w.finish().unwrap();
            let file = VectorFile::open(&path).unwrap();
            let mut all = vec![0f32; rows];
            file.dot_rows(0, rows, &dup, &mut all);
            let mut expected: Vec<(usize, f32)> = all.into_iter().enumerate().collect();
            expected.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
            for k in [0, 1, 3, 10, 40] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(2)
                    .build()
                    .unwrap();
                let got = pool.install(|| top_k_rows(&file, &dup, k));
                assert_eq!(got, expected[..k.min(rows)].to_vec(), "{dtype:?} k {k}");
                if k > 0 {
                    check_top_k(&file, &dup, &top_k_rows(&file, &dup, 10)).unwrap();
                }
            }
        }
    }

    #[test]
    fn the_read_bound_reads_every_byte() {
        // 10,001 words of 1 (not a multiple of the 8 lanes), then 3 bytes of 1 (a tail).
        let words = vec![1u64; 10_001];
        let mut bytes: Vec<u8> = bytemuck::cast_slice(&words).to_vec();
        bytes.extend([1, 1, 1]);
        let aligned = bytemuck::pod_align_to::<u8, u64>(&bytes).0.is_empty();
        if aligned {
            assert_eq!(sum_words(&bytes), 10_004);
        }
        assert!(read_bandwidth(&[&bytes[..], &bytes[1..]], 1 << 12, 2) > 0.0);
    }

    #[test]
    fn the_generated_layout_has_the_stores_size_and_connected_buildings() {
        let scans = generated_layout(10_000);
        assert_eq!(scans.iter().map(|s| s.views.len()).sum::<usize>(), 10_000);
        assert_eq!(scans[0].views.len(), 349);
        for scan in &generated_layout(1_000) {
            let d = DistMatrix::shortest_paths(scan.views.len(), &scan.edges);
            let last = scan.views.len() - 1;
            assert!(
                d.get(0, last).is_some(),
                "{} is one connected building",
                scan.id
            );
            // Grid neighbours are 2 m apart, and rows do not wrap around.
            assert_eq!(d.get(0, 1), Some(2.0));
            assert_eq!(d.get(19, 20), Some(2.0 * 20.0));
        }
        assert_eq!(generated_layout(100).len(), 1);
    }
}
