//! `vlloc eval`: the paper's metrics for a query file, random baseline first, every rerank
//! mode side by side, overall and per scan.
use std::io::{IsTerminal, Write};
use std::path::PathBuf;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use vlloc::conversation::evidence::NegationMode;

use super::args::{IndexDir, IndexModel, Output, Threads, batch_size};
use vlloc::eval::run::{EvalReport, EvalRun, run as run_eval};
use vlloc::eval::{EvalOptions, Metrics, Protocol};
use vlloc::rerank::RerankMode;

/// Arguments of `vlloc eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub index: IndexDir,
    /// Queries: JSON Lines of {"scan", "view", "text", optional "id"}.
    #[arg(long, value_name = "FILE.jsonl")]
    pub queries: PathBuf,
    /// Candidates: `all` views of the scan (Table 2) or `choices:N` (the target and N-1
    /// random views of its scan; choices:20 is the human-baseline protocol, Table 3).
    #[arg(long, value_name = "PROTOCOL", default_value = "all")]
    pub protocol: Protocol,
    /// Seed of the choices:N draws.
    #[arg(long, value_name = "S", default_value_t = 0)]
    pub seed: u64,
    /// Rerank modes to report (repeatable; default: none, expected-distance, within:3).
    #[arg(long, value_name = "MODE")]
    pub rerank: Vec<RerankMode>,
    /// "close" means a guess strictly nearer than this many metres (graph distance).
    #[arg(long, value_name = "M", default_value_t = 3.0)]
    pub close: f32,
    #[command(flatten)]
    pub output: Output,
    /// Print Markdown tables (percent, as in the paper; --json gives fractions).
    #[arg(long, conflicts_with = "json")]
    pub markdown: bool,
    /// Write one JSON line per query and mode to this file.
    #[arg(long, value_name = "OUT.jsonl")]
    pub per_query: Option<PathBuf>,
    #[command(flatten)]
    pub model: IndexModel,
    /// Softmax temperature.
    #[arg(long, value_name = "T", default_value_t = 1.0)]
    pub temperature: f32,
    /// What is done with negation: `read` (what locate does: a phrase said to be absent is
    /// evidence against), or the controls `drop` (negated clauses left out) and `literal`
    /// (every turn embedded as written).
    #[arg(long, value_name = "MODE", default_value = "read")]
    pub negation: NegationMode,
    /// Only each query's first turn: the control for dialogue queries.
    #[arg(long)]
    pub first_turn_only: bool,
    /// Descriptions per text-encoder batch (1 to 1024).
    #[arg(long, value_name = "N", default_value_t = 16, hide = true, value_parser = batch_size)]
    pub batch: usize,
    #[command(flatten)]
    pub threads: Threads,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
}

/// A metrics object of `--json`.
#[derive(Serialize)]
struct MetricsJson {
    n: usize,
    success: f64,
    hits_at_1: f64,
    close: f64,
    same_room: Option<f64>,
    error_m: Option<f64>,
    mrr: f64,
    same_room_n: usize,
    unreachable: f64,
}

impl From<&Metrics> for MetricsJson {
    fn from(m: &Metrics) -> Self {
        MetricsJson {
            n: m.n,
            success: m.success,
            hits_at_1: m.hits_at_1,
            close: m.close,
            same_room: m.same_room,
            error_m: m.error_m,
            mrr: m.mrr,
            same_room_n: m.same_room_n,
            unreachable: m.unreachable,
        }
    }
}

const RULES: &str = "close = graph distance < threshold; a guess that cannot reach its target \
(another connected component) counts as not close and is left out of error_m (counted in \
`unreachable`); same_room is over queries whose target has a region (same_room_n); random = \
exact expectation of a uniform guess among the same candidates";

fn metrics_json(b: &vlloc::eval::Breakdown) -> Option<MetricsJson> {
    b.overall.metrics().as_ref().map(MetricsJson::from)
}

fn to_json(report: &EvalReport, args: &EvalArgs) -> serde_json::Value {
    let mut modes = serde_json::Map::new();
    for (mode, b) in &report.modes {
        modes.insert(
            mode.to_string(),
            serde_json::to_value(metrics_json(b)).unwrap_or_default(),
        );
    }
    let mut per_scan = serde_json::Map::new();
    for (scan, acc) in &report.random.per_scan {
        let mut row = serde_json::Map::new();
        row.insert(
            "random".into(),
            serde_json::to_value(acc.metrics().as_ref().map(MetricsJson::from)).unwrap_or_default(),
        );
        for (mode, b) in &report.modes {
            let m = b.per_scan.get(scan).and_then(|a| a.metrics());
            row.insert(
                mode.to_string(),
                serde_json::to_value(m.as_ref().map(MetricsJson::from)).unwrap_or_default(),
            );
        }
        per_scan.insert(scan.clone(), row.into());
    }
    let s = &report.skipped;
    serde_json::json!({
        "protocol": report.protocol.to_string(),
        "queries": report.queries,
        "skipped": s.total(),
        "skipped_by_reason": s,
        "random": metrics_json(&report.random),
        "modes": modes,
        "per_scan": per_scan,
        "close_threshold_m": args.close,
        "seed": args.seed,
        "rules": RULES,
    })
}

fn pct(x: f64) -> String {
    format!("{:.1}", 100.0 * x)
}

