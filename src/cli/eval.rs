//! `vlloc eval`: the paper's metrics for a query file, with room accuracy@1 and the WAY/LED
//! metrics, random baseline first, every rerank mode side by side, overall, per query kind
//! and per scan.
use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::path::PathBuf;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use vlloc::conversation::evidence::NegationMode;

use super::args::{IndexDir, IndexModel, Output, Threads, batch_size};
use vlloc::eval::ask::{AskReport, Asker};
use vlloc::eval::run::{EvalReport, EvalRun, QueryFormat, run as run_eval};
use vlloc::eval::{Accumulator, Breakdown, EvalOptions, Metrics, Protocol, WITHIN_M};
use vlloc::rerank::RerankMode;

/// Arguments of `vlloc eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub index: IndexDir,
    /// Queries: JSON Lines of {"scan", "view", "text" or "turns", optional "id", "kind"}
    /// (`--format jsonl`), or a WAY/LED `{split}_data.json` (`--format way`).
    #[arg(long, value_name = "FILE")]
    pub queries: PathBuf,
    /// The query file's format: `jsonl` (vlloc's query files) or `way` (the WAY/LED data
    /// files: each episode is a dialogue of the Observer's messages).
    #[arg(long, value_name = "FORMAT", default_value = "jsonl")]
    pub format: QueryFormat,
    /// Candidates: `all` views of the scan (Table 2) or `choices:N` (the target and N-1
    /// random views of its scan; choices:20 is the human-baseline protocol, Table 3), or
    /// `ask:K`: all views, and after each query's turns K questions asked by vlloc and
    /// answered by a simulated person from facts.jsonl, reported turn by turn beside
    /// random questions and no questions (needs the model's calibration; K at most 10).
    #[arg(long, value_name = "PROTOCOL", default_value = "all")]
    pub protocol: Protocol,
    /// ask:K: the facts.jsonl the simulated person answers from (`vlloc synth` writes it;
    /// default: facts.jsonl beside --queries).
    #[arg(long, value_name = "FILE")]
    pub facts: Option<PathBuf>,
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
    /// Write one JSON line per query and mode to this file (with ask:K, then one per query,
    /// asker and turn: the question asked, the reply, the guess and the rank).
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
    room_accuracy: Option<f64>,
    error_m: Option<f64>,
    median_error_m: Option<f64>,
    within_0m: f64,
    within_3m: f64,
    within_5m: f64,
    within_10m: f64,
    mrr: f64,
    same_room_n: usize,
    room_n: usize,
    unreachable: f64,
}

impl From<&Metrics> for MetricsJson {
    fn from(m: &Metrics) -> Self {
        let [within_0m, within_3m, within_5m, within_10m] = m.within;
        MetricsJson {
            n: m.n,
            success: m.success,
            hits_at_1: m.hits_at_1,
            close: m.close,
            same_room: m.same_room,
            room_accuracy: m.room_accuracy,
            error_m: m.error_m,
            median_error_m: m.median_error_m,
            within_0m,
            within_3m,
            within_5m,
            within_10m,
            mrr: m.mrr,
            same_room_n: m.same_room_n,
            room_n: m.room_n,
            unreachable: m.unreachable,
        }
    }
}

const RULES: &str = "close = graph distance < threshold; within_Km = graph distance <= K m \
(the LED benchmark's definition); a guess that cannot reach its target (another connected \
component) counts as not close and not within any radius, and is left out of error_m and \
median_error_m (counted in `unreachable`); same_room and room_accuracy are over queries whose \
target has a region (same_room_n, room_n); room_accuracy: the room holding the most \
probability is the target's, the same for every rerank mode; random = exact expectation of \
a uniform guess among the same candidates";

fn metrics_value(acc: Option<&Accumulator>) -> serde_json::Value {
    let m = acc.and_then(Accumulator::metrics);
    serde_json::to_value(m.as_ref().map(MetricsJson::from)).unwrap_or_default()
}

/// One object per group (scan or kind): the random row and every mode.
fn group_json<K: Ord>(
    report: &EvalReport,
    groups: impl Fn(&Breakdown) -> &BTreeMap<K, Accumulator>,
    name: impl Fn(&K) -> String,
) -> serde_json::Map<String, serde_json::Value> {
    let mut out = serde_json::Map::new();
    for (key, acc) in groups(&report.random) {
        let mut row = serde_json::Map::new();
        row.insert("random".into(), metrics_value(Some(acc)));
        for (mode, b) in &report.modes {
            row.insert(mode.to_string(), metrics_value(groups(b).get(key)));
        }
        out.insert(name(key), row.into());
    }
    out
}

