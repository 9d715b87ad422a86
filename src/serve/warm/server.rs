//! `vlloc serve --warm`: the warm process behind `locate --warm`.
//!
//! It loads the index and its text model, binds a temporary name in the runtime directory,
//! makes it 0600 and renames it onto `<key>.sock` (so the socket never exists with looser
//! permissions, and a client sees the old file, none or the ready one). Each connection gets
//! a thread (at most [`MAX_CONNECTIONS`]; the peer must be this user, by `SO_PEERCRED`) and
//! may send a few requests, each read within [`READ_TIMEOUT`]. Locate (and embed: `vlloc
//! embed --text --warm`, with the locator's text encoder) computations run at most [`WORKERS`]
//! at once. Before each locate the live generation is read (as a one-shot
//! `locate` reads it) and the process checks it still answers as one would: a model file or
//! the calibration changed, or the index's catalog replaced, makes it answer
//! [`WarmReply::Stale`] and exit.
//!
//! A watchdog exits the process after `idle` without a locate request (none in flight), or
//! as soon as the socket path no longer names its socket (removed, or replaced by another
//! process: nobody can reach this one any more). On exit the socket file is removed if it is
//! still its own.
use std::os::unix::fs::PermissionsExt;
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};

use super::frame;
use super::runtime::{self, Paths};
use crate::serve::live::Live;
use crate::serve::slots::{Held, Slots};
use vlloc::conversation::calibration::CALIBRATION_FILE;
use vlloc::model::identity::stat_signature;
use vlloc::store::index_dir::CATALOG_FILE;
use vlloc::wire::{
    LocateJson, MAX_WARM_EMBED, TimingsJson, WarmEmbedding, WarmIdentity, WarmLocated, WarmOp,
    WarmReply, WarmRequest, WarmStatus,
};

/// Connections served at once; more are closed unanswered (their clients answer in-process).
pub const MAX_CONNECTIONS: usize = 32;
/// Requests one connection may send.
const MAX_REQUESTS: usize = 8;
/// How long a connection may take to send a request, or to take an answer.
pub const READ_TIMEOUT: Duration = Duration::from_secs(10);
/// Locate computations at once.
const WORKERS: usize = 4;
/// How often the watchdog looks at the idle time and the socket file.
const WATCH_EVERY: Duration = Duration::from_millis(100);

/// What `vlloc serve --warm` is asked to do.
pub struct Options<'a> {
    /// The index directory.
    pub index: &'a Path,
    /// The model (None: the index's).
    pub model: Option<&'a Path>,
    /// Encoder threads.
    pub threads: usize,
    /// Exit after this long without a locate request.
    pub idle: Duration,
    /// The most text vectors kept ([`vlloc::model::text_cache`]).
    pub text_cache: usize,
}

/// What must not change under a warm process for its answers to stay a one-shot `locate`'s.
struct Freshness {
    /// The index's catalog file (a new index made in the same place is another file).
    catalog: PathBuf,
    catalog_id: Option<(u64, u64)>,
    /// The model directory answering and the signature of its files (and calibration).
    model_dir: PathBuf,
    model_signature: String,
    /// `--model` was given (else the index's recorded model is used, and must stay it).
    explicit_model: bool,
}

fn model_signature(dir: &Path) -> String {
    let calibration = std::fs::metadata(dir.join(CALIBRATION_FILE))
        .ok()
        .map(|m| (m.len(), m.modified().ok()));
    format!("{:?} {calibration:?}", stat_signature(dir).ok())
}

impl Freshness {
    /// Why the process can no longer answer as `locate` would, if it cannot.
    fn stale(&self, locator: &vlloc::locate::Locator) -> Option<String> {
        if runtime::file_id(&self.catalog) != self.catalog_id {
            return Some(format!(
                "{} was replaced (a new index in the same directory)",
                self.catalog.display()
            ));
        }
        if !self.explicit_model {
            let recorded = locator.snapshot.model_location.as_ref().map(|l| &l.path);
            if recorded.is_some_and(|p| Path::new(p) != self.model_dir) {
                return Some("the index now records another model directory".into());
            }
        }
        if model_signature(&self.model_dir) != self.model_signature {
            return Some(format!(
                "the model's files in {} changed",
                self.model_dir.display()
            ));
        }
        None
    }
}

struct Warm {
    live: Live,
    identity: WarmIdentity,
    fresh: Freshness,
    socket: PathBuf,
    /// The socket file as bound (removed on exit only if the path still names it).
    socket_id: Option<(u64, u64)>,
    started: Instant,
    idle: Duration,
    last_request: Mutex<Instant>,
    /// Locate requests in flight (the process does not idle out under one).
    in_flight: AtomicUsize,
    connections: AtomicUsize,
    answered: AtomicU64,
    compute: Slots,
}

impl Warm {
    /// Removes the socket file if it is still this process's, and exits.
    fn exit(&self, why: &str) -> ! {
        if runtime::file_id(&self.socket) == self.socket_id {
            let _ = std::fs::remove_file(&self.socket);
        }
        eprintln!("vlloc warm: exiting: {why}");
        std::process::exit(0)
    }

