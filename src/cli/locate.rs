//! `vlloc locate`: where is the person who said this?
use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use serde::Serialize;

use crate::locate::{Hit, LocateRequest, LocateResult, Locator};
use crate::output::svg::{MapSpec, write_map};
use crate::rerank::RerankMode;
use crate::search::Pooling;

/// Arguments of `vlloc locate`.
#[derive(Debug, clap::Args)]
pub struct LocateArgs {
    /// What the person says about where they are.
    #[arg(value_name = "DESCRIPTION")]
    pub text: String,
    /// Index directory.
    #[arg(long, value_name = "DIR", default_value = "index")]
    pub index: PathBuf,
    /// The building to search; without it, every scan of the index.
    #[arg(long, value_name = "SCAN")]
    pub scan: Option<String>,
    /// Number of results (0 = every view).
    #[arg(long, value_name = "K", default_value_t = 5)]
    pub top: usize,
    /// Reranking: none, expected-distance, within:R (metres), smooth:SIGMA (metres).
    #[arg(long, value_name = "MODE", default_value = "none")]
    pub rerank: RerankMode,
    /// Softmax temperature (probabilities ∝ exp(logit_scale · score / T)).
    #[arg(long, value_name = "T", default_value_t = 1.0)]
    pub temperature: f32,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Write a top-down SVG map of the scan's probabilities (needs --scan).
    #[arg(long, value_name = "OUT.svg", requires = "scan")]
    pub map: Option<PathBuf>,
    /// The true view, starred on the map and reported in the table.
    #[arg(long, value_name = "VIEW", requires = "scan")]
    pub target: Option<String>,
    /// Model directory (default: the one the index was built with).
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    /// Ask a running `vlloc serve` (e.g. http://127.0.0.1:7878) instead of loading the
    /// model and index here: warm latency.
    #[arg(long, value_name = "URL", conflicts_with_all = ["map", "target", "model"])]
    pub server: Option<String>,
    /// Without --scan: search through the HNSW graph built at index time instead of every
    /// view (faster on large indexes, may miss a few of the best views).
    ///
    /// The views found are scored exactly; probabilities are normalised over the
    /// candidates the graph returned (an upper bound of the exact probability). Falls back
    /// to exact search, with a warning, when the index has no graph for its live generation
    /// (the next `vlloc index` builds it); `--top 0` is always exact.
    #[arg(long, conflicts_with_all = ["scan", "map", "target"])]
    pub approx: bool,
    /// Pooling over a view's crops (crops view mode).
    #[arg(long, value_enum, default_value_t = Pooling::Max, hide = true)]
    pub pooling: Pooling,
    /// ONNX Runtime threads.
    #[arg(long, value_name = "N", hide = true)]
    pub threads: Option<usize>,
}

/// `--json` output.
#[derive(Serialize)]
pub struct LocateJson<'a> {
    /// The scan searched (null: all).
    pub scan: Option<&'a str>,
    /// The description.
    pub text: &'a str,
    /// The rerank mode.
    pub rerank: String,
    /// Ranked results.
    pub results: Vec<HitJson<'a>>,
}

/// One result in `--json` output.
#[derive(Serialize)]
pub struct HitJson<'a> {
    rank: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    scan: Option<&'a str>,
    view: &'a str,
    region: Option<&'a str>,
    score: f32,
    probability: f32,
    position: [f64; 3],
}

/// The JSON document of one answer (shared with `serve`).
pub fn to_json<'a>(request: &'a LocateRequest, result: &'a LocateResult) -> LocateJson<'a> {
    let cross_scan = request.scan.is_none();
    LocateJson {
        scan: request.scan.as_deref(),
        text: &request.text,
        rerank: request.rerank.to_string(),
        results: result
            .results
            .iter()
            .map(|h: &'a Hit| HitJson {
                rank: h.rank,
                scan: cross_scan.then_some(h.scan.as_str()),
                view: &h.view,
                region: h.region.as_deref(),
                score: h.score,
                probability: h.probability,
                position: h.position,
            })
            .collect(),
    }
}

