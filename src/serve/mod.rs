//! `vlloc serve`: the query engine kept warm behind a loopback HTTP/JSON interface.
//!
//! The model and the index are loaded once; every request is answered from the current
//! snapshot, and a newer committed generation is picked up between requests (polled at most
//! every 250 ms), so a robot gets warm answers while `vlloc index` keeps adding buildings.
//!
//! Endpoints (JSON in and out):
//! - `POST /locate` `{"text" or "turns", "scan"?, "top"?, "rerank"?, "temperature"?, "approx"?,
//!   "suggest"?, "asked"?, "answers"?}` (`asked`: the category the last turn replies to;
//!   `answers`: `[{"category": "table", "yes": false}, ...]`, `locate --answer`'s structured
//!   answers) → the document of `vlloc locate --json`, plus `"generation"` and `"timings"`
//!   (milliseconds per stage).
//! - `GET /health` → `{"status": "ok", "generation", "scans", "sessions", "text_cache":
//!   {"entries", "capacity", "hits", "misses"}}` (the text vectors kept, `--text-cache`).
//! - `GET /` (and `/app.js`, `/app.css`, `/favicon.svg`): the page for people ([`page`]).
//! - `GET /scans` → the index's scans, for the page's picker.
//! - `POST /map` (the body of `/locate`, with a scan) → `{"scan", "svg", "distances",
//!   "order", "answer"}`: `locate --map`'s drawing, each result's graph distance to the best
//!   guess, the whole ranking, and `/locate`'s own answer (so a client locates once a turn).
//! - `GET /thumbnail/<scan>/<view>`, `GET /panorama/<scan>/<view>` → a JPEG of the view's
//!   panorama from `--data`, cached in the index directory ([`thumbs`]).
//! - `POST /sessions` `{"scan", "top"?, "rerank"?, "temperature"?, "suggest"?}` → 201 and the
//!   session's document `{"id", "scan", "top", "rerank", "temperature", "suggest", "turns",
//!   "asked", "asked_next", "idle_timeout_s", "answer"}`: a conversation the server keeps
//!   ([`vlloc::session::Conversation`]; `suggest` defaults to 3). `POST /sessions/{id}/turns`
//!   `{"text", "asked"?, "map"?}` → `/locate`'s document for every turn so far, encoding only
//!   the new one and reading it as the reply ("no", "yes") to the question about `asked` (a
//!   suggestion's category, at most [`MAX_CATEGORY_CHARS`] characters: the person answered
//!   the second suggestion) or, without it, to the one the last answer put first; with
//!   `"map": true`, `/map`'s document instead (the page's one request a turn);
//!   `GET /sessions/{id}` → the document, with the last answer; `DELETE /sessions/{id}` → 204.
//!   An unknown, deleted, evicted or expired id is 404; a 33rd turn 409; a session whose
//!   scan left the index 410. The table ([`sessions`]) forgets a session unused for
//!   `--session-idle` and keeps at most `--max-sessions` (a new one evicts the one used
//!   longest ago); ids are 128 random bits. A session's turns are serialised by its own
//!   lock, and each is answered from the current snapshot, so a session goes on over a new
//!   generation.
//!
//! Requests cannot name files: the index, model and dataset are fixed when the server starts,
//! and an image is asked for by scan and view id, looked up in the index.
//! Bodies over [`MAX_BODY`] bytes get 413, malformed or unknown fields 400, unknown scans
//! 404, other paths 404, other methods 405. Every request must name this server in its Host
//! header (421 otherwise: DNS rebinding) and carry no Origin or this server's own (403), and a
//! POST must be `application/json` (415): a web page elsewhere cannot use the server through
//! the browser of the person running it. The connection-level bounds (head and body sizes,
//! timeouts, connections) are in [`http`].
//!
//! `vlloc serve --warm` is not HTTP: it is the per-user warm process of `vlloc locate
//! --warm`, on a Unix socket ([`warm`]); both keep their locator in a [`live::Live`].
use std::net::{SocketAddr, TcpListener};
use std::path::Path;
use std::sync::Mutex;
use std::time::{Duration, Instant};

