//! `vlloc merge`: commit the bundles of `vlloc index --bundle` as one new index generation.
use std::path::PathBuf;

use anyhow::Result;

use super::args::{IndexDir, Output, Threads};
use vlloc::index::merge;

/// Arguments of `vlloc merge`.
#[derive(Debug, clap::Args)]
pub struct MergeArgs {
    #[command(flatten)]
    pub index: IndexDir,
    /// Bundle directories written by `vlloc index --bundle` (1 to 65,536). A scan in several
    /// bundles is taken once if its content is the same in each, else the merge is refused.
    #[arg(value_name = "BUNDLE", required = true)]
    pub bundles: Vec<PathBuf>,
    /// The model the bundles were encoded with: encode the merged buildings' question
    /// phrases with it and store them, as `vlloc index` does (without it, `locate
    /// --suggest` encodes them when it first asks about a building).
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    #[command(flatten)]
    pub threads: Threads,
    #[command(flatten)]
    pub output: Output,
}

/// Runs `vlloc merge`.
pub fn run(args: MergeArgs) -> Result<()> {
    let summary = merge::merge(
        &args.index.dir,
        &args.bundles,
        args.model.as_deref(),
        args.threads.get(),
    )?;
    super::index::print_summary(
        &summary,
        &summary.warnings,
        &summary.failures,
        args.output.json,
        || {
            format!(
                "generation {}: {} bundles, {} scans ({} deduplicated): {} segments written, {} kept from the live generation; {} views, {} failed; {} question phrases encoded; in {:.1} s (then {:.1} s for the HNSW graph)",
                summary.generation,
                summary.bundles,
                summary.scans,
                summary.deduplicated,
                summary.written,
                summary.reused,
                summary.views,
                summary.failed,
                summary.phrases,
                summary.seconds,
                summary.hnsw_seconds
            )
        },
    )
}
