//! `vlloc serve`: answer locate requests over loopback HTTP with the model kept warm.
use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Result;

use super::args::{IndexDir, IndexModel, Threads};

/// Arguments of `vlloc serve`.
#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    #[command(flatten)]
    pub index: IndexDir,
    /// Address to listen on (loopback unless --allow-remote; port 0 picks a free one).
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:7878")]
    pub listen: SocketAddr,
    /// Allow a --listen address other than loopback: anyone who can reach it can use the
    /// server (and the page), with no authentication.
    #[arg(long)]
    pub allow_remote: bool,
    /// The dataset the index was built from: the page shows its panoramas (thumbnails cached
    /// in INDEX/thumbnails/).
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
    #[command(flatten)]
    pub model: IndexModel,
    #[command(flatten)]
    pub threads: Threads,
    /// Locate requests computed at once (more connections are accepted and wait).
    #[arg(long, value_name = "N", default_value_t = 4, value_parser = super::args::thread_count)]
    pub workers: usize,
    /// Seconds a session (POST /sessions) may stay unused before it is forgotten (1 to
    /// 86400).
    #[arg(long, value_name = "SECS", default_value_t = crate::serve::SESSION_IDLE_S,
          value_parser = clap::value_parser!(u64).range(1..=86_400))]
    pub session_idle: u64,
    /// The most sessions kept at once (1 to 10000); a new one beyond evicts the session
    /// used longest ago. Each holds its turns' text vectors (at most 128 pieces).
    #[arg(long, value_name = "N", default_value_t = crate::serve::MAX_SESSIONS as u64,
          value_parser = clap::value_parser!(u64).range(1..=10_000))]
    pub max_sessions: u64,
}

/// Runs `vlloc serve`.
pub fn run(args: ServeArgs) -> Result<()> {
    let remote = !args.listen.ip().is_loopback();
    crate::serve::serve(
        crate::serve::Options {
            index: &args.index.dir,
            model: args.model.dir.as_deref(),
            data: args.data.as_deref(),
            listen: args.listen,
            allow_remote: args.allow_remote,
            threads: args.threads.get(),
            workers: args.workers,
            session_idle: std::time::Duration::from_secs(args.session_idle),
            max_sessions: args.max_sessions as usize,
        },
        |addr| {
            if remote {
                eprintln!(
                    "vlloc serve: warning: listening on {addr}, not loopback (--allow-remote): \
                     anyone who can reach this address can query the index and see its \
                     panoramas, without authentication"
                );
            }
            eprintln!(
                "vlloc serve: listening on http://{addr} (the page at /; POST /locate, POST /map, \
                 POST /sessions, GET /scans, GET /health)"
            );
        },
    )
}
