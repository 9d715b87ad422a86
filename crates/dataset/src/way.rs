//! Reader of the Where Are You? (WAY) dataset's LED data files, `{split}_data.json`.
//!
//! A file is one JSON array of episodes, each a dialogue between a Locator and an Observer
//! who stands somewhere in a Matterport3D scan (Hahn et al., *Where Are You? Localization
//! from Embodied Dialog*, 2020). vlloc reads, per episode:
//!
//! - `episodeId` (a string, or a number written as its decimal text): unique in the file;
//! - `scanName`: the scan;
//! - `dialogArray`: the messages in order, alternating Locator and Observer and starting
//!   with the Locator, so the Observer's descriptions are the entries at 0-based indices
//!   1, 3, 5, ... (../shared/docs/conversation.md);
//! - `finalLocation.viewPoint` (the target view) and `finalLocation.floor` (its level index,
//!   an integer or a string of one, as the authors' loader `str()`s it).
//!
//! Every other field (`socketId`, `navPath`, `detailedNavPath`, `pixel_coord`, ...) is
//! ignored. Each episode becomes one [`WayQuery`] whose turns are the Observer's messages.
//!
//! Rejected, with the file, the episode's index and its id in the message: a file that is not
//! a JSON array of objects, a missing or mistyped field, a `dialogArray` entry that is not a
//! string, a view or scan name that cannot be a file name, a duplicate episode id, and an
//! episode with no Observer message that says anything. The test split has no
//! `finalLocation`, so it is refused too: there is nothing to localise against.
//!
//! Skipped, and counted in [`WayQuery::empty_turns_dropped`]: an Observer message that is
//! empty or only whitespace (nothing to encode; the episode keeps its other turns). The
//! Locator's messages are not used, but must still be strings, so that a file whose
//! alternation is broken is not read with the roles swapped silently.
use std::collections::HashMap;
use std::path::Path;

use serde_json::Value;

use super::error::{DatasetError, describe_json_error, read_text};

/// The largest WAY data file read (the train split, navigation paths included, is tens of MB).
pub const MAX_FILE_BYTES: u64 = 256 << 20;

/// The LED splits as the dataset names its files (`{split}_data.json`).
pub const SPLITS: [&str; 4] = ["train", "valSeen", "valUnseen", "test"];

/// One episode as a localisation query: the Observer's messages about one place.
#[derive(Debug, Clone, PartialEq)]
pub struct WayQuery {
    /// `episodeId`, unique within the file.
    pub id: String,
    /// `scanName`: the scan the Observer is in.
    pub scan: String,
    /// `finalLocation.viewPoint`: the view they are at (the target).
    pub view: String,
    /// `finalLocation.floor`: the level index of the target.
    pub floor: i64,
    /// The Observer's messages (`dialogArray` entries 1, 3, 5, ...), in order, as written.
    pub turns: Vec<String>,
    /// Observer messages left out because they were empty or only whitespace.
    pub empty_turns_dropped: usize,
}

/// Reads a WAY/LED data file (`{split}_data.json`).
pub fn read_way(path: &Path) -> Result<Vec<WayQuery>, DatasetError> {
    parse_way(&read_text(path, MAX_FILE_BYTES)?, path)
}

/// Parses a WAY/LED data file's JSON; `path` only names the source in errors.
pub fn parse_way(text: &str, path: &Path) -> Result<Vec<WayQuery>, DatasetError> {
    let value: Value = serde_json::from_str(text)
        .map_err(|e| DatasetError::malformed(path, describe_json_error(text, &e)))?;
    let Value::Array(episodes) = value else {
        return Err(DatasetError::malformed(
            path,
            format!(
                "expected a JSON array of episodes, found {}",
                kind_of(&value)
            ),
        ));
    };
    let mut queries = Vec::with_capacity(episodes.len());
    let mut first_index: HashMap<String, usize> = HashMap::with_capacity(episodes.len());
    for (i, episode) in episodes.iter().enumerate() {
        let query = parse_episode(episode).map_err(|problem| {
            let id = episode
                .get("episodeId")
                .and_then(episode_id)
                .map(|id| format!(" (episodeId {id:?})"))
                .unwrap_or_default();
            DatasetError::malformed(path, format!("episode {i}{id}: {problem}"))
        })?;
        if let Some(first) = first_index.insert(query.id.clone(), i) {
            return Err(DatasetError::malformed(
                path,
                format!(
                    "episode {i}: duplicate episodeId {:?} (first in episode {first})",
                    query.id
                ),
            ));
        }
        queries.push(query);
    }
    Ok(queries)
}