fn to_json(report: &EvalReport, args: &EvalArgs) -> serde_json::Value {
    let mut modes = serde_json::Map::new();
    for (mode, b) in &report.modes {
        modes.insert(mode.to_string(), metrics_value(Some(&b.overall)));
    }
    let per_scan = group_json(report, |b| &b.per_scan, |scan| scan.clone());
    let per_kind = group_json(report, |b| &b.per_kind, |kind| kind.as_str().to_string());
    let s = &report.skipped;
    serde_json::json!({
        "protocol": report.protocol.to_string(),
        "format": report.format.to_string(),
        "queries": report.queries,
        "skipped": s.total(),
        "skipped_by_reason": s,
        "empty_turns_dropped": report.empty_turns_dropped,
        "random": metrics_value(Some(&report.random.overall)),
        "modes": modes,
        "per_scan": per_scan,
        "per_kind": per_kind,
        "close_threshold_m": args.close,
        "within_m": WITHIN_M,
        "seed": args.seed,
        "asking": report.asking.as_ref().map(asking_json),
        "rules": RULES,
    })
}

/// ask:K's turns: per asker, the metrics after each turn (0: the query's own), overall and
/// per kind.
fn asking_json(a: &AskReport) -> serde_json::Value {
    let mut turns = serde_json::Map::new();
    let mut per_kind = serde_json::Map::new();
    for (asker, breakdowns) in &a.turns {
        let overall: Vec<_> = breakdowns
            .iter()
            .map(|b| metrics_value(Some(&b.overall)))
            .collect();
        turns.insert(asker.as_str().into(), overall.into());
        for kind in breakdowns[0].per_kind.keys() {
            let row: Vec<_> = breakdowns
                .iter()
                .map(|b| metrics_value(b.per_kind.get(kind)))
                .collect();
            let entry = per_kind
                .entry(kind.as_str().to_string())
                .or_insert_with(|| serde_json::Map::new().into());
            if let Some(m) = entry.as_object_mut() {
                m.insert(asker.as_str().into(), row.into());
            }
        }
    }
    serde_json::json!({
        "follow_ups": a.follow_ups,
        "mode": a.mode.to_string(),
        "without_facts": a.without_facts,
        "turns": turns,
        "per_kind": per_kind,
    })
}

/// ask:K's table: turn 0 (no question yet, and the no-question control at every turn), then
/// each turn of vlloc's questions and of random ones.
fn print_asking(out: &mut impl Write, a: &AskReport, md: bool) -> std::io::Result<()> {
    let mut rows: Vec<Row<'_>> = Vec::new();
    for (asker, breakdowns) in &a.turns {
        match asker {
            Asker::None => {}
            _ => {
                for (turn, b) in breakdowns.iter().enumerate().skip(1) {
                    rows.push((
                        format!("{} question {turn}", asker.as_str()),
                        b.overall.metrics(),
                    ));
                }
            }
        }
    }
    if let Some((_, none)) = a.turns.iter().find(|(asker, _)| *asker == Asker::None) {
        rows.insert(0, ("no question".to_string(), none[0].overall.metrics()));
    }
    print_rows(out, &rows, md)?;
    writeln!(
        out,
        "asked under rerank {}; \"no question\" is the query's own answer, the control at every turn{}",
        a.mode,
        if a.without_facts > 0 {
            format!(
                "; {} queries left out: facts.jsonl does not describe their target",
                a.without_facts
            )
        } else {
            String::new()
        }
    )
}

fn pct(x: f64) -> String {
    format!("{:.1}", 100.0 * x)
}

fn metres(x: Option<f64>) -> String {
    x.map_or("-".into(), |e| format!("{e:.2}"))
}

/// The paper's columns, with room accuracy@1 beside same room.
const PAPER_HEAD: [&str; 9] = [
    "",
    "n",
    "success %",
    "hits@1 %",
    "close %",
    "same room %",
    "room@1 %",
    "error (m)",
    "MRR",
];

fn paper_cells(name: &str, m: Option<&Metrics>) -> Vec<String> {
    match m {
        None => {
            let mut row = vec![name.to_string(), "0".into()];
            row.resize(PAPER_HEAD.len(), "-".into());
            row
        }
        Some(m) => vec![
            name.to_string(),
            m.n.to_string(),
            pct(m.success),
            pct(m.hits_at_1),
            pct(m.close),
            m.same_room.map_or("-".into(), pct),
            m.room_accuracy.map_or("-".into(), pct),
            metres(m.error_m),
            format!("{:.3}", m.mrr),
        ],
    }
}

