//! The JSON that crosses a process boundary, in one place: the document `vlloc locate --json`
//! prints, the `POST /locate` body and answer of `vlloc serve`, its sessions' bodies and
//! documents, and the client that `locate --server` uses. The CLI, the server and the tests
//! all read and write these types, so the formats cannot drift apart.
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::locate::{Hit, LocateRequest, LocateResult, Room, Timings, TurnReport};

/// A `POST /locate` body: exactly one of `text` and `turns`.
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct LocateBody {
    /// The description (one turn).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub text: Option<String>,
    /// The utterances of a conversation, in order (at most [`crate::locate::MAX_TURNS`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub turns: Option<Vec<String>>,
    /// Scan to search (all when absent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scan: Option<String>,
    /// Number of results (default 5, 0 = all).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub top: Option<usize>,
    /// Rerank mode (default none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rerank: Option<String>,
    /// Softmax temperature (default 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub temperature: Option<f32>,
    /// Without a scan: search through the HNSW graph (`locate --approx`; default false).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub approx: Option<bool>,
    /// How many yes/no questions to suggest (`locate --suggest`; default 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub suggest: Option<usize>,
    /// The category the last turn replies to ("mirror": "no" is then about a mirror;
    /// `locate --asked`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub asked: Option<String>,
    /// Structured answers to questions, fused after the turns (`locate --answer`; at most
    /// [`crate::locate::MAX_TURNS`]): `[{"category": "table", "yes": false}, ...]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub answers: Option<Vec<crate::locate::Answer>>,
}

/// A `POST /sessions` body: the building and the settings of every answer of the session
/// (each as in [`LocateBody`]; `suggest` defaults to 3 here, since a conversation asks).
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SessionBody {
    /// The scan the person is in.
    pub scan: String,
    /// Number of results (default 5, 0 = all).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub top: Option<usize>,
    /// Rerank mode (default none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rerank: Option<String>,
    /// Softmax temperature (default 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub temperature: Option<f32>,
    /// How many yes/no questions each answer suggests (default 3; 0: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub suggest: Option<usize>,
}

/// A `POST /sessions/{id}/turns` body: what the person says next.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TurnBody {
    /// The turn.
    pub text: String,
    /// The category of the question the turn replies to (the page's click on the second
    /// suggestion's Yes); absent or null: the question the last answer put first.
    #[serde(
        default,
        deserialize_with = "asked_field",
        skip_serializing_if = "Option::is_none"
    )]
    pub asked: Option<String>,
    /// Answer with `POST /map`'s document (the SVG of `locate --map` beside the answer)
    /// instead of `/locate`'s; default false.
    #[serde(
        default,
        deserialize_with = "map_field",
        skip_serializing_if = "Option::is_none"
    )]
    pub map: Option<bool>,
}

/// A field of a body read as JSON first, so that a value of the wrong type is refused with
/// the field's name (serde's own message names only the type); null is absent.
fn named_field<'de, D, T>(
    deserializer: D,
    field: &str,
    expected: &str,
) -> Result<Option<T>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: serde::de::DeserializeOwned,
{
    let value = serde_json::Value::deserialize(deserializer)?;
    if value.is_null() {
        return Ok(None);
    }
    serde_json::from_value(value)
        .map(Some)
        .map_err(|_| serde::de::Error::custom(format!("\"{field}\" must be {expected}")))
}

fn asked_field<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<String>, D::Error> {
    named_field(d, "asked", "a category (a string)")
}

fn map_field<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<bool>, D::Error> {
    named_field(d, "map", "true or false")
}