mod http;
pub mod live;
mod page;
mod sessions;
mod slots;
mod thumbs;
pub mod warm;

use live::Live;

use http::{Limits, Request, Response, host_is_address, host_is_local, origin_is_local};
use slots::Slots;
use thumbs::{Size, Thumbnails};

use vlloc::conversation::evidence::NegationMode;
use vlloc::locate::{
    LocateError, LocateRequest, Locator, MAX_CATEGORY_CHARS, MAX_SUGGESTIONS, MAX_TEMPERATURE,
    MAX_TURNS, MIN_TEMPERATURE, asked_before_last, check_turns,
};
use vlloc::rerank::RerankMode;
use vlloc::search::Pooling;
use vlloc::session::Conversation;
use vlloc::wire::{
    Answer, LocateBody, LocateJson, SessionBody, SessionJson, TimingsJson, TurnBody,
};

/// How long a session may stay unused by default (`--session-idle`), seconds.
pub const SESSION_IDLE_S: u64 = 1800;
/// The environment variable of `serve --text-cache` (and so of the warm process that `locate
/// --warm` starts).
pub const TEXT_CACHE_ENV: &str = "VLLOC_TEXT_CACHE";
/// The most sessions kept by default (`--max-sessions`).
pub const MAX_SESSIONS: usize = 1000;

/// Largest request body accepted, bytes.
pub const MAX_BODY: usize = 64 * 1024;
/// Longest description accepted, characters (the tokenizer's own bound, checked before any
/// work so that the answer is 413).
pub const MAX_TEXT: usize = vlloc::model::tokenize::MAX_TEXT_CHARS;

struct State {
    /// The locator, reloaded on a new generation (polled at most every 250 ms).
    live: Live,
    /// The generation whose warnings (e.g. no HNSW graph) were last logged.
    warned: Mutex<Option<i64>>,
    /// Locate computations that may run at once (`--workers`).
    compute: Slots,
    /// The page's panorama images.
    thumbnails: Thumbnails,
    /// `--allow-remote`: a Host or Origin naming the server by an IP address is its own too.
    remote: bool,
    /// The conversations kept between requests (`POST /sessions`).
    sessions: sessions::Table<Session>,
}

/// A conversation kept by the server: its turns encoded, and the last answer.
struct Session {
    id: String,
    conversation: Conversation,
    answer: Option<Answer>,
}

impl State {
    /// Runs `work` when fewer than `--workers` computations are running.
    fn computing<T>(&self, work: impl FnOnce() -> T) -> T {
        self.compute.run(work)
    }

