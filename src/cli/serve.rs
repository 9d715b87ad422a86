//! `vlloc serve`: answer locate requests over loopback HTTP with the model kept warm; or,
//! with `--warm`, be the warm process of `locate --warm` for one index, and with `--status`
//! and `--stop` report on or stop that process.
use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::{Result, bail};

use crate::serve::warm::client::{self, Found, Target};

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
    /// The most text vectors kept between requests (by serve, or by the warm process with
    /// --warm, which `locate --warm` starts with this environment), so that a description
    /// asked again costs no encode (0 keeps none; at most 1048576; a 512-d vector is 2 KiB).
    #[arg(long, value_name = "ENTRIES", env = crate::serve::TEXT_CACHE_ENV, default_value_t = vlloc::model::text_cache::DEFAULT_TEXT_CACHE_ENTRIES as u64,
          value_parser = clap::value_parser!(u64).range(0..=vlloc::model::text_cache::MAX_TEXT_CACHE_ENTRIES as u64))]
    pub text_cache: u64,
    /// Be the warm process of `vlloc locate --warm` for --index (and --model): answer on a
    /// per-user Unix socket (mode 0600, in $VLLOC_RUNTIME_DIR, else $XDG_RUNTIME_DIR/vlloc,
    /// else /tmp/vlloc-UID) instead of HTTP, in the foreground, until --idle seconds pass
    /// without a request. `locate --warm` starts one by itself when none runs.
    #[arg(long, conflicts_with_all = ["listen", "allow_remote", "data", "status", "stop"])]
    pub warm: bool,
    /// With --warm: exit after this many seconds without a locate request (1 to 86400).
    #[arg(long, value_name = "SECS", requires = "warm", default_value_t = crate::serve::warm::IDLE_S,
          value_parser = clap::value_parser!(u64).range(1..=crate::serve::warm::MAX_IDLE_S))]
    pub idle: u64,
    /// Say whether a warm process (of `locate --warm`) runs for --index (and --model): its
    /// pid, generation and idle time left.
    #[arg(long, conflicts_with_all = ["listen", "allow_remote", "data", "stop"])]
    pub status: bool,
    /// Stop the warm process (of `locate --warm`) for --index (and --model), if one runs.
    #[arg(long, conflicts_with_all = ["listen", "allow_remote", "data"])]
    pub stop: bool,
}

/// Runs `vlloc serve`.
pub fn run(args: ServeArgs) -> Result<()> {
    if args.warm {
        return crate::serve::warm::server::run(
            crate::serve::warm::server::Options {
                index: &args.index.dir,
                model: args.model.dir.as_deref(),
                threads: args.threads.get(),
                idle: std::time::Duration::from_secs(args.idle),
                text_cache: args.text_cache as usize,
            },
            |_| {},
        );
    }
    if args.status || args.stop {
        return status_or_stop(&args);
    }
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
            text_cache: args.text_cache as usize,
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

/// `serve --status` and `serve --stop`.
fn status_or_stop(args: &ServeArgs) -> Result<()> {
    let target = Target::new(&args.index.dir, args.model.dir.as_deref())
        .map_err(|e| anyhow::anyhow!("no warm path: {e}"))?;
    let found = if args.stop {
        client::stop(&target)
    } else {
        client::status(&target)
    }
    .map_err(anyhow::Error::msg)?;
    let index = target.index.display();
    let socket = target.paths.socket.display();
    match found {
        Found::Running(s) if args.stop => {
            println!("stopped the warm process {} for {index}", s.pid);
        }
        Found::Running(s) => {
            let other = if s.identity.build != crate::serve::warm::build().unwrap_or_default() {
                " (another vlloc build: the next locate --warm replaces it)"
            } else {
                ""
            };
            let cache = s.text_cache.map_or(String::new(), |c| {
                format!(
                    ", text cache {} of {} ({} hits, {} misses)",
                    c.entries, c.capacity, c.hits, c.misses
                )
            });
            println!(
                "warm process for {index}: running, pid {}, generation {}, idle {:.0} s left of \
                 {} s, {} answered{cache}, up {:.0} s{other}\nsocket {socket}",
                s.pid, s.generation, s.idle_left_s, s.idle_timeout_s, s.answered, s.uptime_s
            );
        }
        Found::None => println!("no warm process for {index} (socket {socket})"),
        Found::Dead if args.stop => {
            println!("no warm process for {index} (removed its dead socket {socket})")
        }
        Found::Dead => println!("no warm process for {index} (a dead socket {socket})"),
        Found::Refused(why) => bail!("not using the warm socket: {why}"),
    }
    Ok(())
}