/// A session as `POST /sessions` and `GET /sessions/{id}` give it.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SessionJson {
    /// Its id (32 hex digits, random): the one way to reach it.
    pub id: String,
    /// The scan.
    pub scan: String,
    /// The settings of its answers.
    pub top: usize,
    /// The rerank mode.
    pub rerank: String,
    /// The softmax temperature.
    pub temperature: f32,
    /// Questions suggested per answer.
    pub suggest: usize,
    /// The turns said so far, in order.
    pub turns: Vec<String>,
    /// For each turn, the category asked about before it (the first question the answer
    /// before it suggested; null where none was): the turn was read as the reply where it
    /// is one ("no", "yes"), as written otherwise.
    pub asked: Vec<Option<String>>,
    /// The category the next turn replies to (null: no question asked).
    pub asked_next: Option<String>,
    /// Seconds the session may stay unused before it is forgotten.
    pub idle_timeout_s: u64,
    /// The answer to the last turn (null before the first).
    pub answer: Option<Answer>,
}

/// The document of one answer: what `vlloc locate --json` prints.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct LocateJson {
    /// The scan searched (null: all).
    pub scan: Option<String>,
    /// The description: the turns, one per line.
    pub text: String,
    /// The rerank mode.
    pub rerank: String,
    /// Ranked results, under the posterior fused over every turn.
    pub results: Vec<HitJson>,
    /// The parts encoded and fused: each turn, or the pieces of a turn too long for the
    /// model's context.
    pub turns: Vec<TurnJson>,
    /// The top rooms by probability mass, best first (as many as results, and at least every
    /// room within half of the top room's mass).
    pub rooms: Vec<RoomJson>,
    /// The runner-up room holds at least half the top room's mass.
    pub ambiguous: bool,
    /// The questions that best tell the candidates apart, best first (only when asked for).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub suggestions: Vec<SuggestionJson>,
}

/// One suggested question of a [`LocateJson`].
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SuggestionJson {
    /// How to ask it ("Do you see a piano?").
    pub question: String,
    /// The category, as the building's annotation names it.
    pub category: String,
    /// How a person says it.
    pub phrase: String,
    /// Expected information gain, bits (over rooms when the answer is ambiguous between
    /// rooms).
    pub gain_bits: f64,
    /// Probability of a yes.
    pub p_yes: f64,
}

/// One part of a [`LocateJson`]'s query.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TurnJson {
    /// The text encoded.
    pub text: String,
    /// Its tokens, bos and eos included, before any truncation.
    pub tokens: usize,
    /// The view this part alone scores best (null: none has a vector).
    pub top_view: Option<String>,
    /// The scan of `top_view`; only in cross-scan answers.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub top_scan: Option<String>,
    /// Index of the turn it is part of (0-based).
    pub part_of: usize,
    /// How it was cut from its turn: `whole` (it fits), `sentences`, `clauses` or `words`.
    pub split: String,
    /// Still longer than the context, so cut by the encoder.
    pub truncated: bool,
    /// `for` (a description of the place), `against` (a phrase said to be absent, which
    /// weighs each view by the probability that it does not show it) or `present` (a
    /// structured yes, weighing each view by the probability that it shows it).
    pub evidence: String,
}

/// One room of a [`LocateJson`].
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RoomJson {
    /// The room's scan; only in cross-scan answers.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scan: Option<String>,
    /// The `.house` region index (null: a view without a region, a room of its own).
    pub region: Option<i64>,
    /// Room type, e.g. "bathroom" (null without a region).
    #[serde(rename = "type")]
    pub room_type: Option<String>,
    /// The region's level, when known.
    pub level: Option<i64>,
    /// The sum of its views' probabilities.
    pub probability: f64,
    /// Its best-ranked view.
    pub best_view: String,
}

/// One result of a [`LocateJson`].
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct HitJson {
    /// 1-based rank.
    pub rank: usize,
    /// The hit's scan; only in cross-scan answers.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scan: Option<String>,
    /// The view id.
    pub view: String,
    /// The view's region (room) label, if the scan has regions.
    pub region: Option<String>,
    /// Cosine similarity to the description.
    pub score: f32,
    /// Probability after the softmax and reranking.
    pub probability: f32,
    /// The view's position, metres.
    pub position: [f64; 3],
}