    /// The current locator ([`Live::current`]).
    fn locator(&self) -> Locator {
        self.live.current()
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

/// A located request: the request and the engine's answer, with the locator that answered.
struct Located {
    req: LocateRequest,
    result: vlloc::locate::LocateResult,
    locator: Locator,
}

fn locate_body(state: &State, body: &[u8]) -> Result<Located, Failure> {
    let (mut body, turns, rerank) = parse_locate_body(body)?;
    let locator = state.locator().with_approx(body.approx.unwrap_or(false));
    if let Some(scan) = &body.scan
        && !locator.snapshot.scans.contains_key(scan)
    {
        return Err(Failure(404, format!("scan {scan} is not in the index")));
    }
    let turns_len = turns.len();
    let req = LocateRequest {
        turns,
        scan: body.scan,
        top: body.top.unwrap_or(5),
        rerank,
        temperature: body.temperature.unwrap_or(1.0),
        pooling: Pooling::Max,
        negation: NegationMode::Read,
        suggest: body.suggest.unwrap_or(0),
        answers: body.answers.take().unwrap_or_default(),
        asked: body
            .asked
            .as_deref()
            .map_or_else(Vec::new, |category| asked_before_last(turns_len, category)),
    };
    let result = state
        .computing(|| locator.locate(&req))
        .map_err(locate_failure)?;
    Ok(Located {
        req,
        result,
        locator,
    })
}

/// The status of a failed locate: the request's fault (400) or the server's (500).
fn locate_failure(e: LocateError) -> Failure {
    match e {
        LocateError::Invalid(m) => Failure(400, m),
        LocateError::Rerank(e) => Failure(400, e.to_string()),
        other => Failure(500, other.to_string()),
    }
}

fn handle_locate(state: &State, body: &[u8]) -> Result<String, Failure> {
    let started = Instant::now();
    let Located { req, result, .. } = locate_body(state, body)?;
    let answer = answer_document(state, &req, &result, started);
    serde_json::to_string(&answer).map_err(|e| Failure(500, e.to_string()))
}

/// The document `/locate` answers with (warnings printed once per generation).
fn answer_document(
    state: &State,
    req: &LocateRequest,
    result: &vlloc::locate::LocateResult,
    started: Instant,
) -> Answer {
    if !result.warnings.is_empty() {
        let mut warned = state.warned.lock().unwrap_or_else(|p| p.into_inner());
        if *warned != Some(result.generation) {
            *warned = Some(result.generation);
            for w in &result.warnings {
                eprintln!("vlloc serve: warning: {w}");
            }
        }
    }
    Answer {
        locate: LocateJson::new(req, result),
        generation: result.generation,
        timings: TimingsJson {
            stages: result.timings,
            total_ms: started.elapsed().as_secs_f64() * 1e3,
        },
    }
}

/// `POST /map`: the same body as `/locate` (a scan is needed), answered with the map of
/// `vlloc locate --map` and each result's graph distance to the best guess.
fn handle_map(state: &State, body: &[u8]) -> Result<String, Failure> {
    let started = Instant::now();
    let Located {
        req,
        result,
        locator,
    } = locate_body(state, body)?;
    let answer = map_document(state, &locator, &req, &result, started)?;
    serde_json::to_string(&answer).map_err(|e| Failure(500, e.to_string()))
}

/// `/map`'s document (`POST /map`, and a session's turn posted with `"map": true`). A struct,
/// not a json! value: its f32s print as /locate prints them.
#[derive(serde::Serialize)]
struct MapAnswer<'a> {
    scan: &'a str,
    svg: String,
    distances: Vec<Option<f32>>,
    order: Vec<&'a str>,
    answer: Answer,
}

/// Draws the map of `result` (the answer to `req`, whose scan `locator` holds) and puts it
/// beside the answer document.
fn map_document<'a>(
    state: &State,
    locator: &'a Locator,
    req: &'a LocateRequest,
    result: &vlloc::locate::LocateResult,
    started: Instant,
) -> Result<MapAnswer<'a>, Failure> {
    let Some(scan) = &req.scan else {
        return Err(Failure(400, "a map needs \"scan\"".into()));
    };
    let slice = &locator.snapshot.scans[scan];
    let mut svg = Vec::new();
    crate::cli::locate::write_scan_map(&slice.scan, req, result, None, None, &mut svg)
        .map_err(|e| Failure(500, format!("cannot draw the map: {e}")))?;
    let best = result.order.first().copied();
    let distances: Vec<Option<f32>> = result
        .results
        .iter()
        .map(|h| {
            let v = slice.scan.view_index(&h.view)?;
            slice.distances.get(best?, v)
        })
        .collect();
    let order: Vec<&str> = result
        .order
        .iter()
        .map(|&v| slice.scan.views[v].id.as_str())
        .collect();
    Ok(MapAnswer {
        scan,
        svg: String::from_utf8_lossy(&svg).into_owned(),
        distances,
        order,
        answer: answer_document(state, req, result, started),
    })
}

