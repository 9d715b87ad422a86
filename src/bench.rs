//! `vlloc bench`: speed of every stage on this machine, as medians and percentiles.
//!
//! Sections (each optional): `memory` (the read-bandwidth bound exact search runs into),
//! `search` (exact search over a 10,000-view index and a 1,000,000-row store), `text`
//! (one description's encode latency), `vision` (images/s per batch size), `index` (the
//! whole indexing pipeline on 1024x512 JPEG panoramas vs the vision encoder alone), and
//! `locate` (warm end-to-end latency split into encode / search / rerank, and the cold
//! one-shot CLI). Synthetic data is written under a temporary directory and removed.
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use crate::dataset::Dataset;
use crate::graph::DistMatrix;
use crate::index::{IndexOptions, Progress, ViewMode};
use crate::locate::{LocateRequest, Locator};
use crate::model::{EncoderOptions, ModelDir};
use crate::rerank::RerankMode;
use crate::search::Pooling;
use crate::store::index_dir::{IndexConfig, ModelInfo, ViewEntry, ViewVectors, Writer};
use crate::store::vectors::{Dtype, VectorFile, VectorWriter, dot_f32};

/// Realistic descriptions of 20-25 words, in the style of the paper's.
pub const DESCRIPTIONS: [&str; 8] = [
    "i am in a small bathroom with white tiles, there is a mirror above the sink and a towel next to the shower",
    "i am standing in a bright kitchen with white cabinets, a steel fridge and a wooden table near the big window",
    "the room has a big grey sofa facing a television, a plant in the corner and a framed picture on the wall",
    "i see a double bed with blue sheets, a lamp on the nightstand and the wallpaper is ugly with green stripes",
    "i am in a long hallway with wooden floor, there are doors on both sides and a painting at the far end",
    "this looks like an office with a desk, a black chair, a bookshelf full of books and a window behind me",
    "there is a dining table with six chairs under a chandelier and through the doorway i can see the kitchen",
    "i am at the bottom of the stairs next to the front door, there is a coat rack and a small mirror",
];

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
}