impl LocateJson {
    /// The document of `result`, the answer to `request`.
    pub fn new(request: &LocateRequest, result: &LocateResult) -> LocateJson {
        let cross_scan = request.scan.is_none();
        // As many rooms as results, and at least every room that makes the answer ambiguous
        // (within half of the top room's mass), so that "2 bathrooms match" names both.
        let contenders = result.rooms.first().map_or(0, |top| {
            result
                .rooms
                .iter()
                .take_while(|r| r.probability >= 0.5 * top.probability)
                .count()
        });
        let shown = if request.top == 0 {
            result.rooms.len()
        } else {
            request.top.max(contenders)
        };
        LocateJson {
            scan: request.scan.clone(),
            text: request.description(),
            rerank: request.rerank.to_string(),
            results: result
                .results
                .iter()
                .map(|h: &Hit| HitJson {
                    rank: h.rank,
                    scan: cross_scan.then(|| h.scan.clone()),
                    view: h.view.clone(),
                    region: h.region.clone(),
                    score: h.score,
                    probability: h.probability,
                    position: h.position,
                })
                .collect(),
            turns: result
                .turns
                .iter()
                .map(|t: &TurnReport| TurnJson {
                    text: t.text.clone(),
                    tokens: t.tokens,
                    top_view: t.top_view.as_ref().map(|v| v.view.clone()),
                    top_scan: t
                        .top_view
                        .as_ref()
                        .filter(|_| cross_scan)
                        .map(|v| v.scan.clone()),
                    part_of: t.part_of,
                    split: t.split.as_str().to_string(),
                    truncated: t.truncated,
                    evidence: t.polarity.as_str().to_string(),
                })
                .collect(),
            rooms: result
                .rooms
                .iter()
                .take(shown)
                .map(|r: &Room| RoomJson {
                    scan: cross_scan.then(|| r.scan.clone()),
                    region: r.region,
                    room_type: r.room_type.clone(),
                    level: r.level,
                    probability: r.probability,
                    best_view: r.best_view.clone(),
                })
                .collect(),
            ambiguous: result.ambiguous,
            suggestions: result
                .suggestions
                .iter()
                .map(|s| SuggestionJson {
                    question: s.question.clone(),
                    category: s.category.clone(),
                    phrase: s.phrase.clone(),
                    gain_bits: s.gain_bits,
                    p_yes: s.p_yes,
                })
                .collect(),
        }
    }
}

/// The answer of `POST /locate`: the locate document plus the generation it came from and
/// the time each stage took.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Answer {
    /// What `locate --json` would print.
    #[serde(flatten)]
    pub locate: LocateJson,
    /// The index generation that answered.
    pub generation: i64,
    /// Milliseconds per stage, and in all.
    pub timings: TimingsJson,
}

/// The `timings` of an [`Answer`].
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TimingsJson {
    /// Per stage.
    #[serde(flatten)]
    pub stages: Timings,
    /// From the request's arrival to the answer, milliseconds.
    pub total_ms: f64,
}

/// The version of the warm process's protocol ([`WarmRequest`], [`WarmReply`]): a process
/// speaking another is not used (it is stopped and replaced). 2: answers are objects, as
/// `/locate` takes them.
pub const WARM_PROTOCOL: u32 = 2;

/// Who a warm process is: what it was started for and by which build. A client uses a warm
/// process only when every field is the one it would start itself.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct WarmIdentity {
    /// [`WARM_PROTOCOL`].
    pub protocol: u32,
    /// The `vlloc` build: version, and the size and modification time of the executable (a
    /// rebuilt binary may answer differently, so it does not use an older build's process).
    pub build: String,
    /// The index directory, canonical.
    pub index: String,
    /// The `--model` directory, canonical (null: the index's own).
    pub model: Option<String>,
}

/// One request to a warm process. `expect`: the identity the client wants; a process that is
/// not it answers [`WarmReply::Mismatch`] and does nothing else (status and stop need none).
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct WarmRequest {
    /// The identity the client expects.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expect: Option<WarmIdentity>,
    /// What to do.
    pub op: WarmOp,
}

/// What a warm process is asked to do.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum WarmOp {
    /// Answer a `vlloc locate`.
    Locate(WarmLocate),
    /// Encode descriptions as `vlloc embed --text` does (at most [`MAX_WARM_EMBED`]).
    Embed(Vec<String>),
    /// Say who it is and how long it will stay.
    Status,
    /// Exit now.
    Stop,
}