/// `POST /sessions`: a new conversation about one scan, with the settings of its answers.
fn handle_new_session(state: &State, body: &[u8]) -> Result<Response, Failure> {
    let body: SessionBody =
        serde_json::from_slice(body).map_err(|e| Failure(400, format!("invalid request: {e}")))?;
    let rerank: RerankMode = match &body.rerank {
        None => RerankMode::None,
        Some(r) => r
            .parse()
            .map_err(|e| Failure(400, format!("rerank: {e}")))?,
    };
    let temperature = body.temperature.unwrap_or(1.0);
    if !(MIN_TEMPERATURE..=MAX_TEMPERATURE).contains(&temperature) {
        return Err(Failure(
            400,
            format!("temperature must be from {MIN_TEMPERATURE} to {MAX_TEMPERATURE}"),
        ));
    }
    let suggest = body.suggest.unwrap_or(3);
    if suggest > MAX_SUGGESTIONS {
        return Err(Failure(
            400,
            format!("at most {MAX_SUGGESTIONS} suggestions, not {suggest}"),
        ));
    }
    if !state.locator().snapshot.scans.contains_key(&body.scan) {
        return Err(Failure(
            404,
            format!("scan {} is not in the index", body.scan),
        ));
    }
    let conversation = Conversation::new(LocateRequest {
        turns: Vec::new(),
        scan: Some(body.scan),
        top: body.top.unwrap_or(5),
        rerank,
        temperature,
        pooling: Pooling::Max,
        negation: NegationMode::Read,
        suggest,
        answers: Vec::new(),
        asked: Vec::new(),
    })
    .map_err(locate_failure)?;
    let (_, session) = state.sessions.insert(Instant::now(), |id| Session {
        id: id.to_string(),
        conversation,
        answer: None,
    });
    let document = session_document(state, &lock(&session));
    let text = serde_json::to_string(&document).map_err(|e| Failure(500, e.to_string()))?;
    Ok(Response::json(201, text))
}

/// The session `id`, or the 404 that says why it may be gone.
fn session_of(state: &State, id: &str) -> Result<sessions::Shared<Session>, Failure> {
    state
        .sessions
        .get(id, Instant::now())
        .ok_or_else(|| no_session(state, id))
}

/// The 404 of a session that is not (or no longer) kept.
fn no_session(state: &State, id: &str) -> Failure {
    // Only an id of the form the server gives is repeated back.
    let named = if id.len() == 32 && id.bytes().all(|b| b.is_ascii_hexdigit()) {
        format!("no session {id}")
    } else {
        "no such session".to_string()
    };
    Failure(
        404,
        format!(
            "{named}: it was deleted, unused for over {} s, evicted (at most {} are kept), \
             or never existed; POST /sessions starts one",
            state.sessions.idle().as_secs(),
            state.sessions.max()
        ),
    )
}

fn lock(session: &sessions::Shared<Session>) -> std::sync::MutexGuard<'_, Session> {
    session.lock().unwrap_or_else(|p| p.into_inner())
}

/// What `POST /sessions` and `GET /sessions/{id}` answer.
fn session_document(state: &State, session: &Session) -> SessionJson {
    let conversation = &session.conversation;
    let request = conversation.request();
    SessionJson {
        id: session.id.clone(),
        scan: conversation.scan().to_string(),
        top: request.top,
        rerank: request.rerank.to_string(),
        temperature: request.temperature,
        suggest: request.suggest,
        turns: conversation.turns().map(str::to_string).collect(),
        asked: conversation
            .asked()
            .map(|a| a.map(str::to_string))
            .collect(),
        asked_next: conversation.asked_next().map(str::to_string),
        idle_timeout_s: state.sessions.idle().as_secs(),
        answer: session.answer.clone(),
    }
}

