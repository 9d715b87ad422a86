//! Command-line interface: one file per subcommand, each with an `Args` struct and a `run`.
//!
//! Exit codes: 0 success, 2 error (printed with its full context chain). A closed pipe
//! (`vlloc info | head`) counts as success.
use std::process::ExitCode;

use clap::{Parser, Subcommand};

pub mod embed;
pub mod index;
pub mod info;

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
}

/// Parse the process arguments, run the command and turn its result into an exit code.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Info(args) => info::run(args),
        Command::Embed(args) => embed::run(args),
        Command::Index(args) => index::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) if is_broken_pipe(&err) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("vlloc: error: {err:#}");
            ExitCode::from(2)
        }
    }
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
    fn cli_definition_is_consistent() {
        Cli::command().debug_assert();
    }
}