/// Runs `vlloc locate`.
pub fn run(args: LocateArgs) -> Result<()> {
    if let Some(server) = &args.server {
        return run_remote(server, &args);
    }
    let scans = args.scan.clone().map(|s| vec![s]);
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()));
    let locator = Locator::open(
        &args.index,
        scans.as_deref(),
        args.model.as_deref(),
        threads,
    )?
    .with_approx(args.approx);
    let target = match (&args.target, &args.scan) {
        (Some(t), Some(s)) => Some(
            locator.snapshot.scans[s]
                .scan
                .view_index(t)
                .with_context(|| format!("--target {t}: no such view in scan {s}"))?,
        ),
        _ => None,
    };
    let request = LocateRequest {
        text: args.text.clone(),
        scan: args.scan.clone(),
        top: args.top,
        rerank: args.rerank,
        temperature: args.temperature,
        pooling: args.pooling,
    };
    let result = locator.locate(&request)?;
    for warning in &result.warnings {
        eprintln!("vlloc: warning: {warning}");
    }
    if result.truncated {
        eprintln!(
            "vlloc: warning: the description is longer than the model's 77 tokens and was cut"
        );
    }
    if result.views_without_vectors > 0 {
        eprintln!(
            "vlloc: note: {} view(s) have no vector and cannot be answers (`vlloc info --index` lists them)",
            result.views_without_vectors
        );
    }
    if result.results.is_empty() {
        bail!("no view of the index has a vector to rank");
    }
    let mut out = std::io::stdout().lock();
    if args.json {
        serde_json::to_writer(&mut out, &to_json(&request, &result))?;
        writeln!(out)?;
    } else {
        print_table(&mut out, &result, args.scan.is_none())?;
    }
    let mut note = None;
    if let (Some(scan), Some(t)) = (&args.scan, target) {
        let slice = &locator.snapshot.scans[scan];
        let rank = result
            .order
            .iter()
            .position(|&v| v == t)
            .map_or("-".to_string(), |r| (r + 1).to_string());
        let dist = slice
            .distances
            .get(result.order[0], t)
            .map_or("unreachable".to_string(), |d| format!("{d:.2} m"));
        let line = format!("target rank {rank}, best guess {dist} from it (graph distance)");
        if !args.json {
            writeln!(
                out,
                "target {}: rank {rank}, best guess {dist} away",
                slice.scan.views[t].id
            )?;
        }
        note = Some(line);
    }
    if let (Some(path), Some(scan)) = (&args.map, &args.scan) {
        let slice = &locator.snapshot.scans[scan];
        let spec = MapSpec {
            scan: &slice.scan,
            probabilities: &result.probabilities,
            ranked: &result.order,
            numbered: args.top.clamp(1, 10),
            target,
            title: &args.text,
            note,
        };
        let mut file = std::io::BufWriter::new(
            std::fs::File::create(path)
                .with_context(|| format!("cannot write {}", path.display()))?,
        );
        write_map(&spec, &mut file).with_context(|| format!("cannot write {}", path.display()))?;
        file.flush()?;
    }
    Ok(())
}

/// `--server`: the same output, answered by a running `vlloc serve`.
fn run_remote(server: &str, args: &LocateArgs) -> Result<()> {
    let body = crate::serve::LocateBody {
        text: args.text.clone(),
        scan: args.scan.clone(),
        top: Some(args.top),
        rerank: Some(args.rerank.to_string()),
        temperature: Some(args.temperature),
        approx: args.approx.then_some(true),
    };
    let answer = crate::serve::post_locate(server, &body)?;
    let mut out = std::io::stdout().lock();
    if args.json {
        // Exactly the fields `locate --json` prints, in its order.
        let mut doc = serde_json::Map::new();
        for key in ["scan", "text", "rerank", "results"] {
            doc.insert(
                key.into(),
                answer.get(key).cloned().unwrap_or(serde_json::Value::Null),
            );
        }
        serde_json::to_writer(&mut out, &doc)?;
        writeln!(out)?;
        return Ok(());
    }
    let results: Vec<RemoteHit> = serde_json::from_value(answer["results"].clone())
        .context("unexpected answer from the server")?;
    let result = LocateResult {
        results: results
            .into_iter()
            .map(|h| Hit {
                rank: h.rank,
                scan: h.scan.or_else(|| args.scan.clone()).unwrap_or_default(),
                view: h.view,
                index: 0,
                region: h.region,
                score: h.score,
                probability: h.probability,
                position: h.position,
            })
            .collect(),
        probabilities: Vec::new(),
        order: Vec::new(),
        truncated: false,
        views_without_vectors: 0,
        timings: Default::default(),
        generation: answer["generation"].as_i64().unwrap_or(0),
        warnings: Vec::new(),
    };
    print_table(&mut out, &result, args.scan.is_none())?;
    Ok(())
}

#[derive(serde::Deserialize)]
struct RemoteHit {
    rank: usize,
    #[serde(default)]
    scan: Option<String>,
    view: String,
    region: Option<String>,
    score: f32,
    probability: f32,
    position: [f64; 3],
}

fn print_table(
    out: &mut impl Write,
    result: &LocateResult,
    with_scan: bool,
) -> std::io::Result<()> {
    let scan_col = if with_scan {
        format!("{:<13}", "scan")
    } else {
        String::new()
    };
    writeln!(
        out,
        "{:>4}  {scan_col}{:<32}  {:<14} {:>24}  {:>7}  {:>11}",
        "rank", "view", "region", "position (m)", "score", "probability"
    )?;
    for h in &result.results {
        let scan = if with_scan {
            format!("{:<13}", h.scan)
        } else {
            String::new()
        };
        let [x, y, z] = h.position;
        writeln!(
            out,
            "{:>4}  {scan}{:<32}  {:<14} {:>24}  {:>7.4}  {:>11.4}",
            h.rank,
            h.view,
            h.region.as_deref().unwrap_or("-"),
            format!("({x:.2}, {y:.2}, {z:.2})"),
            h.score,
            h.probability
        )?;
    }
    Ok(())
}