/// `POST /sessions/{id}/turns`: the next turn, answered with `/locate`'s document for every
/// turn so far (`/map`'s with `"map": true`). The turn replies to the question about
/// `"asked"` where given, else to the first one the last answer suggested. The session's
/// lock is held throughout: its turns land one at a time.
fn handle_turn(state: &State, id: &str, body: &[u8]) -> Result<String, Failure> {
    let started = Instant::now();
    let TurnBody { text, asked, map } =
        serde_json::from_slice(body).map_err(|e| Failure(400, format!("invalid request: {e}")))?;
    if text.chars().count() > MAX_TEXT {
        return Err(Failure(413, format!("text over {MAX_TEXT} characters")));
    }
    if let Some(category) = &asked {
        check_asked(category)?;
    }
    let session = session_of(state, id)?;
    let mut session = lock(&session);
    if session.conversation.turns().len() >= MAX_TURNS {
        return Err(Failure(
            409,
            format!("the session has {MAX_TURNS} turns, the limit: start a new one"),
        ));
    }
    let locator = state.locator();
    let scan = session.conversation.scan().to_string();
    if !locator.snapshot.scans.contains_key(&scan) {
        return Err(Failure(
            410,
            format!(
                "scan {scan} is no longer in the index (generation {}): the session cannot go \
                 on; start a new one",
                locator.snapshot.generation
            ),
        ));
    }
    let result = state
        .computing(|| session.conversation.say(&locator, &text, asked.as_deref()))
        .map_err(locate_failure)?;
    let request = session.conversation.request();
    let (text, answer) = if map == Some(true) {
        let drawn = map_document(state, &locator, request, &result, started)?;
        let text = serde_json::to_string(&drawn).map_err(|e| Failure(500, e.to_string()))?;
        (text, drawn.answer)
    } else {
        let answer = answer_document(state, request, &result, started);
        let text = serde_json::to_string(&answer).map_err(|e| Failure(500, e.to_string()))?;
        (text, answer)
    };
    session.answer = Some(answer);
    Ok(text)
}

/// A turn's `"asked"`: a category, as a suggestion names it ("mirror"), of at most
/// [`MAX_CATEGORY_CHARS`] characters.
fn check_asked(category: &str) -> Result<(), Failure> {
    if category.trim().is_empty() {
        return Err(Failure(
            400,
            "\"asked\" is empty: give the category of the question the turn replies to \
             (a suggestion's \"category\"), or leave it out"
                .into(),
        ));
    }
    let chars = category.chars().count();
    if chars > MAX_CATEGORY_CHARS {
        return Err(Failure(
            400,
            format!(
                "\"asked\" is {chars} characters long: a category is at most {MAX_CATEGORY_CHARS}"
            ),
        ));
    }
    Ok(())
}

/// `/sessions/{id}` and `/sessions/{id}/turns`.
fn route_session(
    state: &State,
    method: &str,
    rest: &str,
    body: &[u8],
) -> Result<Answered, Failure> {
    match (method, rest.split_once('/')) {
        ("POST", Some((id, "turns"))) => handle_turn(state, id, body).map(Answered::Json),
        (_, Some((_, "turns"))) => Err(Failure(
            405,
            format!("{method} is not allowed on the turns of a session: POST a turn"),
        )),
        ("GET", None) => {
            let session = session_of(state, rest)?;
            let document = session_document(state, &lock(&session));
            serde_json::to_string(&document)
                .map(Answered::Json)
                .map_err(|e| Failure(500, e.to_string()))
        }
        ("DELETE", None) => {
            if !state.sessions.remove(rest, Instant::now()) {
                return Err(no_session(state, rest));
            }
            Ok(Answered::Done(Response::bytes(
                204,
                "application/json",
                Vec::new(),
            )))
        }
        (_, None) => Err(Failure(
            405,
            format!("{method} is not allowed on a session: GET or DELETE it"),
        )),
        (_, Some(_)) => Err(Failure(
            404,
            "a session has /sessions/{id} and /sessions/{id}/turns".into(),
        )),
    }
}

/// `GET /scans`: the index's scans, for the page's picker.
fn handle_scans(state: &State) -> String {
    let locator = state.locator();
    let scans: Vec<serde_json::Value> = locator
        .snapshot
        .scans
        .iter()
        .map(|(id, slice)| {
            let levels = vlloc::output::svg::view_levels(&slice.scan)
                .into_iter()
                .max()
                .map_or(0, |m| m + 1);
            serde_json::json!({
                "scan": id,
                "views": slice.scan.views.len(),
                "with_vectors": slice.views_with_vectors(),
                "regions": slice.scan.regions.len(),
                "levels": levels,
            })
        })
        .collect();
    serde_json::json!({
        "generation": locator.snapshot.generation,
        "panoramas": state.thumbnails.data.is_some(),
        "scans": scans,
    })
    .to_string()
}