fn row_cells(name: &str, m: Option<&Metrics>) -> [String; 8] {
    match m {
        None => [
            name.to_string(),
            "0".into(),
            "-".into(),
            "-".into(),
            "-".into(),
            "-".into(),
            "-".into(),
            "-".into(),
        ],
        Some(m) => [
            name.to_string(),
            m.n.to_string(),
            pct(m.success),
            pct(m.hits_at_1),
            pct(m.close),
            m.same_room.map_or("-".into(), pct),
            m.error_m.map_or("-".into(), |e| format!("{e:.2}")),
            format!("{:.3}", m.mrr),
        ],
    }
}

const HEAD: [&str; 8] = [
    "",
    "n",
    "success %",
    "hits@1 %",
    "close %",
    "same room %",
    "error (m)",
    "MRR",
];

fn print_rows(out: &mut impl Write, rows: &[[String; 8]], markdown: bool) -> std::io::Result<()> {
    if markdown {
        writeln!(out, "| {} |", HEAD.join(" | "))?;
        writeln!(out, "|{}", "---|".repeat(HEAD.len()))?;
        for r in rows {
            writeln!(out, "| {} |", r.join(" | "))?;
        }
        return Ok(());
    }
    let fmt = |c: &[String; 8]| {
        format!(
            "{:<20} {:>5} {:>10} {:>9} {:>8} {:>12} {:>10} {:>6}",
            c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]
        )
    };
    writeln!(out, "{}", fmt(&HEAD.map(String::from)))?;
    for r in rows {
        writeln!(out, "{}", fmt(r))?;
    }
    Ok(())
}

fn print_report(out: &mut impl Write, report: &EvalReport, args: &EvalArgs) -> std::io::Result<()> {
    let s = &report.skipped;
    let md = args.markdown;
    let heading = |out: &mut dyn Write, text: &str| {
        if md {
            writeln!(out, "\n### {text}\n")
        } else {
            writeln!(out, "\n{text}")
        }
    };
    heading(
        out,
        &format!(
            "protocol {} · {} queries, {} evaluated, {} skipped",
            report.protocol,
            report.queries,
            report.queries - s.total(),
            s.total()
        ),
    )?;
    let mut rows = vec![row_cells(
        "random",
        report.random.overall.metrics().as_ref(),
    )];
    for (mode, b) in &report.modes {
        rows.push(row_cells(&mode.to_string(), b.overall.metrics().as_ref()));
    }
    print_rows(out, &rows, md)?;
    if report.random.per_scan.len() > 1 {
        for (scan, acc) in &report.random.per_scan {
            heading(out, &format!("scan {scan}"))?;
            let mut rows = vec![row_cells("random", acc.metrics().as_ref())];
            for (mode, b) in &report.modes {
                rows.push(row_cells(
                    &mode.to_string(),
                    b.per_scan.get(scan).and_then(|a| a.metrics()).as_ref(),
                ));
            }
            print_rows(out, &rows, md)?;
        }
    }
    writeln!(out)?;
    if s.total() > 0 {
        writeln!(
            out,
            "skipped: {} unknown scan, {} unknown view, {} view without vector",
            s.unknown_scan, s.unknown_view, s.view_without_vector
        )?;
    }
    let unreachable = report
        .modes
        .iter()
        .filter_map(|(m, b)| b.overall.metrics().map(|x| (m, x.unreachable)))
        .filter(|(_, u)| *u > 0.0);
    for (mode, u) in unreachable {
        writeln!(
            out,
            "{mode}: {u} guess(es) cannot reach their target (not close, not in error)"
        )?;
    }
    writeln!(out, "close < {} m (graph distance). {RULES}.", args.close)?;
    Ok(())
}

/// Runs `vlloc eval`.
pub fn run(args: EvalArgs) -> Result<()> {
    let modes = if args.rerank.is_empty() {
        vec![
            RerankMode::None,
            RerankMode::ExpectedDistance,
            RerankMode::Within { radius_m: 3.0 },
        ]
    } else {
        args.rerank.clone()
    };
    let config = EvalRun {
        index: args.index.dir.clone(),
        queries: args.queries.clone(),
        protocol: args.protocol,
        seed: args.seed,
        modes,
        options: EvalOptions {
            close_threshold_m: args.close,
            ..EvalOptions::default()
        },
        model: args.model.dir.clone(),
        batch: args.batch,
        threads: args.threads.get(),
        temperature: args.temperature,
        negation: args.negation,
        first_turn_only: args.first_turn_only,
    };
    let bar = (!args.quiet && std::io::stderr().is_terminal()).then(|| {
        ProgressBar::new(0).with_style(
            ProgressStyle::with_template(
                "encoding {wide_bar} {pos}/{len} descriptions  {per_sec}  ETA {eta}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        )
    });
    let on_progress = |done: usize, total: usize| {
        if let Some(b) = &bar {
            b.set_length(total as u64);
            b.set_position(done as u64);
        }
    };
    let report = run_eval(&config, &on_progress)?;
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    if report.truncated > 0 {
        eprintln!(
            "vlloc: warning: {} part(s) of descriptions were still longer than the model's context after splitting at sentences and clauses, and were cut",
            report.truncated
        );
    }
    if let Some(path) = &args.per_query {
        let file = std::fs::File::create(path)
            .with_context(|| format!("cannot write {}", path.display()))?;
        let mut w = std::io::BufWriter::new(file);
        for r in &report.records {
            serde_json::to_writer(&mut w, r)?;
            writeln!(w)?;
        }
        w.flush()
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    let mut out = std::io::stdout().lock();
    if args.output.json {
        serde_json::to_writer(&mut out, &to_json(&report, &args))?;
        writeln!(out)?;
    } else {
        print_report(&mut out, &report, &args)?;
    }
    Ok(())
}
