//! The JSON that crosses a process boundary, in one place: the document `vlloc locate --json`
//! prints, the `POST /locate` body and answer of `vlloc serve`, and the client that
//! `locate --server` uses. The CLI, the server and the tests all read and write these types,
//! so the formats cannot drift apart.
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::locate::{Hit, LocateRequest, LocateResult, Timings};

/// A `POST /locate` body.
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct LocateBody {
    /// The description.
    pub text: String,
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
}

/// The document of one answer: what `vlloc locate --json` prints.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct LocateJson {
    /// The scan searched (null: all).
    pub scan: Option<String>,
    /// The description.
    pub text: String,
    /// The rerank mode.
    pub rerank: String,
    /// Ranked results.
    pub results: Vec<HitJson>,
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
        LocateJson {
            scan: request.scan.clone(),
            text: request.text.clone(),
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
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(120)))
        .build()
        .into();
    let url = format!("{}/locate", server.trim_end_matches('/'));
    let transport = |e: ureq::Error| WireError::Transport {
        url: url.clone(),
        message: e.to_string(),
    };
    let mut response = agent.post(&url).send_json(body).map_err(transport)?;
    let status = response.status().as_u16();
    let text = response.body_mut().read_to_string().map_err(transport)?;
    if status != 200 {
        let message = serde_json::from_str::<ErrorJson>(&text).map_or(text, |e| e.error);
        return Err(WireError::Status {
            url,
            status,
            message,
        });
    }
    serde_json::from_str(&text).map_err(|e| WireError::Answer {
        url: url.clone(),
        message: e.to_string(),
        body: text,
    })
}