/// `GET /thumbnail/<scan>/<view>` and `GET /panorama/<scan>/<view>`: the scan and view are
/// looked up in the index (never used as a path).
fn handle_image(state: &State, rest: &str, size: Size) -> Result<Vec<u8>, Failure> {
    let decode = |part: &str| {
        percent_encoding::percent_decode_str(part)
            .decode_utf8()
            .map(|s| s.into_owned())
            .map_err(|_| Failure(400, "the scan and view must be UTF-8".into()))
    };
    let Some((scan, view)) = rest.split_once('/') else {
        return Err(Failure(404, "ask for /thumbnail/<scan>/<view>".into()));
    };
    let (scan, view) = (decode(scan)?, decode(view)?);
    let locator = state.locator();
    let Some(slice) = locator.snapshot.scans.get(&scan) else {
        return Err(Failure(404, format!("scan {scan} is not in the index")));
    };
    if slice.scan.view_index(&view).is_none() {
        return Err(Failure(404, format!("scan {scan} has no view {view}")));
    }
    state
        .computing(|| state.thumbnails.get(&scan, &view, size))
        .map_err(|thumbs::NoImage(status, message)| Failure(status, message))
}

/// What a route answers: JSON text, or a response of its own.
enum Answered {
    Json(String),
    Done(Response),
}

fn route(state: &State, request: &Request) -> Result<Answered, Failure> {
    let path = request.path.as_str();
    let json = |r: Result<String, Failure>| r.map(Answered::Json);
    match (request.method.as_str(), path) {
        ("POST", "/locate") => json(handle_locate(state, &request.body)),
        ("POST", "/map") => json(handle_map(state, &request.body)),
        ("POST", "/sessions") => handle_new_session(state, &request.body).map(Answered::Done),
        (method, _) if path.starts_with("/sessions/") => {
            route_session(state, method, &path["/sessions/".len()..], &request.body)
        }
        ("GET", "/health") => {
            let l = state.locator();
            let sessions = state.sessions.len(Instant::now());
            let text_cache = l.text_cache_stats();
            Ok(Answered::Json(serde_json::json!({ "status": "ok", "generation": l.snapshot.generation, "scans": l.snapshot.scans.len(), "sessions": sessions, "text_cache": text_cache }).to_string()))
        }
        ("GET", "/scans") => Ok(Answered::Json(handle_scans(state))),
        ("GET", _) if path.starts_with("/thumbnail/") || path.starts_with("/panorama/") => {
            let (rest, size) = match path.strip_prefix("/thumbnail/") {
                Some(rest) => (rest, Size::Thumbnail),
                None => (path.trim_start_matches("/panorama/"), Size::Panorama),
            };
            handle_image(state, rest, size)
                .map(|jpeg| Answered::Done(Response::bytes(200, "image/jpeg", jpeg)))
        }
        ("GET", _) if page::is_asset(path) => Ok(Answered::Done(page::asset(path))),
        _ if is_route(path) => Err(Failure(
            405,
            format!("{} is not allowed on {path}", request.method),
        )),
        _ => Err(Failure(
            404,
            format!(
                "no endpoint {path}: use GET / (the page), POST /locate, POST /map, POST /sessions, \
                 GET /scans or GET /health"
            ),
        )),
    }
}

/// Whether `path` is one of the server's routes (for 405 against 404).
fn is_route(path: &str) -> bool {
    matches!(
        path,
        "/locate" | "/map" | "/health" | "/scans" | "/sessions"
    ) || page::is_asset(path)
        || path.starts_with("/thumbnail/")
        || path.starts_with("/panorama/")
}

