//! `vlloc locate`: where is the person who said this?
use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};

use super::args::{IndexDir, IndexModel, Output, Threads};
use vlloc::locate::{LocateRequest, Locator};
use vlloc::output::svg::{MapSpec, write_map};
use vlloc::rerank::RerankMode;
use vlloc::search::Pooling;
use vlloc::wire::{HitJson, LocateBody, LocateJson, post_locate};

/// Arguments of `vlloc locate`.
#[derive(Debug, clap::Args)]
pub struct LocateArgs {
    /// What the person says about where they are.
    #[arg(value_name = "DESCRIPTION")]
    pub text: String,
    #[command(flatten)]
    pub index: IndexDir,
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
    #[command(flatten)]
    pub output: Output,
    /// Write a top-down SVG map of the scan's probabilities (needs --scan).
    #[arg(long, value_name = "OUT.svg", requires = "scan")]
    pub map: Option<PathBuf>,
    /// The true view, starred on the map and reported in the table.
    #[arg(long, value_name = "VIEW", requires = "scan")]
    pub target: Option<String>,
    #[command(flatten)]
    pub model: IndexModel,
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
    #[arg(long, value_name = "max|mean", default_value_t = Pooling::Max, hide = true)]
    pub pooling: Pooling,
    #[command(flatten)]
    pub threads: Threads,
}

/// Runs `vlloc locate`.
pub fn run(args: LocateArgs) -> Result<()> {
    if let Some(server) = &args.server {
        return run_remote(server, &args);
    }
    let scans = args.scan.clone().map(|s| vec![s]);
    let locator = Locator::open(
        &args.index.dir,
        scans.as_deref(),
        args.model.dir.as_deref(),
        args.threads.get(),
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
    let doc = LocateJson::new(&request, &result);
    if args.output.json {
        serde_json::to_writer(&mut out, &doc)?;
        writeln!(out)?;
    } else {
        print_table(&mut out, &doc.results, args.scan.is_none())?;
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
        if !args.output.json {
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
    let body = LocateBody {
        text: args.text.clone(),
        scan: args.scan.clone(),
        top: Some(args.top),
        rerank: Some(args.rerank.to_string()),
        temperature: Some(args.temperature),
        approx: args.approx.then_some(true),
    };
    let answer = post_locate(server, &body)?;
    let mut out = std::io::stdout().lock();
    if args.output.json {
        serde_json::to_writer(&mut out, &answer.locate)?;
        writeln!(out)?;
    } else {
        print_table(&mut out, &answer.locate.results, args.scan.is_none())?;
    }
    Ok(())
}

fn print_table(out: &mut impl Write, hits: &[HitJson], with_scan: bool) -> std::io::Result<()> {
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
    for h in hits {
        let scan = if with_scan {
            format!("{:<13}", h.scan.as_deref().unwrap_or("-"))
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
