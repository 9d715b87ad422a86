//! `vlloc serve`: answer locate requests over loopback HTTP with the model kept warm.
use std::net::SocketAddr;

use anyhow::Result;

use super::args::{IndexDir, IndexModel, Threads};

/// Arguments of `vlloc serve`.
#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    #[command(flatten)]
    pub index: IndexDir,
    /// Address to listen on (loopback only; port 0 picks a free one).
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:7878")]
    pub listen: SocketAddr,
    #[command(flatten)]
    pub model: IndexModel,
    #[command(flatten)]
    pub threads: Threads,
    /// Locate requests computed at once (more connections are accepted and wait).
    #[arg(long, value_name = "N", default_value_t = 4, value_parser = super::args::thread_count)]
    pub workers: usize,
}

/// Runs `vlloc serve`.
pub fn run(args: ServeArgs) -> Result<()> {
    crate::serve::serve(
        &args.index.dir,
        args.model.dir.as_deref(),
        args.listen,
        args.threads.get(),
        args.workers,
        |addr| {
            eprintln!("vlloc serve: listening on http://{addr} (POST /locate, GET /health)");
        },
    )
}
