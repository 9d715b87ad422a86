//! `vlloc bench`: how fast each stage runs on this machine (see [`crate::bench`]).
use std::io::Write;
use std::path::PathBuf;

use anyhow::{Result, bail};

use crate::bench::{BenchOptions, Row, SECTIONS, run as run_bench};

/// Arguments of `vlloc bench`.
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// Model directory (text, vision, index and locate sections need one).
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    /// Sections to run, comma-separated (default: all that can run):
    /// memory, search, text, vision, index, locate.
    #[arg(long, value_name = "LIST", value_delimiter = ',')]
    pub sections: Vec<String>,
    /// Threads for ONNX Runtime and search.
    #[arg(long, value_name = "N", default_value_t = 2)]
    pub threads: usize,
    /// Smaller sizes, a quick look.
    #[arg(long)]
    pub quick: bool,
    /// Print JSON (one object with every row).
    #[arg(long)]
    pub json: bool,
}

/// Runs `vlloc bench`.
pub fn run(args: BenchArgs) -> Result<()> {
    let sections: Vec<String> = if args.sections.is_empty() {
        SECTIONS
            .iter()
            .filter(|s| args.model.is_some() || matches!(**s, "memory" | "search"))
            .map(|s| s.to_string())
            .collect()
    } else {
        args.sections.clone()
    };
    if let Some(bad) = sections.iter().find(|s| !SECTIONS.contains(&s.as_str())) {
        bail!(
            "unknown section {bad:?}: expected some of {}",
            SECTIONS.join(", ")
        );
    }
    let opts = BenchOptions {
        model: args.model.clone(),
        sections,
        threads: args.threads,
        quick: args.quick,
        exe: std::env::current_exe()?,
    };
    let json = args.json;
    if !json {
        println!(
            "{:<8} {:<58} {:>12} {:<10} detail",
            "section", "measure", "value", "unit"
        );
    }
    let mut print = |r: &Row| {
        if !json {
            println!(
                "{:<8} {:<58} {:>12.2} {:<10} {}",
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
            &serde_json::json!({ "threads": args.threads, "model": args.model, "rows": rows }),
        )?;
        writeln!(out)?;
    }
    Ok(())
}