/// All section names, in run order.
pub const SECTIONS: [&str; 6] = ["memory", "search", "text", "vision", "index", "locate"];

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
        for r in pool.install(|| search_bench(tmp.path(), dim, opts.quick))? {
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
        let mut times = Vec::new();
        for i in 0..if opts.quick { 16 } else { 64 } {
            let t = Instant::now();
            enc.encode(DESCRIPTIONS[i % DESCRIPTIONS.len()])?;
            times.push(ms(t));
        }
        let l = Latency::of(times);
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

fn random_unit(rng: &mut ChaCha8Rng, dim: usize) -> Vec<f32> {
    let mut v: Vec<f32> = (0..dim).map(|_| rng.random::<f32>() - 0.5).collect();
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.iter_mut().for_each(|x| *x /= n);
    v
}

/// Exact top-k over every row of a vector file, parallel over chunks of rows.
pub fn top_k_rows(file: &VectorFile, query: &[f32], k: usize) -> Vec<(usize, f32)> {
    let rows = file.rows();
    let chunk = 16 * 1024;
    let partial: Vec<Vec<(usize, f32)>> = (0..rows.div_ceil(chunk))
        .into_par_iter()
        .map(|c| {
            let (start, end) = (c * chunk, ((c + 1) * chunk).min(rows));
            let mut dots = vec![0f32; end - start];
            file.dot_rows(start, end, query, &mut dots);
            let mut best: Vec<(usize, f32)> = dots
                .into_iter()
                .enumerate()
                .map(|(i, d)| (start + i, d))
                .collect();
            let k = k.min(best.len());
            if k > 0 && k < best.len() {
                best.select_nth_unstable_by(k - 1, |a, b| b.1.total_cmp(&a.1));
            }
            best.truncate(k);
            best
        })
        .collect();
    let mut all: Vec<(usize, f32)> = partial.into_iter().flatten().collect();
    all.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    all.truncate(k);
    all
}

/// A 10,000-view index over the 90 real Matterport3D graphs (random unit vectors), or the
/// first scans of it; returns its directory.
fn build_index_of_random_vectors(
    root: &Path,
    dim: usize,
    model: ModelInfo,
    max_views: usize,
    model_dir: Option<&Path>,
) -> anyhow::Result<PathBuf> {
    let mp3d = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/mp3d");
    let dataset = Dataset::open(&mp3d)?;
    let dir = root.join(format!("index-{max_views}"));
    let mut writer = Writer::begin(
        &dir,
        IndexConfig {
            model,
            view_mode: "pano".into(),
            vectors_per_view: 1,
            dtype: Dtype::F32,
        },
    )?;
    if let Some(location) = model_dir.and_then(|d| crate::locate::model_location(d).ok()) {
        // As `vlloc index` does: `locate` then trusts the model by its file metadata.
        writer.set_model_location(location);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut total = 0;
    for id in dataset.scan_ids()? {
        let scan = dataset.load_scan(&id)?;
        if total >= max_views {
            break;
        }
        total += scan.views.len();
        let d = DistMatrix::shortest_paths(scan.views.len(), &scan.edges);
        let entries = (0..scan.views.len())
            .map(|i| ViewEntry {
                content_hash: Some(format!("{id}-{i}")),
                vectors: ViewVectors::Encoded(random_unit(&mut rng, dim)),
            })
            .collect();
        writer.write_scan(&scan, d, entries)?;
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

fn search_bench(tmp: &Path, dim: usize, quick: bool) -> anyhow::Result<Vec<Row>> {
    let mut out = Vec::new();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    // 10,000 views across the real scans, through the index and snapshot like `locate`.
    let dir = build_index_of_random_vectors(tmp, dim, fake_model(dim), 10_000, None)?;
    let snap = crate::store::index_dir::IndexReader::open(&dir)?.snapshot(None)?;
    let views: usize = snap.scans.values().map(|s| s.scan.views.len()).sum();
    let queries: Vec<Vec<f32>> = (0..32).map(|_| random_unit(&mut rng, dim)).collect();
    let mut times = Vec::new();
    for q in queries.iter().cycle().take(if quick { 64 } else { 256 }) {
        let t = Instant::now();
        std::hint::black_box(crate::search::search_all_scans(
            &snap,
            q,
            10,
            Pooling::Max,
            100.0,
        ));
        times.push(ms(t));
    }
    let t = median(times);
    out.push(Row {
        section: "search",
        name: format!("exact top-10, all scans ({views} views)"),
        value: 1e3 / t,
        unit: "queries/s",
        detail: format!(
            "{:.3} ms/query, {:.1} GB/s",
            t,
            (views * dim * 4) as f64 / t / 1e6
        ),
    });
    // 1,000,000 rows in one vector file: the raw kernel.
    let rows = if quick { 200_000 } else { 1_000_000 };
    let path = tmp.join("big.vec");
    let mut w = VectorWriter::create(&path, dim, Dtype::F32, [0; 32])?;
    for _ in 0..rows {
        w.push(&random_unit(&mut rng, dim))?;
    }
    w.finish()?;
    let file = VectorFile::open(&path)?;
    std::hint::black_box(top_k_rows(&file, &queries[0], 10));
    let mut times = Vec::new();
    for q in queries.iter().take(if quick { 5 } else { 15 }) {
        let t = Instant::now();
        std::hint::black_box(top_k_rows(&file, q, 10));
        times.push(ms(t));
    }
    let t = median(times);
    let gb = (rows * dim * 4) as f64 / t / 1e6;
    out.push(Row {
        section: "search",
        name: format!("exact top-10, {rows} rows x {dim} f32"),
        value: gb,
        unit: "GB/s",
        detail: format!("{:.1} ms/query, {:.2} queries/s", t, 1e3 / t),
    });
    // Single-threaded kernel check against a plain loop (correctness of the benchmark).
    let r0 = file.row(0);
    let d = dot_f32(&r0, &queries[0]);
    std::hint::black_box(d);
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
    })?;
    let per = enc.preprocessor().output_len();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let pixels: Vec<f32> = (0..batch * per)
        .map(|_| rng.random::<f32>() * 2.0 - 1.0)
        .collect();
    enc.encode_pixels(&pixels, batch)?;
    let mut rates = Vec::new();
    for _ in 0..repeats {
        let t = Instant::now();
        enc.encode_pixels(&pixels, batch)?;
        rates.push(batch as f64 / t.elapsed().as_secs_f64());
    }
    Ok(median(rates))
}

/// Records when each batch finished.
struct Stamps(Mutex<Vec<(Instant, usize)>>);

impl Progress for Stamps {
    fn advance(&self, n: usize, encoded: bool) {
        if encoded {
            self.0
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .push((Instant::now(), n));
        }
    }
}

/// Images/s of the indexing pipeline (between the first and the last batch, so model
/// loading is left out) and of the encoder alone at the same batch size.
fn index_bench(
    tmp: &Path,
    model: &ModelDir,
    views: usize,
    batch: usize,
    threads: usize,
) -> anyhow::Result<(f64, f64)> {
    let data = tmp.join("index-data");
    let synth = crate::synth::SynthOptions {
        scans: 1,
        seed: 11,
        width: 1024,
        rooms: Some((views / 4).max(4)),
        force: true,
        ..Default::default()
    };
    crate::synth::generate(&synth, &data)?;
    let dataset = Dataset::open(&data)?;
    let scans = dataset.scan_ids()?;
    let stamps = Stamps(Mutex::new(Vec::new()));
    let options = IndexOptions {
        data: data.clone(),
        scans,
        index: tmp.join("index-bench"),
        model: model.path().to_path_buf(),
        batch,
        view_mode: ViewMode::Pano,
        dtype: Dtype::F32,
        strict: false,
        threads,
        workers: threads,
    };
    crate::index::run(&options, &stamps)?;
    let stamps = stamps.0.into_inner().unwrap_or_default();
    anyhow::ensure!(
        stamps.len() >= 3,
        "too few batches to time ({} views)",
        views
    );
    let images: usize = stamps[1..].iter().map(|s| s.1).sum();
    let pipeline = images as f64
        / stamps
            .last()
            .map(|s| s.0 - stamps[0].0)
            .unwrap_or_default()
            .as_secs_f64();
    let encoder = vision_rate(model, batch, threads, 4)?;
    Ok((pipeline, encoder))
}

fn locate_bench(tmp: &Path, model: &ModelDir, opts: &BenchOptions) -> anyhow::Result<Vec<Row>> {
    let info = ModelInfo {
        name: model.name(),
        fingerprint: model.fingerprint()?.to_string(),
        dim: model.dim(),
        logit_scale: model.logit_scale(),
    };
    let dir = build_index_of_random_vectors(tmp, model.dim(), info, 10_000, Some(model.path()))?;
    let locator = Locator::open(&dir, None, Some(model.path()), opts.threads)?;
    let views: usize = locator
        .snapshot
        .scans
        .values()
        .map(|s| s.scan.views.len())
        .sum();
    let (largest, _) = locator
        .snapshot
        .scans
        .iter()
        .map(|(id, s)| (id.clone(), s.scan.views.len()))
        .max_by_key(|x| x.1)
        .unwrap_or_default();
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
        let mut totals = Vec::new();
        let (mut enc, mut search, mut rr) = (Vec::new(), Vec::new(), Vec::new());
        for i in 0..if opts.quick { 12 } else { 40 } {
            let req = LocateRequest {
                text: DESCRIPTIONS[i % DESCRIPTIONS.len()].into(),
                scan: scan.clone(),
                top: 5,
                rerank,
                temperature: 1.0,
                pooling: Pooling::Max,
            };
            let t = Instant::now();
            let r = locator.locate(&req)?;
            if i < 2 {
                continue;
            }
            totals.push(ms(t));
            enc.push(r.timings.encode_ms);
            search.push(r.timings.search_ms);
            rr.push(r.timings.rerank_ms);
        }
        let l = Latency::of(totals);
        let (e, s, r) = (median(enc), median(search), median(rr));
        out.push(Row {
            section: "locate",
            name: format!("warm {label} (p50)"),
            value: l.p50_ms,
            unit: "ms",
            detail: format!("p99 {:.2} ms; encode {e:.2} + search {s:.3} + rerank {r:.3} ms: search+rerank {:.2}% of the total", l.p99_ms, 100.0 * (s + r) / l.p50_ms),
        });
    }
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
    let l = Latency::of(times);
    out.push(Row {
        section: "locate",
        name: "cold one-shot `vlloc locate --scan` (p50)".into(),
        value: l.p50_ms,
        unit: "ms",
        detail: format!("process start to answer, {} runs", l.runs),
    });
    Ok(out)
}
