//! `vlloc serve`: the query engine kept warm behind a loopback HTTP/JSON interface.
//!
//! The model and the index are loaded once; every request is answered from the current
//! snapshot, and a newer committed generation is picked up between requests (polled at most
//! every 250 ms), so a robot gets warm answers while `vlloc index` keeps adding buildings.
//!
//! Endpoints (JSON in and out):
//! - `POST /locate` `{"text", "scan"?, "top"?, "rerank"?, "temperature"?, "approx"?}` → the document
//!   of `vlloc locate --json`, plus `"generation"` and `"timings"` (milliseconds per stage).
//! - `GET /health` → `{"status": "ok", "generation", "scans"}`.
//!
//! Requests cannot name files: the index and model are fixed when the server starts.
//! Bodies over [`MAX_BODY`] bytes get 413, malformed or unknown fields 400, unknown scans
//! 404, other paths 404, other methods 405. Every request must name this server in its Host
//! header (421 otherwise: DNS rebinding), a POST must be `application/json` (415) from no
//! Origin or this server's own (403): a web page elsewhere cannot use the server through the
//! browser of the person running it. The connection-level bounds (head and body sizes,
//! timeouts, connections) are in [`http`].
use std::net::{SocketAddr, TcpListener};
use std::path::{Path, PathBuf};
use std::sync::{Condvar, Mutex, RwLock};
use std::time::{Duration, Instant};

mod http;

use http::{Limits, Request, Response, host_is_local, origin_is_local};

use vlloc::conversation::evidence::NegationMode;
use vlloc::locate::{LocateError, LocateRequest, Locator, check_turns};
use vlloc::rerank::RerankMode;
use vlloc::search::Pooling;
use vlloc::store::index_dir::IndexReader;
use vlloc::wire::{Answer, LocateBody, LocateJson, TimingsJson};

/// Largest request body accepted, bytes.
pub const MAX_BODY: usize = 64 * 1024;
/// Longest description accepted, characters (the tokenizer's own bound, checked before any
/// work so that the answer is 413).
pub const MAX_TEXT: usize = vlloc::model::tokenize::MAX_TEXT_CHARS;

struct State {
    index: PathBuf,
    reader: Mutex<IndexReader>,
    locator: RwLock<Locator>,
    last_check: Mutex<Instant>,
    /// The generation whose warnings (e.g. no HNSW graph) were last logged.
    warned: Mutex<Option<i64>>,
    /// Locate computations that may run at once (`--workers`), and how many run now.
    compute: (Mutex<usize>, Condvar),
    workers: usize,
}

impl State {
    /// Runs `work` when fewer than `workers` computations are running (connections beyond
    /// that wait here, not on the CPU).
    fn computing<T>(&self, work: impl FnOnce() -> T) -> T {
        let (count, freed) = &self.compute;
        let mut running = count.lock().unwrap_or_else(|p| p.into_inner());
        while *running >= self.workers {
            running = freed.wait(running).unwrap_or_else(|p| p.into_inner());
        }
        *running += 1;
        drop(running);
        /// Gives the slot back even if `work` panics.
        struct Slot<'a>(&'a (Mutex<usize>, Condvar));
        impl Drop for Slot<'_> {
            fn drop(&mut self) {
                *self.0.0.lock().unwrap_or_else(|p| p.into_inner()) -= 1;
                self.0.1.notify_one();
            }
        }
        let _slot = Slot(&self.compute);
        work()
    }

    /// The current locator, reloading the snapshot if a newer generation was committed.
    fn locator(&self) -> Locator {
        let due = {
            let mut last = self.last_check.lock().unwrap_or_else(|p| p.into_inner());
            let due = last.elapsed() >= Duration::from_millis(250);
            if due {
                *last = Instant::now();
            }
            due
        };
        if due {
            let current = self
                .locator
                .read()
                .unwrap_or_else(|p| p.into_inner())
                .snapshot
                .generation;
            let reader = self.reader.lock().unwrap_or_else(|p| p.into_inner());
            if let Ok(Some(live)) = reader.live_generation()
                && live != current
            {
                match reader.snapshot(None) {
                    Ok(snapshot) => {
                        let mut guard = self.locator.write().unwrap_or_else(|p| p.into_inner());
                        let next = guard.with_snapshot(snapshot);
                        eprintln!(
                            "vlloc serve: now answering from generation {} of {}",
                            next.snapshot.generation,
                            self.index.display()
                        );
                        *guard = next;
                    }
                    Err(e) => eprintln!(
                        "vlloc serve: keeping generation {current}: cannot read generation {live}: {e}"
                    ),
                }
            }
        }
        self.locator
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }
}

