//! `vlloc serve`: answer locate requests over loopback HTTP with the model kept warm.
use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Result;

/// Arguments of `vlloc serve`.
#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// Index directory.
    #[arg(long, value_name = "DIR", default_value = "index")]
    pub index: PathBuf,
    /// Address to listen on (loopback only; port 0 picks a free one).
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:7878")]
    pub listen: SocketAddr,
    /// Model directory (default: the one the index was built with).
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    /// ONNX Runtime threads.
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Connections handled at once.
    #[arg(long, value_name = "N", default_value_t = 4)]
    pub workers: usize,
}

/// Runs `vlloc serve`.
pub fn run(args: ServeArgs) -> Result<()> {
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()));
    crate::serve::serve(
        &args.index,
        args.model.as_deref(),
        args.listen,
        threads,
        args.workers,
        |addr| {
            eprintln!("vlloc serve: listening on http://{addr} (POST /locate, GET /health)");
        },
    )
}