fn handle(state: &State, addr: SocketAddr, request: &Request) -> Response {
    let host = request.header("host");
    let outcome = if !(host_is_local(host, addr) || state.remote && host_is_address(host, addr)) {
        Err(Failure(
            421,
            format!(
                "Host {:?} is not this server: use http://{addr}",
                host.unwrap_or_default()
            ),
        ))
    } else {
        origin_check(request, addr, state.remote)
            .and_then(|()| {
                if request.method == "POST" {
                    content_type_check(request)
                } else {
                    Ok(())
                }
            })
            .and_then(|()| route(state, request))
    };
    match outcome {
        Ok(Answered::Json(body)) => Response::json(200, body),
        Ok(Answered::Done(response)) => response,
        Err(Failure(status, message)) => Response::error(status, &message),
    }
}

/// Every request comes from this server's pages or from a program (no Origin): a page
/// elsewhere can neither post to the server nor read from it through the browser.
fn origin_check(request: &Request, addr: SocketAddr, remote: bool) -> Result<(), Failure> {
    let origin = request.header("origin");
    let by_address = remote
        && origin
            .and_then(|o| o.strip_prefix("http://"))
            .is_some_and(|h| host_is_address(Some(h), addr));
    if !(origin_is_local(origin, addr) || by_address) {
        return Err(Failure(
            403,
            format!(
                "Origin {:?} may not use this server",
                origin.unwrap_or_default()
            ),
        ));
    }
    Ok(())
}

/// A POST says it is JSON: a form or a `text/plain` "simple request" from a page elsewhere
/// is refused.
fn content_type_check(request: &Request) -> Result<(), Failure> {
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

/// What `vlloc serve` is asked to do.
pub struct Options<'a> {
    /// The index directory.
    pub index: &'a Path,
    /// The model (None: the index's).
    pub model: Option<&'a Path>,
    /// The dataset whose panoramas the page shows (None: no images).
    pub data: Option<&'a Path>,
    /// Where to listen.
    pub listen: SocketAddr,
    /// `--allow-remote`: a non-loopback address is allowed.
    pub allow_remote: bool,
    /// Encoder threads.
    pub threads: usize,
    /// Locate computations at once.
    pub workers: usize,
    /// How long a session may stay unused before it is forgotten.
    pub session_idle: Duration,
    /// The most sessions kept at once.
    pub max_sessions: usize,
    /// The most text vectors kept ([`vlloc::model::text_cache`]; 0 keeps none).
    pub text_cache: usize,
}

/// Serves until the process is stopped. `ready` is called with the bound address once the
/// model and index are loaded and the socket listens.
pub fn serve(options: Options, ready: impl FnOnce(SocketAddr)) -> anyhow::Result<()> {
    let Options {
        index,
        model,
        data,
        listen,
        allow_remote,
        threads,
        workers,
        session_idle,
        max_sessions,
        text_cache,
    } = options;
    if !listen.ip().is_loopback() && !allow_remote {
        anyhow::bail!(
            "vlloc serve listens on loopback only (127.0.0.1 or ::1), not {}: pass \
             --allow-remote to serve other machines (anyone who reaches the address can use it)",
            listen.ip()
        );
    }
    let data = data
        .map(vlloc::dataset::Dataset::open)
        .transpose()
        .map_err(|e| anyhow::anyhow!("--data: {e}"))?;
    let live = Live::open(
        index,
        model,
        threads,
        text_cache,
        Duration::from_millis(250),
        "vlloc serve",
    )?;
    let listener =
        TcpListener::bind(listen).map_err(|e| anyhow::anyhow!("cannot listen on {listen}: {e}"))?;
    let bound = listener.local_addr().unwrap_or(listen);
    let state = State {
        live,
        warned: Mutex::new(None),
        compute: Slots::new(workers),
        thumbnails: Thumbnails::new(index, data),
        remote: !listen.ip().is_loopback(),
        sessions: sessions::Table::new(session_idle, max_sessions),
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