/// A served error: HTTP status and message.
struct Failure(u16, String);

/// Reads a `POST /locate` body: the request (its text or turns taken out), the turns and the
/// rerank mode, or the refusal.
fn parse_locate_body(body: &[u8]) -> Result<(LocateBody, Vec<String>, RerankMode), Failure> {
    let mut body: LocateBody =
        serde_json::from_slice(body).map_err(|e| Failure(400, format!("invalid request: {e}")))?;
    let turns = match (body.text.take(), body.turns.take()) {
        (Some(text), None) => vec![text],
        (None, Some(turns)) => turns,
        _ => {
            return Err(Failure(
                400,
                "give exactly one of \"text\" and \"turns\"".into(),
            ));
        }
    };
    // The engine's own rules (some turns, not too many, none blank), before any work.
    check_turns(&turns).map_err(|e| Failure(400, e.to_string()))?;
    if turns.iter().any(|t| t.chars().count() > MAX_TEXT) {
        return Err(Failure(413, format!("text over {MAX_TEXT} characters")));
    }
    let rerank: RerankMode = match &body.rerank {
        None => RerankMode::None,
        Some(r) => r
            .parse()
            .map_err(|e| Failure(400, format!("rerank: {e}")))?,
    };
    Ok((body, turns, rerank))
}

fn handle_locate(state: &State, body: &[u8]) -> Result<String, Failure> {
    let started = Instant::now();
    let (body, turns, rerank) = parse_locate_body(body)?;
    let locator = state.locator().with_approx(body.approx.unwrap_or(false));
    if let Some(scan) = &body.scan
        && !locator.snapshot.scans.contains_key(scan)
    {
        return Err(Failure(404, format!("scan {scan} is not in the index")));
    }
    let req = LocateRequest {
        turns,
        scan: body.scan,
        top: body.top.unwrap_or(5),
        rerank,
        temperature: body.temperature.unwrap_or(1.0),
        pooling: Pooling::Max,
        negation: NegationMode::Read,
    };
    let result = state
        .computing(|| locator.locate(&req))
        .map_err(|e| match e {
            LocateError::Invalid(m) => Failure(400, m),
            LocateError::Rerank(e) => Failure(400, e.to_string()),
            other => Failure(500, other.to_string()),
        })?;
    if !result.warnings.is_empty() {
        let mut warned = state.warned.lock().unwrap_or_else(|p| p.into_inner());
        if *warned != Some(result.generation) {
            *warned = Some(result.generation);
            for w in &result.warnings {
                eprintln!("vlloc serve: warning: {w}");
            }
        }
    }
    let answer = Answer {
        locate: LocateJson::new(&req, &result),
        generation: result.generation,
        timings: TimingsJson {
            stages: result.timings,
            total_ms: started.elapsed().as_secs_f64() * 1e3,
        },
    };
    serde_json::to_string(&answer).map_err(|e| Failure(500, e.to_string()))
}

fn handle(state: &State, addr: SocketAddr, request: &Request) -> Response {
    let path = request.path.as_str();
    let outcome = if !host_is_local(request.header("host"), addr) {
        Err(Failure(
            421,
            format!(
                "Host {:?} is not this server: use http://{addr}",
                request.header("host").unwrap_or_default()
            ),
        ))
    } else {
        match (request.method.as_str(), path) {
            ("POST", "/locate") => {
                post_checks(request, addr).and_then(|()| handle_locate(state, &request.body))
            }
            ("GET", "/health") => {
                let l = state.locator();
                Ok(serde_json::json!({ "status": "ok", "generation": l.snapshot.generation, "scans": l.snapshot.scans.len() }).to_string())
            }
            (_, "/locate" | "/health") => Err(Failure(
                405,
                format!("{} is not allowed on {path}", request.method),
            )),
            _ => Err(Failure(
                404,
                format!("no endpoint {path}: use POST /locate or GET /health"),
            )),
        }
    };
    match outcome {
        Ok(body) => Response::json(200, body),
        Err(Failure(status, message)) => Response::error(status, &message),
    }
}