/// A `vlloc locate` request as the CLI makes it: every field of the engine's
/// [`LocateRequest`] (with negation read, as `locate` reads it).
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct WarmLocate {
    /// The turns.
    pub turns: Vec<String>,
    /// The scan (null: every scan).
    pub scan: Option<String>,
    /// Number of results (0 = all).
    pub top: usize,
    /// The rerank mode, as `--rerank` writes it.
    pub rerank: String,
    /// Softmax temperature.
    pub temperature: f32,
    /// `--approx`.
    pub approx: bool,
    /// Questions to suggest.
    pub suggest: usize,
    /// `--answer CATEGORY=yes|no`, in order.
    pub answers: Vec<crate::locate::Answer>,
    /// `--asked`: per turn, the category it replies to.
    pub asked: Vec<Option<String>>,
    /// Pooling over crops ("max" or "mean").
    pub pooling: String,
}

/// A warm process's answer to one [`WarmRequest`].
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum WarmReply {
    /// The answer to [`WarmOp::Locate`].
    Located(Box<WarmLocated>),
    /// The answer to [`WarmOp::Embed`]: each description's tokens and vector, in order.
    Embedded(Vec<WarmEmbedding>),
    /// The answer to [`WarmOp::Status`].
    Status(WarmStatus),
    /// The answer to [`WarmOp::Stop`]: the process exits after sending it.
    Stopping,
    /// The process is not the one expected: its own identity.
    Mismatch(WarmIdentity),
    /// The process can no longer answer as a one-shot `locate` would (its model's files
    /// changed, its index directory was replaced): it exits; why.
    Stale(String),
    /// The request failed (the client then runs it in-process, which says why in its own
    /// words).
    Error(String),
}

/// A located answer: what `locate` prints, on stdout and stderr.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct WarmLocated {
    /// What `locate --json` prints.
    pub locate: LocateJson,
    /// The generation that answered.
    pub generation: i64,
    /// The engine's warnings ([`LocateResult::warnings`]).
    pub warnings: Vec<String>,
    /// [`LocateResult::views_without_vectors`].
    pub views_without_vectors: usize,
    /// Milliseconds per stage, and from the request's arrival to the answer.
    pub timings: TimingsJson,
}

/// The most descriptions one [`WarmOp::Embed`] may carry: eight batches of 32, so that the
/// warm encoder's batches are the ones `vlloc embed` runs.
pub const MAX_WARM_EMBED: usize = 256;

/// One description encoded by a warm process.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct WarmEmbedding {
    /// Its token ids (bos and eos included), as encoded.
    pub token_ids: Vec<i64>,
    /// It was cut to the model's context.
    pub truncated: bool,
    /// Its token count before the cut.
    pub untruncated_len: usize,
    /// The model's context length.
    pub context: usize,
    /// The L2-normalised embedding.
    pub embedding: Vec<f32>,
}

/// The answer to [`WarmOp::Status`].
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct WarmStatus {
    /// Who it is.
    pub identity: WarmIdentity,
    /// Its process id.
    pub pid: u32,
    /// The generation it answers from now.
    pub generation: i64,
    /// Seconds it has been running.
    pub uptime_s: f64,
    /// Seconds of idleness after which it exits.
    pub idle_timeout_s: u64,
    /// Seconds left before it exits if no request comes.
    pub idle_left_s: f64,
    /// Locate and embed requests answered.
    pub answered: u64,
    /// Its text cache (`serve --text-cache`): entries, capacity, hits and misses.
    #[serde(default)]
    pub text_cache: Option<crate::model::text_cache::TextCacheStats>,
}

/// The body of every error answer of `vlloc serve`.
#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct ErrorJson {
    /// What went wrong.
    pub error: String,
}

