//! The warm path of `vlloc locate --warm` (or `VLLOC_WARM=1`): a per-user process per index
//! that keeps the text model and the index loaded, reached over a Unix domain socket, with no
//! server to manage.
//!
//! - [`runtime`]: where the socket lives (a private per-user directory, never the index's)
//!   and when a socket file may be trusted (a socket, this user's, mode 0600; the peer's
//!   `SO_PEERCRED` uid).
//! - [`frame`]: length-prefixed JSON frames, bounded.
//! - [`server`]: `vlloc serve --warm`: answers locate requests from a [`crate::serve::live`]
//!   locator (a newly committed generation is picked up before each request), exits after
//!   `--idle` seconds without one, on `serve --stop`, when its socket file is removed or
//!   replaced, or when it can no longer answer as a one-shot `locate` would (its model's
//!   files changed, its index directory was replaced).
//! - [`client`]: what `locate --warm` and `serve --status`/`--stop` do: connect, check, start
//!   a process on demand under a lock, and fall back to answering in-process.
//!
//! The answer is the engine's own [`vlloc::wire::LocateJson`] (with the warnings `locate`
//! prints), so the CLI prints the same bytes warm or not. The identity a client expects
//! ([`vlloc::wire::WarmIdentity`]: protocol, build, index, model) is sent with each request; a
//! process that is not it is stopped and replaced.
pub mod client;
pub mod frame;
pub mod runtime;
pub mod server;

use std::path::Path;

use vlloc::conversation::evidence::NegationMode;
use vlloc::locate::LocateRequest;
use vlloc::wire::{WARM_PROTOCOL, WarmIdentity, WarmLocate};

/// Default idle timeout of a warm process, seconds.
pub const IDLE_S: u64 = 600;
/// The longest idle timeout, seconds (a day).
pub const MAX_IDLE_S: u64 = 86_400;
/// The environment variable that asks `locate` for the warm path (`1`, `true`, `yes`, `on`).
pub const WARM_ENV: &str = "VLLOC_WARM";
/// The environment variable giving the idle timeout of a warm process `locate` starts.
pub const IDLE_ENV: &str = "VLLOC_WARM_IDLE";

/// This build of vlloc, as a [`WarmIdentity`] names it: the version and the executable's size
/// and modification time (None: the executable cannot be read).
pub fn build() -> Option<String> {
    let exe = std::env::current_exe().ok()?;
    let meta = std::fs::metadata(exe).ok()?;
    let mtime = meta
        .modified()
        .ok()?
        .duration_since(std::time::UNIX_EPOCH)
        .ok()?
        .as_nanos();
    Some(format!(
        "{} {} {mtime}",
        env!("CARGO_PKG_VERSION"),
        meta.len()
    ))
}

/// The identity of the warm process for `index` and `model` (both canonical) of this build.
pub fn identity(build: String, index: &Path, model: Option<&Path>) -> WarmIdentity {
    WarmIdentity {
        protocol: WARM_PROTOCOL,
        build,
        index: index.display().to_string(),
        model: model.map(|m| m.display().to_string()),
    }
}

/// `request` (with `--approx`) as the warm process receives it.
pub fn to_wire(request: &LocateRequest, approx: bool) -> WarmLocate {
    WarmLocate {
        turns: request.turns.clone(),
        scan: request.scan.clone(),
        top: request.top,
        rerank: request.rerank.to_string(),
        temperature: request.temperature,
        approx,
        suggest: request.suggest,
        answers: request.answers.clone(),
        asked: request.asked.clone(),
        pooling: request.pooling.to_string(),
    }
}

/// The engine's request (and `--approx`) from the wire.
pub fn from_wire(w: WarmLocate) -> Result<(LocateRequest, bool), String> {
    let request = LocateRequest {
        turns: w.turns,
        scan: w.scan,
        top: w.top,
        rerank: w.rerank.parse().map_err(|e| format!("rerank: {e}"))?,
        temperature: w.temperature,
        pooling: w.pooling.parse()?,
        negation: NegationMode::Read,
        suggest: w.suggest,
        answers: w.answers,
        asked: w.asked,
    };
    Ok((request, w.approx))
}

#[cfg(test)]
mod tests {
    use super::*;
    use vlloc::locate::Answer;
    use vlloc::rerank::RerankMode;
    use vlloc::search::Pooling;

    #[test]
    fn a_request_crosses_the_wire_whole() {
        let request = LocateRequest {
            turns: vec!["a hall".into(), "no".into()],
            scan: Some("s".into()),
            top: 0,
            rerank: "within:2.5".parse::<RerankMode>().unwrap(),
            temperature: 0.5,
            pooling: Pooling::Mean,
            negation: NegationMode::Read,
            suggest: 3,
            answers: vec![Answer {
                category: "table".into(),
                yes: false,
            }],
            asked: vec![None, Some("mirror".into())],
        };
        let json = serde_json::to_string(&to_wire(&request, true)).unwrap();
        let (back, approx) = from_wire(serde_json::from_str(&json).unwrap()).unwrap();
        assert!(approx);
        assert_eq!(format!("{back:?}"), format!("{request:?}"));
    }
}