    fn idle_left(&self) -> Duration {
        let last = *self.last_request.lock().unwrap_or_else(|p| p.into_inner());
        self.idle.saturating_sub(last.elapsed())
    }

    /// Runs `work` when fewer than [`WORKERS`] computations run.
    fn computing<T>(&self, work: impl FnOnce() -> T) -> T {
        self.compute.run(work)
    }

    fn status(&self) -> WarmStatus {
        let locator = self.live.current();
        WarmStatus {
            identity: self.identity.clone(),
            pid: std::process::id(),
            generation: locator.snapshot.generation,
            text_cache: locator.text_cache_stats(),
            uptime_s: self.started.elapsed().as_secs_f64(),
            idle_timeout_s: self.idle.as_secs(),
            idle_left_s: self.idle_left().as_secs_f64(),
            answered: self.answered.load(Ordering::Relaxed),
        }
    }

    fn locate(&self, wire: vlloc::wire::WarmLocate) -> WarmReply {
        let started = Instant::now();
        let (request, approx) = match super::from_wire(wire) {
            Ok(r) => r,
            Err(e) => return WarmReply::Error(e),
        };
        let locator = self.live.current();
        if let Some(why) = self.fresh.stale(&locator) {
            return WarmReply::Stale(why);
        }
        if let Some(scan) = &request.scan
            && !locator.snapshot.scans.contains_key(scan)
        {
            return WarmReply::Error(format!("scan {scan} is not in the index"));
        }
        let locator = locator.with_approx(approx);
        match self.computing(|| locator.locate(&request)) {
            Ok(result) => {
                self.answered.fetch_add(1, Ordering::Relaxed);
                WarmReply::Located(Box::new(WarmLocated {
                    locate: LocateJson::new(&request, &result),
                    generation: result.generation,
                    warnings: result.warnings.clone(),
                    views_without_vectors: result.views_without_vectors,
                    timings: TimingsJson {
                        stages: result.timings,
                        total_ms: started.elapsed().as_secs_f64() * 1e3,
                    },
                }))
            }
            Err(e) => WarmReply::Error(e.to_string()),
        }
    }

    fn embed(&self, texts: Vec<String>) -> WarmReply {
        if texts.len() > MAX_WARM_EMBED {
            return WarmReply::Error(format!("at most {MAX_WARM_EMBED} descriptions a request"));
        }
        let locator = self.live.current();
        if let Some(why) = self.fresh.stale(&locator) {
            return WarmReply::Stale(why);
        }
        let encoder = locator.encoder();
        let context = encoder.tokenizer().context_length();
        match self.computing(|| encoder.encode_texts(&texts)) {
            Ok((tokens, embeddings)) => {
                self.answered.fetch_add(1, Ordering::Relaxed);
                WarmReply::Embedded(
                    tokens
                        .into_iter()
                        .zip(embeddings.rows())
                        .map(|(t, e)| WarmEmbedding {
                            token_ids: t.ids,
                            truncated: t.truncated,
                            untruncated_len: t.untruncated_len,
                            context,
                            embedding: e.to_vec(),
                        })
                        .collect(),
                )
            }
            Err(e) => WarmReply::Error(e.to_string()),
        }
    }

    /// Answers the requests of one connection.
    fn serve(&self, mut stream: UnixStream) {
        match runtime::peer(&stream) {
            Ok((uid, _)) if uid == runtime::uid() => {}
            _ => return,
        }
        let _ = stream.set_read_timeout(Some(READ_TIMEOUT));
        let _ = stream.set_write_timeout(Some(READ_TIMEOUT));
        let identity = serde_json::to_value(&self.identity).expect("an identity is JSON");
        for _ in 0..MAX_REQUESTS {
            let value: serde_json::Value = match frame::read(&mut stream, frame::MAX_REQUEST) {
                Ok(Some(v)) => v,
                Ok(None) => return,
                Err(e) => {
                    let _ = frame::write(&mut stream, &WarmReply::Error(e.to_string()));
                    return;
                }
            };
            // The identity first, as JSON: a client of another build is told so even when
            // this build cannot read the rest of its request (a new field, a new op), and
            // replaces this process instead of answering every call in-process.
            if let Some(expected) = value.get("expect")
                && *expected != identity
            {
                let _ = frame::write(&mut stream, &WarmReply::Mismatch(self.identity.clone()));
                continue;
            }
            let request: WarmRequest = match serde_json::from_value(value) {
                Ok(r) => r,
                Err(e) => {
                    let _ = frame::write(&mut stream, &WarmReply::Error(e.to_string()));
                    return;
                }
            };
            let reply = match request.op {
                WarmOp::Status => WarmReply::Status(self.status()),
                WarmOp::Stop => {
                    let _ = frame::write(&mut stream, &WarmReply::Stopping);
                    self.exit("asked to stop");
                }
                op @ (WarmOp::Locate(_) | WarmOp::Embed(_)) => {
                    let busy = Held::take(&self.in_flight);
                    *self.last_request.lock().unwrap_or_else(|p| p.into_inner()) = Instant::now();
                    let reply = match op {
                        WarmOp::Locate(wire) => self.locate(wire),
                        WarmOp::Embed(texts) => self.embed(texts),
                        _ => unreachable!("matched above"),
                    };
                    *self.last_request.lock().unwrap_or_else(|p| p.into_inner()) = Instant::now();
                    drop(busy);
                    if let WarmReply::Stale(why) = &reply {
                        let _ = frame::write(&mut stream, &reply);
                        self.exit(&format!("stale: {why}"));
                    }
                    reply
                }
            };
            if frame::write(&mut stream, &reply).is_err() {
                return;
            }
        }
    }