/// A POST comes from this server's pages or from a program (no Origin), and says it is JSON:
/// a form or a `text/plain` "simple request" from a page elsewhere is refused.
fn post_checks(request: &Request, addr: SocketAddr) -> Result<(), Failure> {
    if !origin_is_local(request.header("origin"), addr) {
        return Err(Failure(
            403,
            format!(
                "Origin {:?} may not post to this server",
                request.header("origin").unwrap_or_default()
            ),
        ));
    }
    let content_type = request.header("content-type").unwrap_or_default();
    let media = content_type.split(';').next().unwrap_or_default().trim();
    if !media.eq_ignore_ascii_case("application/json") {
        return Err(Failure(
            415,
            format!("Content-Type must be application/json, not {content_type:?}"),
        ));
    }
    Ok(())
}

/// Serves until the process is stopped. `ready` is called with the bound address once the
/// model and index are loaded and the socket listens.
pub fn serve(
    index: &Path,
    model: Option<&Path>,
    listen: SocketAddr,
    threads: usize,
    workers: usize,
    ready: impl FnOnce(SocketAddr),
) -> anyhow::Result<()> {
    if !listen.ip().is_loopback() {
        anyhow::bail!(
            "vlloc serve listens on loopback only (127.0.0.1 or ::1), not {}",
            listen.ip()
        );
    }
    let locator = Locator::open(index, None, model, threads)?;
    let reader = IndexReader::open(index)?;
    let listener =
        TcpListener::bind(listen).map_err(|e| anyhow::anyhow!("cannot listen on {listen}: {e}"))?;
    let bound = listener.local_addr().unwrap_or(listen);
    let state = State {
        index: index.to_path_buf(),
        reader: Mutex::new(reader),
        locator: RwLock::new(locator),
        last_check: Mutex::new(Instant::now()),
        warned: Mutex::new(None),
        compute: (Mutex::new(0), Condvar::new()),
        workers: workers.max(1),
    };
    let limits = Limits {
        max_body: MAX_BODY,
        ..Limits::default()
    };
    ready(bound);
    http::run(listener, limits, move |request| {
        handle(&state, bound, request)
    });
    Ok(())
}

/// The fuzz target of `POST /locate` bodies (the driver is `vlloc-fuzz`'s, docs/fuzzing.md).
#[cfg(test)]
mod fuzz {
    use super::*;
    use vlloc_fuzz::{Outcome, Settings, Target};

    const LOCATE_BODY: Target = Target {
        name: "locate_body",
        run: locate_body,
        tokens: &[
            b"{",
            b"}",
            b"[",
            b"]",
            b",",
            b":",
            b"\"",
            b"null",
            b"true",
            b"false",
            b"\"text\"",
            b"\"scan\"",
            b"\"top\"",
            b"\"rerank\"",
            b"\"temperature\"",
            b"\"approx\"",
            b"\"none\"",
            b"\"expected-distance\"",
            b"\"within:3\"",
            b"\"smooth:2\"",
            b"within:",
            b"smooth:",
            b"1e39",
            b"-0",
            b"18446744073709551616",
            b"\\u0000",
            b"\\ud800",
        ],
        max_len: MAX_BODY,
    };

    fn locate_body(data: &[u8]) -> Outcome {
        match parse_locate_body(data) {
            Ok((_, turns, rerank)) => {
                assert!((1..=vlloc::locate::MAX_TURNS).contains(&turns.len()));
                assert!(turns.iter().all(|t| t.chars().count() <= MAX_TEXT));
                // A mode parsed from the request reads back the same from its own name.
                let again: RerankMode = rerank.to_string().parse().expect("its own name parses");
                assert_eq!(again.to_string(), rerank.to_string());
                Ok(())
            }
            Err(Failure(status, message)) => {
                assert!(matches!(status, 400 | 413), "status {status}: {message}");
                Err(message)
            }
        }
    }

    #[test]
    fn fuzz_locate_body() {
        match vlloc_fuzz::fuzz(&LOCATE_BODY, &Settings::from_env()) {
            Ok(report) => eprintln!("{report}"),
            Err(crash) => panic!("{crash}"),
        }
    }
}
