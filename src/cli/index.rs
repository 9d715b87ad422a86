//! `vlloc index`: encode the panoramas of one or many scans into an index generation, or
//! (`--bundle`, `--shard`) one shard's scans into a bundle for `vlloc merge`.
use std::io::{IsTerminal, Write};
use std::path::PathBuf;

use anyhow::{Result, bail};
use indicatif::{ProgressBar, ProgressStyle};

use super::args::{IndexDir, ModelChoice, Output, Threads, batch_size};
use vlloc::dataset::Dataset;
use vlloc::index::{self, IndexOptions, Progress, Quiet, ViewMode};
use vlloc::model::{Device, bundled};
use vlloc::store::vectors::Dtype;

/// Arguments of `vlloc index`.
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("which").required(true).args(["scans", "all"])))]
pub struct IndexArgs {
    /// Dataset directory (connectivity/ and per-scan folders with panoramas).
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
    /// Scans to index, comma-separated.
    #[arg(long, value_name = "S1,S2", value_delimiter = ',')]
    pub scans: Vec<String>,
    /// Index every scan of the dataset.
    #[arg(long)]
    pub all: bool,
    #[command(flatten)]
    pub model: ModelChoice,
    #[command(flatten)]
    pub index: IndexDir,
    /// Write a bundle to DIR instead of committing to an index: the segments and a manifest,
    /// written last, for `vlloc merge` to commit. A rerun into DIR resumes an unfinished
    /// bundle, does nothing if DIR holds this finished job, and refuses another job's.
    #[arg(long, value_name = "DIR", conflicts_with = "index")]
    pub bundle: Option<PathBuf>,
    /// Index only shard I (0-based) of N: the scans whose sha256(id) % N is I (first 8 bytes,
    /// big-endian), among --scans or --all. Needs --bundle.
    #[arg(long, value_name = "I/N", requires = "bundle", value_parser = index::shard::parse_shard)]
    pub shard: Option<index::shard::Shard>,
    /// Views per ONNX Runtime batch (1 to 1024).
    #[arg(long, value_name = "N", default_value_t = 8, value_parser = batch_size)]
    pub batch: usize,
    /// How a panorama becomes model input: pano (centre crop, the paper's), squash, or
    /// crops[:K[:FOV]] (K perspective views, pooled at query time). Default: the model's
    /// `view_mode` file (the mode it was trained on), else pano.
    #[arg(long, value_name = "MODE")]
    pub view_mode: Option<ViewMode>,
    /// Storage type of the vectors: f32 or f16.
    #[arg(long, value_name = "DTYPE", default_value_t = Dtype::F32)]
    pub dtype: Dtype,
    /// Fail on any bad panorama, keeping the previous generation.
    #[arg(long)]
    pub strict: bool,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
    #[command(flatten)]
    pub output: Output,
    #[command(flatten)]
    pub threads: Threads,
    /// Where the vision tower runs: cpu, or cuda[:N] (ONNX Runtime's CUDA execution provider:
    /// `make ort-gpu`, the CUDA libraries and a GPU; a missing one is an error, never a silent
    /// fallback to the CPU).
    #[arg(long, value_name = "DEVICE", default_value_t = Device::Cpu)]
    pub device: Device,
    /// Image decoding threads (default: all cores).
    #[arg(long, value_name = "N", hide = true)]
    pub workers: Option<usize>,
}

struct Bar(ProgressBar);

impl Progress for Bar {
    fn start(&self, views: usize) {
        self.0.set_length(views as u64);
    }
    fn scan(&self, scan: &str) {
        self.0.set_message(scan.to_string());
    }
    fn advance(&self, n: usize, _encoded: bool) {
        self.0.inc(n as u64);
    }
}