/// The WAY/LED columns: localisation error (mean, median) and accuracy within 0, 3, 5, 10 m.
const WAY_HEAD: [&str; 6] = [
    "LE mean (m)",
    "LE median (m)",
    "acc@0m %",
    "acc@3m %",
    "acc@5m %",
    "acc@10m %",
];

fn way_cells(m: Option<&Metrics>) -> Vec<String> {
    match m {
        None => vec!["-".to_string(); WAY_HEAD.len()],
        Some(m) => {
            let mut row = vec![metres(m.error_m), metres(m.median_error_m)];
            row.extend(m.within.iter().map(|&w| pct(w)));
            row
        }
    }
}

/// One table row: a name and its metrics (`None`: no query).
type Row<'a> = (String, Option<Metrics>);

fn print_rows(out: &mut impl Write, rows: &[Row<'_>], markdown: bool) -> std::io::Result<()> {
    if markdown {
        // One wide table: the paper's columns, then the WAY/LED ones (the mean error is
        // already there).
        let head: Vec<&str> = PAPER_HEAD.iter().chain(&WAY_HEAD[1..]).copied().collect();
        writeln!(out, "| {} |", head.join(" | "))?;
        writeln!(out, "|{}", "---|".repeat(head.len()))?;
        for (name, m) in rows {
            let mut cells = paper_cells(name, m.as_ref());
            cells.extend(way_cells(m.as_ref()).into_iter().skip(1));
            writeln!(out, "| {} |", cells.join(" | "))?;
        }
        return Ok(());
    }
    let paper = |c: &[String]| {
        format!(
            "{:<20} {:>5} {:>10} {:>9} {:>8} {:>12} {:>9} {:>10} {:>6}",
            c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8]
        )
    };
    let head: Vec<String> = PAPER_HEAD.iter().map(|h| h.to_string()).collect();
    writeln!(out, "{}", paper(&head))?;
    for (name, m) in rows {
        writeln!(out, "{}", paper(&paper_cells(name, m.as_ref())))?;
    }
    // The WAY/LED metrics as a second block under the same row names.
    let way = |name: &str, c: &[String]| {
        format!(
            "{:<20} {:>12} {:>14} {:>9} {:>9} {:>9} {:>10}",
            name, c[0], c[1], c[2], c[3], c[4], c[5]
        )
    };
    let head: Vec<String> = WAY_HEAD.iter().map(|h| h.to_string()).collect();
    writeln!(out, "{}", way("WAY/LED", &head))?;
    for (name, m) in rows {
        writeln!(out, "{}", way(name, &way_cells(m.as_ref())))?;
    }
    Ok(())
}

/// The rows of one group (overall, a scan, a kind): random first, then each mode.
fn group_rows<'a>(
    report: &'a EvalReport,
    pick: impl Fn(&'a Breakdown) -> Option<&'a Accumulator>,
) -> Vec<Row<'a>> {
    let mut rows = vec![(
        "random".to_string(),
        pick(&report.random).and_then(Accumulator::metrics),
    )];
    for (mode, b) in &report.modes {
        rows.push((mode.to_string(), pick(b).and_then(Accumulator::metrics)));
    }
    rows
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
    print_rows(out, &group_rows(report, |b| Some(&b.overall)), md)?;
    if report.random.per_kind.len() > 1 {
        for kind in report.random.per_kind.keys() {
            heading(out, &format!("{} queries", kind.as_str()))?;
            print_rows(out, &group_rows(report, |b| b.per_kind.get(kind)), md)?;
        }
    }
    if let Some(asking) = &report.asking {
        heading(
            out,
            &format!(
                "asking: {} questions answered by a simulated person (facts.jsonl), against random questions",
                asking.follow_ups
            ),
        )?;
        print_asking(out, asking, md)?;
    }
    if report.random.per_scan.len() > 1 {
        for scan in report.random.per_scan.keys() {
            heading(out, &format!("scan {scan}"))?;
            print_rows(out, &group_rows(report, |b| b.per_scan.get(scan)), md)?;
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
    if report.empty_turns_dropped > 0 {
        writeln!(
            out,
            "{} empty Observer message(s) left out of their dialogues",
            report.empty_turns_dropped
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
    writeln!(
        out,
        "close < {} m, acc@K = within <= K m (graph distance). {RULES}.",
        args.close
    )?;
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
        format: args.format,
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
        facts: args.facts.clone(),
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
        for r in report.asking.iter().flat_map(|a| &a.records) {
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
