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
//! 404, other paths 404, other methods 405.
use std::io::Read;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use tiny_http::{Header, Method, Request, Response, Server};

use vlloc::locate::{LocateError, LocateRequest, Locator};
use vlloc::rerank::RerankMode;
use vlloc::search::Pooling;
use vlloc::store::index_dir::IndexReader;
use vlloc::wire::{Answer, ErrorJson, LocateBody, LocateJson, TimingsJson};

/// Largest request body accepted, bytes.
pub const MAX_BODY: usize = 64 * 1024;
/// Longest description accepted, characters.
pub const MAX_TEXT: usize = 4096;

struct State {
    index: PathBuf,
    reader: Mutex<IndexReader>,
    locator: RwLock<Locator>,
    last_check: Mutex<Instant>,
    /// The generation whose warnings (e.g. no HNSW graph) were last logged.
    warned: Mutex<Option<i64>>,
}

impl State {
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

fn json_response(status: u16, body: String) -> Response<std::io::Cursor<Vec<u8>>> {
    let header =
        Header::from_bytes(&b"Content-Type"[..], &b"application/json"[..]).expect("static header");
    Response::from_string(body)
        .with_status_code(status)
        .with_header(header)
}

fn error_body(message: &str) -> String {
    serde_json::to_string(&ErrorJson {
        error: message.to_string(),
    })
    .unwrap_or_default()
}

fn handle_locate(state: &State, request: &mut Request) -> Result<String, Failure> {
    let started = Instant::now();
    if request.body_length().is_some_and(|n| n > MAX_BODY) {
        return Err(Failure(413, format!("request body over {MAX_BODY} bytes")));
    }
    let mut body = Vec::new();
    request
        .as_reader()
        .take(MAX_BODY as u64 + 1)
        .read_to_end(&mut body)
        .map_err(|e| Failure(400, format!("cannot read the request body: {e}")))?;
    if body.len() > MAX_BODY {
        return Err(Failure(413, format!("request body over {MAX_BODY} bytes")));
    }
    let body: LocateBody =
        serde_json::from_slice(&body).map_err(|e| Failure(400, format!("invalid request: {e}")))?;
    if body.text.chars().count() > MAX_TEXT {
        return Err(Failure(413, format!("text over {MAX_TEXT} characters")));
    }
    let rerank: RerankMode = match &body.rerank {
        None => RerankMode::None,
        Some(r) => r
            .parse()
            .map_err(|e| Failure(400, format!("rerank: {e}")))?,
    };
    let locator = state.locator().with_approx(body.approx.unwrap_or(false));
    if let Some(scan) = &body.scan
        && !locator.snapshot.scans.contains_key(scan)
    {
        return Err(Failure(404, format!("scan {scan} is not in the index")));
    }
    let req = LocateRequest {
        text: body.text,
        scan: body.scan,
        top: body.top.unwrap_or(5),
        rerank,
        temperature: body.temperature.unwrap_or(1.0),
        pooling: Pooling::Max,
    };
    let result = locator.locate(&req).map_err(|e| match e {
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

fn handle(state: &State, mut request: Request) {
    let path = request.url().split('?').next().unwrap_or("").to_string();
    let outcome = match (request.method(), path.as_str()) {
        (Method::Post, "/locate") => handle_locate(state, &mut request),
        (Method::Get, "/health") => {
            let l = state.locator();
            Ok(serde_json::json!({ "status": "ok", "generation": l.snapshot.generation, "scans": l.snapshot.scans.len() }).to_string())
        }
        (_, "/locate" | "/health") => Err(Failure(
            405,
            format!("{} is not allowed on {path}", request.method()),
        )),
        _ => Err(Failure(
            404,
            format!("no endpoint {path}: use POST /locate or GET /health"),
        )),
    };
    let response = match outcome {
        Ok(body) => json_response(200, body),
        Err(Failure(status, message)) => json_response(status, error_body(&message)),
    };
    let _ = request.respond(response);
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
    let server =
        Server::http(listen).map_err(|e| anyhow::anyhow!("cannot listen on {listen}: {e}"))?;
    let bound = server.server_addr().to_ip().unwrap_or(listen);
    let state = Arc::new(State {
        index: index.to_path_buf(),
        reader: Mutex::new(reader),
        locator: RwLock::new(locator),
        last_check: Mutex::new(Instant::now()),
        warned: Mutex::new(None),
    });
    let server = Arc::new(server);
    ready(bound);
    std::thread::scope(|s| {
        for _ in 0..workers.max(1) {
            let (server, state) = (Arc::clone(&server), Arc::clone(&state));
            s.spawn(move || {
                while let Ok(request) = server.recv() {
                    handle(&state, request);
                }
            });
        }
    });
    Ok(())
}