/// Why a request to a server got no answer.
#[derive(Debug, thiserror::Error)]
pub enum WireError {
    /// The server could not be reached, or the connection failed.
    #[error("{url}: {message}")]
    Transport {
        /// The endpoint.
        url: String,
        /// What failed.
        message: String,
    },
    /// The server answered with an error status.
    #[error("{url}: {status}: {message}")]
    Status {
        /// The endpoint.
        url: String,
        /// The HTTP status.
        status: u16,
        /// The server's message.
        message: String,
    },
    /// The answer is not the JSON this version expects.
    #[error("{url}: unexpected answer ({message}): {body}")]
    Answer {
        /// The endpoint.
        url: String,
        /// The parse error.
        message: String,
        /// The answer as received.
        body: String,
    },
}

/// The client side of `vlloc locate --server URL`: posts one request, returns the answer
/// (an error status carries the server's message).
pub fn post_locate(server: &str, body: &LocateBody) -> Result<Answer, WireError> {
    exchange(&endpoint(server, "/locate"), body)
}

/// `locate --server URL --session new`: starts a session.
pub fn create_session(server: &str, body: &SessionBody) -> Result<SessionJson, WireError> {
    exchange(&endpoint(server, "/sessions"), body)
}

/// `locate --server URL --session ID TEXT`: says `text` as the session's next turn and
/// returns the answer to every turn so far. `id` must be a session id (hex digits), so
/// that it cannot name another path.
pub fn post_turn(server: &str, id: &str, text: &str) -> Result<Answer, WireError> {
    let url = endpoint(server, &format!("/sessions/{id}/turns"));
    if id.is_empty() || !id.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(WireError::Transport {
            url,
            message: format!("{id:?} is not a session id (hex digits)"),
        });
    }
    let body = TurnBody {
        text: text.to_string(),
        asked: None,
        map: None,
    };
    exchange(&url, &body)
}

fn endpoint(server: &str, path: &str) -> String {
    format!("{}{path}", server.trim_end_matches('/'))
}

/// Posts `body` as JSON to `url` and reads a 2xx answer as `T`.
fn exchange<T: serde::de::DeserializeOwned>(
    url: &str,
    body: &impl Serialize,
) -> Result<T, WireError> {
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(120)))
        .build()
        .into();
    let transport = |e: ureq::Error| WireError::Transport {
        url: url.to_string(),
        message: e.to_string(),
    };
    let mut response = agent.post(url).send_json(body).map_err(transport)?;
    let status = response.status().as_u16();
    let text = response.body_mut().read_to_string().map_err(transport)?;
    if !(200..300).contains(&status) {
        let message = serde_json::from_str::<ErrorJson>(&text).map_or(text, |e| e.error);
        return Err(WireError::Status {
            url: url.to_string(),
            status,
            message,
        });
    }
    serde_json::from_str(&text).map_err(|e| WireError::Answer {
        url: url.to_string(),
        message: e.to_string(),
        body: text,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::locate::{Room, Timings};

    fn room(region: i64, probability: f64) -> Room {
        Room {
            scan: "s".into(),
            region: Some(region),
            room_type: Some("hallway".into()),
            level: Some(region),
            probability,
            best_view: format!("v{region}"),
        }
    }

    #[test]
    fn every_room_that_makes_the_answer_ambiguous_is_shown_even_past_top() {
        let result = LocateResult {
            results: Vec::new(),
            probabilities: Vec::new(),
            order: Vec::new(),
            truncated: false,
            turns: Vec::new(),
            rooms: vec![room(0, 0.45), room(1, 0.40), room(2, 0.10), room(3, 0.05)],
            ambiguous: true,
            views_without_vectors: 0,
            timings: Timings::default(),
            generation: 1,
            warnings: Vec::new(),
            suggestions: Vec::new(),
        };
        let request = |top| LocateRequest {
            scan: Some("s".into()),
            top,
            ..LocateRequest::new("a hall")
        };
        let shown = |top| LocateJson::new(&request(top), &result).rooms.len();
        assert_eq!(shown(1), 2, "both rooms within half of the top's mass");
        assert_eq!(shown(3), 3, "as many as results");
        assert_eq!(shown(0), 4, "every room");
    }
}