    /// Exits when idle, or when the socket path no longer names this process's socket.
    fn watch(&self) -> ! {
        loop {
            std::thread::sleep(WATCH_EVERY);
            if runtime::file_id(&self.socket) != self.socket_id {
                eprintln!(
                    "vlloc warm: exiting: {} is gone or another's",
                    self.socket.display()
                );
                std::process::exit(0);
            }
            if self.in_flight.load(Ordering::SeqCst) == 0 && self.idle_left().is_zero() {
                self.exit(&format!("idle for {} s", self.idle.as_secs()));
            }
        }
    }
}

/// Runs the warm process until it exits (idle, stopped, stale, its socket gone). `ready` is
/// called with the socket's path once it answers.
pub fn run(options: Options, ready: impl FnOnce(&Path)) -> Result<()> {
    let index = std::fs::canonicalize(options.index)
        .with_context(|| format!("--index {}: cannot open", options.index.display()))?;
    let model = options
        .model
        .map(|m| {
            std::fs::canonicalize(m)
                .with_context(|| format!("--model {}: cannot open", m.display()))
        })
        .transpose()?;
    let dir = runtime::runtime_dir().map_err(|e| anyhow::anyhow!("runtime directory: {e}"))?;
    let paths = Paths::new(&dir, &index, model.as_deref()).map_err(anyhow::Error::msg)?;
    let build = super::build().context("cannot read the vlloc executable's metadata")?;
    let identity = super::identity(build, &index, model.as_deref());

    let catalog = index.join(CATALOG_FILE);
    let catalog_id = runtime::file_id(&catalog);
    let live = Live::open(
        &index,
        model.as_deref(),
        options.threads,
        options.text_cache,
        Duration::ZERO,
        "vlloc warm",
    )?;
    let locator = live.current();
    let model_dir = match (&model, &locator.snapshot.model_location) {
        (Some(m), _) => m.clone(),
        (None, Some(loc)) => PathBuf::from(&loc.path),
        (None, None) => bail!("{}: the index records no model directory", index.display()),
    };
    let fresh = Freshness {
        catalog,
        catalog_id,
        model_signature: model_signature(&model_dir),
        model_dir,
        explicit_model: model.is_some(),
    };

    let listener = bind(&paths)?;
    let warm = Arc::new(Warm {
        live,
        identity,
        fresh,
        socket_id: runtime::file_id(&paths.socket),
        socket: paths.socket.clone(),
        started: Instant::now(),
        idle: options.idle,
        last_request: Mutex::new(Instant::now()),
        in_flight: AtomicUsize::new(0),
        connections: AtomicUsize::new(0),
        answered: AtomicU64::new(0),
        compute: Slots::new(WORKERS),
    });
    eprintln!(
        "vlloc warm: pid {} answering for {} (generation {}) on {}, exits after {} s idle",
        std::process::id(),
        index.display(),
        locator.snapshot.generation,
        paths.socket.display(),
        options.idle.as_secs()
    );
    drop(locator);
    ready(&paths.socket);
    {
        let warm = Arc::clone(&warm);
        std::thread::spawn(move || warm.watch());
    }
    for stream in listener.incoming() {
        let Ok(stream) = stream else { continue };
        if warm.connections.fetch_add(1, Ordering::SeqCst) >= MAX_CONNECTIONS {
            warm.connections.fetch_sub(1, Ordering::SeqCst);
            continue;
        }
        let warm = Arc::clone(&warm);
        std::thread::spawn(move || {
            let _open = Held::taken(&warm.connections);
            warm.serve(stream);
        });
    }
    Ok(())
}

/// Binds the socket: a temporary name, mode 0600, then renamed onto the socket's path unless
/// another process already answers there.
fn bind(paths: &Paths) -> Result<UnixListener> {
    let tmp = paths
        .socket
        .with_extension(format!("{}.tmp", std::process::id()));
    let _ = std::fs::remove_file(&tmp);
    let listener =
        UnixListener::bind(&tmp).with_context(|| format!("cannot listen on {}", tmp.display()))?;
    let placed =
        std::fs::set_permissions(&tmp, std::fs::Permissions::from_mode(0o600)).and_then(|()| {
            if UnixStream::connect(&paths.socket).is_ok() {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::AddrInUse,
                    "a warm process already answers there (`vlloc serve --status`)",
                ));
            }
            std::fs::rename(&tmp, &paths.socket)
        });
    if let Err(e) = placed {
        let _ = std::fs::remove_file(&tmp);
        return Err(e).with_context(|| format!("cannot listen on {}", paths.socket.display()));
    }
    Ok(listener)
}
