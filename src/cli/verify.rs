//! `vlloc verify`: check an index directory (catalog, every segment, the HNSW graphs) without
//! writing to it; one line per finding, then a summary. Exit status 0 when nothing is wrong
//! (warnings allowed), 1 when a problem was found, 2 when there is no index to check.
use std::io::Write;

use anyhow::Result;

use super::args::{IndexDir, Output};
use vlloc::index::verify::{VerifyReport, verify};
use vlloc::store::verify::Severity;

/// Arguments of `vlloc verify`.
#[derive(Debug, clap::Args)]
pub struct VerifyArgs {
    #[command(flatten)]
    pub index: IndexDir,
    #[command(flatten)]
    pub output: Output,
}

/// Runs `vlloc verify`.
pub fn run(args: VerifyArgs) -> Result<()> {
    let report = verify(&args.index.dir)?;
    let mut out = std::io::stdout().lock();
    if args.output.json {
        serde_json::to_writer(&mut out, &report)?;
        writeln!(out)?;
    } else {
        print_text(&mut out, &report)?;
    }
    if !report.ok() {
        // Exit status 1: the command ran, and what it checked is not sound.
        super::mark_partial();
    }
    Ok(())
}

fn print_text(out: &mut impl Write, report: &VerifyReport) -> Result<()> {
    for f in &report.findings {
        let severity = match f.severity {
            Severity::Problem => "problem",
            Severity::Warning => "warning",
        };
        writeln!(
            out,
            "{severity}  {}: {} [{}]",
            f.file.display(),
            f.message,
            f.check.name()
        )?;
    }
    let live = report
        .live_generation
        .map_or("no live generation".to_string(), |g| {
            format!("live generation {g}")
        });
    let verdict = match (report.problems, report.warnings) {
        (0, 0) => "no problems".to_string(),
        (p, w) => format!("{} and {}", count(p, "problem"), count(w, "warning")),
    };
    writeln!(
        out,
        "{}: {live}; checked the catalog, {} ({} rows, {}) and {}: {verdict}",
        report.index.display(),
        count(report.segments, "segment"),
        report.rows,
        size(report.bytes),
        count(report.graphs, "HNSW graph"),
    )?;
    Ok(())
}

/// "812 B", "10.2 KiB", "19.6 MiB", "1.2 GiB".
fn size(bytes: u64) -> String {
    let mut value = bytes as f64;
    for unit in ["B", "KiB", "MiB"] {
        if value < 1024.0 {
            return if unit == "B" {
                format!("{bytes} B")
            } else {
                format!("{value:.1} {unit}")
            };
        }
        value /= 1024.0;
    }
    format!("{value:.1} GiB")
}

/// "1 problem", "2 problems".
fn count(n: usize, noun: &str) -> String {
    format!("{n} {noun}{}", if n == 1 { "" } else { "s" })
}
