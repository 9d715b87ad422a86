//! `vlloc bench`: how fast each stage runs on this machine (see [`crate::bench`]).
use std::io::Write;
use std::path::PathBuf;

use anyhow::{Result, bail};

use super::args::{ModelChoice, Output};

use crate::bench::{BenchOptions, Row, SECTIONS, run as run_bench};

/// Arguments of `vlloc bench`.
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// The model of the text, vision, index, locate and serve sections.
    #[command(flatten)]
    pub model: ModelChoice,
    /// Sections to run, comma-separated (default: all of them):
    /// memory, search, text, vision, index, locate, serve.
    #[arg(long, value_name = "LIST", value_delimiter = ',')]
    pub sections: Vec<String>,
    /// Threads for ONNX Runtime and search (2 by default, not all cores, so that figures
    /// compare across machines and with the Python baselines).
    #[arg(long, value_name = "N", default_value_t = 2, value_parser = super::args::thread_count)]
    pub threads: usize,
    /// A dataset whose buildings (views, positions, graphs) the search and locate stores take
    /// their layout from, e.g. the real Matterport3D graphs (default: generated buildings, a
    /// scan of 349 views and one of the rest on a 2 m grid).
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
    /// Smaller sizes, a quick look.
    #[arg(long)]
    pub quick: bool,
    #[command(flatten)]
    pub output: Output,
    /// Answer probes instead of running sections: read probe names from stdin, one per
    /// line, and print one JSON line per measurement. For paired comparisons against the
    /// Python baselines (tools/bench_paired.py); the probes are text/p50,
    /// vision/batch{1,8,32}, index/pipeline, search/10k, search/1M, locate/warm-scan and
    /// locate/warm-all.
    #[arg(long, conflicts_with_all = ["sections", "json"])]
    pub serve: bool,
}

/// Runs `vlloc bench`.
pub fn run(args: BenchArgs) -> Result<()> {
    if args.serve {
        let opts = BenchOptions {
            model: Some(args.model.resolve()?),
            sections: Vec::new(),
            threads: args.threads,
            quick: args.quick,
            exe: std::env::current_exe()?,
            layout: args.data.clone(),
        };
        return crate::bench::probes::serve(
            &opts,
            std::io::stdin().lock(),
            std::io::stdout().lock(),
        );
    }
    let sections: Vec<String> = if args.sections.is_empty() {
        SECTIONS.iter().map(|s| s.to_string()).collect()
    } else {
        args.sections.clone()
    };
    if let Some(bad) = sections.iter().find(|s| !SECTIONS.contains(&s.as_str())) {
        bail!(
            "unknown section {bad:?}: expected some of {}",
            SECTIONS.join(", ")
        );
    }
    // memory and search run on synthetic vectors: only the other sections need a model.
    let needs_model = sections
        .iter()
        .any(|s| !matches!(s.as_str(), "memory" | "search"));
    let model = if needs_model || args.model.dir.is_some() {
        Some(args.model.resolve()?)
    } else {
        None
    };
    let opts = BenchOptions {
        model,
        sections,
        threads: args.threads,
        quick: args.quick,
        exe: std::env::current_exe()?,
        layout: args.data.clone(),
    };
    let json = args.output.json;
    if !json {
        println!(
            "{:<8} {:<66} {:>12} {:<10} detail",
            "section", "measure", "value", "unit"
        );
    }
    let mut print = |r: &Row| {
        if !json {
            println!(
                "{:<8} {:<66} {:>12.3} {:<10} {}",
                r.section, r.name, r.value, r.unit, r.detail
            );
            let _ = std::io::stdout().flush();
        }
    };
    let rows = run_bench(&opts, &mut print)?;
    if json {
        let mut out = std::io::stdout().lock();
        serde_json::to_writer(
            &mut out,
            &serde_json::json!({
                "threads": args.threads,
                "quick": args.quick,
                "model": opts.model,
                "rows": rows,
            }),
        )?;
        writeln!(out)?;
    }
    Ok(())
}