fn parse_episode(episode: &Value) -> Result<WayQuery, String> {
    let Value::Object(fields) = episode else {
        return Err(format!("expected an object, found {}", kind_of(episode)));
    };
    let field = |name: &str| fields.get(name).ok_or_else(|| format!("no `{name}`"));
    let id_value = field("episodeId")?;
    let id = episode_id(id_value).ok_or_else(|| {
        format!(
            "`episodeId` must be a string or a number, found {}",
            kind_of(id_value)
        )
    })?;
    if id.trim().is_empty() {
        return Err("empty `episodeId`".into());
    }
    let scan = plain_name(field("scanName")?, "scanName")?;
    let location = match fields.get("finalLocation") {
        None | Some(Value::Null) => {
            return Err("no `finalLocation` (the test split has no targets: \
                 use train, valSeen or valUnseen)"
                .into());
        }
        Some(Value::Object(location)) => location,
        Some(other) => {
            return Err(format!(
                "`finalLocation` must be an object, found {}",
                kind_of(other)
            ));
        }
    };
    let view = plain_name(
        location
            .get("viewPoint")
            .ok_or("no `finalLocation.viewPoint`")?,
        "finalLocation.viewPoint",
    )?;
    let floor = floor_index(location.get("floor").ok_or("no `finalLocation.floor`")?)?;
    let (turns, empty_turns_dropped) = observer_turns(field("dialogArray")?)?;
    Ok(WayQuery {
        id,
        scan,
        view,
        floor,
        turns,
        empty_turns_dropped,
    })
}

/// The Observer's messages: odd 0-based indices, because the Locator speaks first.
fn observer_turns(dialog: &Value) -> Result<(Vec<String>, usize), String> {
    let Value::Array(messages) = dialog else {
        return Err(format!(
            "`dialogArray` must be an array of messages, found {}",
            kind_of(dialog)
        ));
    };
    let mut turns = Vec::with_capacity(messages.len() / 2);
    let mut dropped = 0;
    for (i, message) in messages.iter().enumerate() {
        let Value::String(text) = message else {
            return Err(format!(
                "`dialogArray` entry {i} must be a string, found {}",
                kind_of(message)
            ));
        };
        let observer = i % 2 == 1;
        if !observer {
            continue;
        }
        if text.trim().is_empty() {
            dropped += 1;
        } else {
            turns.push(text.clone());
        }
    }
    if turns.is_empty() {
        let observer_messages = messages.len() / 2;
        return Err(if observer_messages == 0 {
            format!(
                "`dialogArray` has {} message(s) and no Observer message (entries 1, 3, 5, ...)",
                messages.len()
            )
        } else {
            format!("all {observer_messages} Observer message(s) of `dialogArray` are empty")
        });
    }
    Ok((turns, dropped))
}

/// `episodeId` as text: a string as it is, a number as its decimal text.
fn episode_id(value: &Value) -> Option<String> {
    match value {
        Value::String(s) => Some(s.clone()),
        Value::Number(n) => Some(n.to_string()),
        _ => None,
    }
}

/// Scan and view names become file names (panoramas, `.house` files), so they must be plain
/// tokens, as connectivity's `image_id` must.
fn plain_name(value: &Value, name: &str) -> Result<String, String> {
    let Value::String(s) = value else {
        return Err(format!(
            "`{name}` must be a string, found {}",
            kind_of(value)
        ));
    };
    if s.is_empty() {
        return Err(format!("empty `{name}`"));
    }
    if !s
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
    {
        return Err(format!(
            "`{name}` {s:?} has characters other than letters, digits, '_' and '-'"
        ));
    }
    Ok(s.clone())
}

/// `finalLocation.floor`: an integer, or a string holding one.
fn floor_index(value: &Value) -> Result<i64, String> {
    let parsed = match value {
        Value::Number(n) => n.as_i64(),
        Value::String(s) => s.trim().parse::<i64>().ok(),
        _ => None,
    };
    parsed.ok_or_else(|| {
        format!(
            "`finalLocation.floor` must be an integer level index, found {}",
            match value {
                Value::Number(n) => n.to_string(),
                Value::String(s) => format!("{s:?}"),
                other => kind_of(other).to_string(),
            }
        )
    })
}

