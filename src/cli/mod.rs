//! Command-line interface: one file per subcommand, each with an `Args` struct and a `run`.
//!
//! Exit codes: 0 success, 1 partial success (e.g. some panoramas could not be indexed),
//! 2 error (printed with its full context chain). A closed pipe
//! (`vlloc info | head`) counts as success.
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};

use clap::{Parser, Subcommand};

mod args;
pub mod bench;
pub mod calibrate;
pub mod embed;
pub mod eval;
pub mod index;
pub mod info;
pub mod locate;
pub mod merge;
pub mod serve;
pub mod synth;
pub mod verify;

/// Find where a person is in a mapped building from what they say about it.
#[derive(Debug, Parser)]
#[command(name = "vlloc", version, about, propagate_version = true)]
pub struct Cli {
    /// The command to run.
    #[command(subcommand)]
    pub command: Command,
}

/// vlloc's subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Describe a dataset: views, edges, regions and connected components per scan.
    Info(info::InfoArgs),
    /// Print the CLIP embeddings of descriptions and images (L2-normalised).
    Embed(embed::EmbedArgs),
    /// Encode the panoramas of scans into an index (resumable, crash-safe).
    Index(index::IndexArgs),
    /// Commit bundles of `vlloc index --bundle` (the shards of one job) as one new generation.
    Merge(merge::MergeArgs),
    /// Rank a building's views by how well they match a description.
    Locate(locate::LocateArgs),
    /// The paper's metrics for a query file: random baseline and every rerank mode.
    Eval(eval::EvalArgs),
    /// Measure the speed of every stage on this machine.
    Bench(bench::BenchArgs),
    /// Answer locate requests over loopback HTTP, with the model and index kept warm.
    Serve(serve::ServeArgs),
    /// Write a synthetic dataset (Matterport layout, panoramas, queries.jsonl).
    Synth(synth::SynthArgs),
    /// Check an index: the catalog, every segment's checksum, the HNSW graphs (read-only).
    Verify(verify::VerifyArgs),
    /// Fit a model's conversation calibration (turn temperature, negation) on validation data.
    Calibrate(calibrate::CalibrateArgs),
}

static PARTIAL: AtomicBool = AtomicBool::new(false);

/// Records that the command did its job only in part (e.g. some panoramas failed): the
/// process then exits with status 1 instead of 0.
pub fn mark_partial() {
    PARTIAL.store(true, Ordering::Relaxed);
}

/// Parse the process arguments, run the command and turn its result into an exit code.
pub fn main() -> ExitCode {
    // A panic the library catches and reports as an error is not printed twice.
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if !vlloc::contained::is_catching() {
            default_hook(info);
        }
    }));
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Info(args) => info::run(args),
        Command::Embed(args) => embed::run(args),
        Command::Index(args) => index::run(args),
        Command::Locate(args) => locate::run(args),
        Command::Merge(args) => merge::run(args),
        Command::Serve(args) => serve::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Bench(args) => bench::run(args),
        Command::Synth(args) => synth::run(args),
        Command::Verify(args) => verify::run(args),
        Command::Calibrate(args) => calibrate::run(args),
    };
    match result {
        Ok(()) if PARTIAL.load(Ordering::Relaxed) => ExitCode::from(1),
        Ok(()) => ExitCode::SUCCESS,
        Err(err) if is_broken_pipe(&err) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("vlloc: error: {}", chain_text(&err));
            ExitCode::from(2)
        }
    }
}

/// The error and its causes joined by ": ", each said once: the library's errors already
/// put their cause's text in their own message (so that `to_string` alone is useful), and
/// printing the chain as well would say "No such file or directory" twice.
fn chain_text(err: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in err.chain() {
        let text = cause.to_string();
        if out.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

fn is_broken_pipe(err: &anyhow::Error) -> bool {
    err.chain().any(|cause| {
        cause
            .downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn an_error_chain_says_each_cause_once() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "No such file or directory");
        let err = anyhow::Error::new(vlloc::store::StoreError::Io {
            path: "/x/y".into(),
            source: io,
        })
        .context("cannot open the index");
        let text = chain_text(&err);
        assert_eq!(
            text.matches("No such file or directory").count(),
            1,
            "{text}"
        );
        assert!(text.starts_with("cannot open the index: /x/y"), "{text}");
    }

    #[test]
    fn cli_definition_is_consistent() {
        Cli::command().debug_assert();
    }
}