/// Runs `vlloc index`.
pub fn run(args: IndexArgs) -> Result<()> {
    let scans = if args.all {
        Dataset::open(&args.data)?.scan_ids()?
    } else {
        // `--scans A,A` is scan A: written twice, its second segment would replace the first
        // under the same name, then fail the commit.
        let mut seen = std::collections::HashSet::new();
        let mut scans = args.scans.clone();
        scans.retain(|s| seen.insert(s.clone()));
        scans
    };
    if scans.is_empty() {
        bail!("{}: no scans to index", args.data.display());
    }
    let model = args.model.resolve()?;
    let view_mode = match args.view_mode {
        Some(mode) => mode,
        None => match bundled::recommended_view_mode(&model)? {
            Some(line) => line.parse().map_err(|e| {
                anyhow::anyhow!("{}: {e}", model.join(bundled::VIEW_MODE_FILE).display())
            })?,
            None => ViewMode::Pano,
        },
    };
    let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
    let options = IndexOptions {
        data: args.data.clone(),
        scans,
        index: args.index.dir.clone(),
        model,
        batch: args.batch.max(1),
        view_mode,
        dtype: args.dtype,
        strict: args.strict,
        threads: args.threads.get(),
        workers: args.workers.unwrap_or(cores),
        device: args.device,
    };
    let show_bar = !args.quiet && !args.output.json && std::io::stderr().is_terminal();
    let bar = show_bar.then(|| {
        ProgressBar::new(0).with_style(
            ProgressStyle::with_template(
                "{msg:12} {wide_bar} {pos}/{len} views  {per_sec}  ETA {eta}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        )
    });
    let progress: &dyn Progress = match &bar {
        Some(bar) => &Bar(bar.clone()),
        None => &Quiet,
    };
    if let Some(bundle) = &args.bundle {
        let result = index::shard::run(&options, bundle, args.shard, progress);
        if let Some(bar) = &bar {
            bar.finish_and_clear();
        }
        return print_bundle(&result?, args.output.json);
    }
    let result = index::run(&options, progress);
    if let Some(bar) = &bar {
        bar.finish_and_clear();
    }
    let summary = result?;
    print_summary(
        &summary,
        &summary.warnings,
        &summary.counts.failures,
        args.output.json,
        || {
            format!(
                "generation {}: {} scans, {}; {} question phrases encoded; in {:.1} s ({:.1} views/s)",
                summary.generation,
                summary.scans,
                summary.counts.describe(),
                summary.phrases,
                summary.seconds,
                summary.views_per_second
            )
        },
    )
}

/// Prints what an indexing command did: its warnings (stderr), the summary as JSON or as
/// the line `text` makes, and the views without a vector (which mark the run partial).
pub(super) fn print_summary<S: serde::Serialize>(
    summary: &S,
    warnings: &[String],
    failures: &[vlloc::store::index_dir::Failure],
    json: bool,
    text: impl FnOnce() -> String,
) -> Result<()> {
    for warning in warnings {
        eprintln!("vlloc: warning: {warning}");
    }
    let mut out = std::io::stdout().lock();
    if json {
        serde_json::to_writer(&mut out, summary)?;
    } else {
        out.write_all(text().as_bytes())?;
    }
    writeln!(out)?;
    print_failures(failures);
    Ok(())
}

/// Prints what `vlloc index --bundle` did.
fn print_bundle(summary: &index::shard::BundleSummary, json: bool) -> Result<()> {
    let counts = &summary.counts;
    print_summary(summary, &summary.warnings, &counts.failures, json, || {
        if summary.already_complete {
            return format!(
                "bundle {}: already complete ({} scans, {} views; images unchanged), nothing written",
                summary.bundle.display(),
                summary.scans,
                counts.views
            );
        }
        let shard = summary
            .shard
            .map_or(String::new(), |s| format!(" (shard {s})"));
        format!(
            "bundle {}{shard}: {} scans ({} resumed), {} in {:.1} s ({:.1} views/s)",
            summary.bundle.display(),
            summary.scans,
            summary.resumed,
            counts.describe(),
            summary.seconds,
            summary.views_per_second
        )
    })
}

/// Lists the views without a vector on stderr and marks the run partial (exit status 1).
pub(super) fn print_failures(failures: &[vlloc::store::index_dir::Failure]) {
    if !failures.is_empty() {
        super::mark_partial();
        eprintln!("vlloc: {} view(s) have no vector:", failures.len());
        for f in failures {
            eprintln!(
                "  {} {}  {}  {}",
                f.scan,
                f.view,
                f.path.as_deref().unwrap_or("-"),
                f.reason
            );
        }
    }
}