fn kind_of(value: &Value) -> &'static str {
    match value {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture() -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/way/valUnseen_data.json")
    }

    fn parse(text: &str) -> Result<Vec<WayQuery>, DatasetError> {
        parse_way(text, Path::new("valUnseen_data.json"))
    }

    fn err(text: &str) -> String {
        parse(text).unwrap_err().to_string()
    }

    /// One episode with `fields` replacing or adding to a valid one's.
    fn episode(fields: &str) -> String {
        let mut base: serde_json::Map<String, Value> = serde_json::from_str(
            r#"{"episodeId": "e1", "scanName": "zsNo4HB9uLZ",
                "dialogArray": ["where are you?", "in a bedroom"],
                "finalLocation": {"viewPoint": "abc123", "floor": 0}}"#,
        )
        .unwrap();
        let extra: serde_json::Map<String, Value> = serde_json::from_str(fields).unwrap();
        for (k, v) in extra {
            if v == Value::String("<absent>".into()) {
                base.remove(&k);
            } else {
                base.insert(k, v);
            }
        }
        format!("[{}]", Value::Object(base))
    }

    #[test]
    fn reads_the_fixture_file_with_observer_turns_at_odd_indices() {
        let queries = read_way(&fixture()).unwrap();
        assert_eq!(queries.len(), 3);
        let q = &queries[0];
        assert_eq!(q.id, "0f6a7b2c-ep1");
        assert_eq!(q.scan, "zsNo4HB9uLZ");
        assert_eq!(q.view, "1a2b3c4d5e6f708192a3b4c5d6e7f809");
        assert_eq!(q.floor, 1);
        assert_eq!(
            q.turns,
            [
                "I'm in a bedroom with a big bed and a blue rug.",
                "There is a window on my left and a dresser in front of me.",
                "No, there is no TV.",
            ]
        );
        assert_eq!(q.empty_turns_dropped, 0);
        // A numeric id, a floor written as a string, a dialogue ending with the Locator.
        let q = &queries[1];
        assert_eq!(q.id, "4217");
        assert_eq!(q.floor, 0);
        assert_eq!(q.turns, ["standing in a hallway next to the stairs"]);
        // An empty Observer message is dropped and counted.
        let q = &queries[2];
        assert_eq!(q.turns, ["a kitchen with a marble island"]);
        assert_eq!(q.empty_turns_dropped, 1);
    }

    #[test]
    fn unknown_fields_are_ignored() {
        let q = parse(&episode(
            r#"{"socketId": "s", "navPath": ["a", "b"], "detailedNavPath": [["a"]],
                "finalLocation": {"viewPoint": "abc123", "floor": 2,
                                  "pixel_coord": [1, 2], "mesh_coord": [0.5, 1.5, 2.5]}}"#,
        ))
        .unwrap();
        assert_eq!(q[0].floor, 2);
        assert_eq!(q[0].turns, ["in a bedroom"]);
    }

    #[test]
    fn a_file_that_is_not_an_array_of_episodes_is_refused() {
        let e = err(r#"{"episodeId": "e1"}"#);
        assert!(
            e.contains("valUnseen_data.json") && e.contains("expected a JSON array of episodes"),
            "{e}"
        );
        let e = err("[1, 2]");
        assert!(
            e.contains("episode 0: expected an object, found a number"),
            "{e}"
        );
        let e = err("[{\"episodeId\": ");
        assert!(e.contains("invalid JSON"), "{e}");
        assert_eq!(parse("[]").unwrap(), []);
    }

    #[test]
    fn missing_fields_are_named() {
        for (field, expect) in [
            ("episodeId", "no `episodeId`"),
            ("scanName", "no `scanName`"),
            ("dialogArray", "no `dialogArray`"),
        ] {
            let e = err(&episode(&format!(r#"{{"{field}": "<absent>"}}"#)));
            assert!(e.contains("episode 0") && e.contains(expect), "{e}");
        }
        let e = err(&episode(r#"{"finalLocation": {"floor": 0}}"#));
        assert!(
            e.contains("episode 0 (episodeId \"e1\"): no `finalLocation.viewPoint`"),
            "{e}"
        );
        let e = err(&episode(r#"{"finalLocation": {"viewPoint": "abc123"}}"#));
        assert!(e.contains("no `finalLocation.floor`"), "{e}");
    }

    #[test]
    fn the_test_split_without_targets_is_refused_with_the_reason() {
        let e = err(&episode(r#"{"finalLocation": "<absent>"}"#));
        assert!(
            e.contains("no `finalLocation`") && e.contains("test split"),
            "{e}"
        );
        let e = err(&episode(r#"{"finalLocation": null}"#));
        assert!(e.contains("test split"), "{e}");
        let e = err(&episode(r#"{"finalLocation": [1]}"#));
        assert!(
            e.contains("`finalLocation` must be an object, found an array"),
            "{e}"
        );
    }

    #[test]
    fn mistyped_fields_are_refused() {
        let e = err(&episode(r#"{"episodeId": ["x"]}"#));
        assert!(
            e.contains("`episodeId` must be a string or a number, found an array"),
            "{e}"
        );
        let e = err(&episode(r#"{"episodeId": " "}"#));
        assert!(e.contains("empty `episodeId`"), "{e}");
        let e = err(&episode(r#"{"scanName": 7}"#));
        assert!(
            e.contains("`scanName` must be a string, found a number"),
            "{e}"
        );
        let e = err(&episode(r#"{"scanName": "../etc"}"#));
        assert!(e.contains("`scanName` \"../etc\" has characters"), "{e}");
        let e = err(&episode(
            r#"{"finalLocation": {"viewPoint": "", "floor": 0}}"#,
        ));
        assert!(e.contains("empty `finalLocation.viewPoint`"), "{e}");
        for floor in ["1.5", "\"first\"", "null", "-0.5"] {
            let e = err(&episode(&format!(
                r#"{{"finalLocation": {{"viewPoint": "abc123", "floor": {floor}}}}}"#
            )));
            assert!(
                e.contains("`finalLocation.floor` must be an integer level index"),
                "{floor}: {e}"
            );
        }
        let e = err(&episode(r#"{"dialogArray": "in a bedroom"}"#));
        assert!(
            e.contains("`dialogArray` must be an array of messages, found a string"),
            "{e}"
        );
    }

    #[test]
    fn non_string_messages_are_refused_whoever_speaks() {
        let e = err(&episode(
            r#"{"dialogArray": ["where?", "bedroom", 3, "ok"]}"#,
        ));
        assert!(
            e.contains("episode 0 (episodeId \"e1\"): `dialogArray` entry 2 must be a string, found a number"),
            "{e}"
        );
        let e = err(&episode(r#"{"dialogArray": ["where?", null]}"#));
        assert!(e.contains("entry 1 must be a string, found null"), "{e}");
    }

    #[test]
    fn an_episode_without_an_observer_turn_is_refused() {
        let e = err(&episode(r#"{"dialogArray": ["where are you?"]}"#));
        assert!(
            e.contains("`dialogArray` has 1 message(s) and no Observer message"),
            "{e}"
        );
        let e = err(&episode(r#"{"dialogArray": []}"#));
        assert!(e.contains("has 0 message(s)"), "{e}");
        let e = err(&episode(
            r#"{"dialogArray": ["where?", " ", "and now?", ""]}"#,
        ));
        assert!(
            e.contains("all 2 Observer message(s) of `dialogArray` are empty"),
            "{e}"
        );
    }

    #[test]
    fn duplicate_episode_ids_are_refused_with_both_indices() {
        let one = episode("{}");
        let one = &one[1..one.len() - 1];
        let numeric = one.replace("\"e1\"", "7");
        let text = format!("[{one}, {numeric}, {one}]");
        let e = err(&text);
        assert!(
            e.contains("episode 2: duplicate episodeId \"e1\" (first in episode 0)"),
            "{e}"
        );
        // A number and the same digits as a string are the same id.
        let text = format!("[{numeric}, {}]", one.replace("\"e1\"", "\"7\""));
        let e = err(&text);
        assert!(e.contains("duplicate episodeId \"7\""), "{e}");
    }

    #[test]
    fn files_are_read_bounded_and_named() {
        let dir = tempfile::tempdir().unwrap();
        let e = read_way(&dir.path().join("missing_data.json"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing_data.json"), "{e}");
        let e = read_way(dir.path()).unwrap_err().to_string();
        assert!(e.contains("not a regular file"), "{e}");
        let bad = dir.path().join("train_data.json");
        std::fs::write(&bad, b"[\xff]").unwrap();
        let e = read_way(&bad).unwrap_err().to_string();
        assert!(
            e.contains("train_data.json") && e.contains("not UTF-8"),
            "{e}"
        );
    }
}
