//! Reader of query files: JSON Lines of `{"scan", "view", "text" or "turns", optional "id",
//! "kind" and "negated"}`.
//!
//! Used by `vlloc eval`; `vlloc synth` writes them. Three kinds of query (`"kind"`):
//! `"single"` (one description, the default for a line with `"text"`), `"dialogue"` (a list
//! of utterances about the same place, `"turns"`, the default for a line with `"turns"`) and
//! `"negation"` (a description that says what is *not* there; `"negated"` may name it).
//! A line has exactly one of `"text"` and `"turns"`. Blank lines are skipped; a query without
//! an id gets `line-<n>`. Every error names the file and the line.
use std::borrow::Cow;
use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::error::{DatasetError, describe_json_error, read_text};

/// The largest query file read (a million descriptions fit in far less).
pub const MAX_FILE_BYTES: u64 = 1 << 30;

/// The longest text or turn, in characters: the engine's tokenizer limit
/// (`vlloc::model::tokenize::MAX_TEXT_CHARS`), so a file that passes here encodes.
pub const MAX_TEXT_CHARS: usize = 4096;

/// The most turns one dialogue query may have (WAY dialogues have a handful).
pub const MAX_TURNS: usize = 32;

/// What kind of query a line is, so evaluation can report the kinds apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum QueryKind {
    /// One description.
    Single,
    /// Several utterances about the same place, as a person adds details.
    Dialogue,
    /// A description that also says what is not in view ("there is no piano").
    Negation,
}

impl QueryKind {
    /// The name used in query files.
    pub fn as_str(self) -> &'static str {
        match self {
            QueryKind::Single => "single",
            QueryKind::Dialogue => "dialogue",
            QueryKind::Negation => "negation",
        }
    }
}

/// One description (or dialogue) of a known place.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Query {
    /// Unique id within the file.
    pub id: String,
    /// Scan the person is in.
    pub scan: String,
    /// The view they are at (the target).
    pub view: String,
    /// Which kind of query this is.
    pub kind: QueryKind,
    /// What they said: one entry for a `"text"` line, the turns in order for `"turns"`.
    /// Never empty.
    pub turns: Vec<String>,
    /// For a negation query, what it says is absent, when the file names it.
    pub negated: Option<String>,
}

impl Query {
    /// A single-description query.
    pub fn single(id: &str, scan: &str, view: &str, text: &str) -> Query {
        Query {
            id: id.to_string(),
            scan: scan.to_string(),
            view: view.to_string(),
            kind: QueryKind::Single,
            turns: vec![text.to_string()],
            negated: None,
        }
    }

    /// The whole query as one text: the description itself for a `"text"` line, the turns
    /// joined with a space for a dialogue (what an evaluation without turn fusion encodes).
    pub fn text(&self) -> Cow<'_, str> {
        match self.turns.as_slice() {
            [one] => Cow::Borrowed(one.as_str()),
            turns => Cow::Owned(turns.join(" ")),
        }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawQuery {
    scan: String,
    view: String,
    #[serde(default)]
    text: Option<String>,
    #[serde(default)]
    turns: Option<Vec<String>>,
    #[serde(default)]
    kind: Option<String>,
    #[serde(default)]
    negated: Option<String>,
    #[serde(default)]
    id: Option<serde_json::Value>,
}

/// Reads a query file.
pub fn read_queries(path: &Path) -> Result<Vec<Query>, DatasetError> {
    parse_queries(&read_text(path, MAX_FILE_BYTES)?, path)
}

/// Checks one text or turn against the length bound.
fn check_len(what: &str, s: &str) -> Result<(), String> {
    let chars = s.chars().count();
    if chars > MAX_TEXT_CHARS {
        return Err(format!(
            "{what} has {chars} characters, over the limit of {MAX_TEXT_CHARS}"
        ));
    }
    Ok(())
}

/// The kind and turns of a line, or what is wrong with them.
fn kind_and_turns(raw: &RawQuery) -> Result<(QueryKind, Vec<String>), String> {
    let kind = match raw.kind.as_deref() {
        None => None,
        Some("single") => Some(QueryKind::Single),
        Some("dialogue") => Some(QueryKind::Dialogue),
        Some("negation") => Some(QueryKind::Negation),
        Some(other) => {
            return Err(format!(
                "unknown `kind` {other:?} (expected \"single\", \"dialogue\" or \"negation\")"
            ));
        }
    };
    match (&raw.text, &raw.turns) {
        (Some(_), Some(_)) => Err("a query has either `text` or `turns`, not both".into()),
        (None, None) => Err("missing field `text` (or `turns`)".into()),
        (Some(text), None) => {
            check_len("`text`", text)?;
            match kind.unwrap_or(QueryKind::Single) {
                QueryKind::Dialogue => Err("a \"dialogue\" query needs `turns`, not `text`".into()),
                k => Ok((k, vec![text.clone()])),
            }
        }
        (None, Some(turns)) => {
            if turns.is_empty() {
                return Err("`turns` is empty".into());
            }
            if turns.len() > MAX_TURNS {
                return Err(format!(
                    "`turns` has {} entries, over the limit of {MAX_TURNS}",
                    turns.len()
                ));
            }
            for (k, t) in turns.iter().enumerate() {
                if t.trim().is_empty() {
                    return Err(format!("turn {} is empty", k + 1));
                }
                check_len(&format!("turn {}", k + 1), t)?;
            }
            match kind.unwrap_or(QueryKind::Dialogue) {
                QueryKind::Dialogue => Ok((QueryKind::Dialogue, turns.clone())),
                k => Err(format!(
                    "a \"{}\" query needs `text`, not `turns`",
                    k.as_str()
                )),
            }
        }
    }
}

/// Parses query JSON Lines; `path` only names the source in errors.
pub fn parse_queries(text: &str, path: &Path) -> Result<Vec<Query>, DatasetError> {
    let mut queries = Vec::new();
    let mut ids: HashMap<String, usize> = HashMap::new();
    for (i, line) in text.lines().enumerate() {
        let n = i + 1;
        if line.trim().is_empty() {
            continue;
        }
        let bad = |p: String| DatasetError::malformed(path, format!("line {n}: {p}"));
        let raw: RawQuery =
            serde_json::from_str(line).map_err(|e| bad(describe_json_error(line, &e)))?;
        let (kind, turns) = kind_and_turns(&raw).map_err(bad)?;
        if raw.negated.is_some() && kind != QueryKind::Negation {
            return Err(bad("`negated` is only for \"negation\" queries".into()));
        }
        if raw.negated.as_deref().is_some_and(|s| s.trim().is_empty()) {
            return Err(bad("`negated` is empty".into()));
        }
        let id = match raw.id {
            None | Some(serde_json::Value::Null) => format!("line-{n}"),
            Some(serde_json::Value::String(s)) => s,
            Some(serde_json::Value::Number(x)) => x.to_string(),
            Some(other) => {
                return Err(bad(format!(
                    "`id` must be a string or a number, found {other}"
                )));
            }
        };
        if let Some(first) = ids.insert(id.clone(), n) {
            return Err(bad(format!(
                "duplicate query id {id:?} (first on line {first})"
            )));
        }
        queries.push(Query {
            id,
            scan: raw.scan,
            view: raw.view,
            kind,
            turns,
            negated: raw.negated,
        });
    }
    Ok(queries)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Vec<Query>, DatasetError> {
        parse_queries(text, Path::new("q.jsonl"))
    }

    #[test]
    fn reads_ids_and_defaults() {
        let q = parse("{\"scan\":\"s\",\"view\":\"v\",\"text\":\"a bed\",\"id\":\"q1\"}\n\n{\"scan\":\"s\",\"view\":\"w\",\"text\":\"a sofa\"}\n{\"scan\":\"s\",\"view\":\"w\",\"text\":\"x\",\"id\":7}\n").unwrap();
        assert_eq!(q.len(), 3);
        assert_eq!(q[0].id, "q1");
        assert_eq!(q[1].id, "line-3");
        assert_eq!(q[2].id, "7");
    }

    #[test]
    fn errors_name_the_line() {
        let e = parse(
            "{\"scan\":\"s\",\"view\":\"v\",\"text\":\"a\"}\n{\"scan\":\"s\",\"text\":\"b\"}\n",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("q.jsonl: line 2") && e.contains("view"), "{e}");
        let e = parse("not json\n").unwrap_err().to_string();
        assert!(e.contains("line 1: invalid JSON"), "{e}");
        let e = parse("{\"scan\":\"s\",\"view\":\"v\",\"text\":\"a\",\"id\":1}\n{\"scan\":\"s\",\"view\":\"v\",\"text\":\"a\",\"id\":\"1\"}\n").unwrap_err().to_string();
        assert!(e.contains("duplicate query id"), "{e}");
        let e = parse("{\"scan\":\"s\",\"view\":\"v\",\"txt\":\"a\"}\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 1"), "{e}");
    }

    #[test]
    fn reads_kinds_and_turns() {
        let q = parse(concat!(
            "{\"id\":\"a\",\"scan\":\"s\",\"view\":\"v\",\"text\":\"a bed\"}\n",
            "{\"id\":\"b\",\"scan\":\"s\",\"view\":\"v\",\"turns\":[\"a bedroom\",\"blue walls\"],\"kind\":\"dialogue\"}\n",
            "{\"id\":\"c\",\"scan\":\"s\",\"view\":\"v\",\"turns\":[\"a bedroom\"]}\n",
            "{\"id\":\"d\",\"scan\":\"s\",\"view\":\"v\",\"text\":\"A bed. No piano here.\",\"kind\":\"negation\",\"negated\":\"piano\"}\n",
        ))
        .unwrap();
        assert_eq!(q[0], Query::single("a", "s", "v", "a bed"));
        assert_eq!(q[0].text(), "a bed");
        assert_eq!(q[1].kind, QueryKind::Dialogue);
        assert_eq!(q[1].turns, ["a bedroom", "blue walls"]);
        assert_eq!(q[1].text(), "a bedroom blue walls");
        assert_eq!(
            q[2].kind,
            QueryKind::Dialogue,
            "turns default to a dialogue"
        );
        assert_eq!(q[3].kind, QueryKind::Negation);
        assert_eq!(q[3].negated.as_deref(), Some("piano"));
    }

    #[test]
    fn each_bad_kind_or_turn_is_an_error_naming_file_and_line() {
        let long = "x".repeat(MAX_TEXT_CHARS + 1);
        let many = vec!["\"t\""; MAX_TURNS + 1].join(",");
        let cases: Vec<(String, &str)> = vec![
            ("\"text\":\"a\",\"turns\":[\"b\"]".into(), "not both"),
            (String::new(), "missing field `text` (or `turns`)"),
            ("\"turns\":[]".into(), "`turns` is empty"),
            ("\"turns\":[\"a\",\" \"]".into(), "turn 2 is empty"),
            ("\"turns\":[\"a\",\"\"]".into(), "turn 2 is empty"),
            (format!("\"turns\":[{many}]"), "over the limit of 32"),
            (
                format!("\"turns\":[\"{long}\"]"),
                "turn 1 has 4097 characters",
            ),
            (format!("\"text\":\"{long}\""), "`text` has 4097 characters"),
            ("\"turns\":[\"a\",3]".into(), "invalid"),
            ("\"turns\":\"a\"".into(), "invalid"),
            (
                "\"text\":\"a\",\"kind\":\"chat\"".into(),
                "unknown `kind` \"chat\"",
            ),
            (
                "\"text\":\"a\",\"kind\":\"dialogue\"".into(),
                "needs `turns`",
            ),
            (
                "\"turns\":[\"a\"],\"kind\":\"single\"".into(),
                "needs `text`",
            ),
            (
                "\"turns\":[\"a\"],\"kind\":\"negation\"".into(),
                "needs `text`",
            ),
            (
                "\"text\":\"a\",\"negated\":\"bed\"".into(),
                "only for \"negation\"",
            ),
            (
                "\"text\":\"a\",\"kind\":\"negation\",\"negated\":\"\"".into(),
                "`negated` is empty",
            ),
        ];
        for (fields, want) in cases {
            let sep = if fields.is_empty() { "" } else { "," };
            let text = format!(
                "{{\"scan\":\"s\",\"view\":\"v\",\"text\":\"ok\"}}\n{{\"scan\":\"s\",\"view\":\"v\"{sep}{fields}}}\n"
            );
            let e = parse(&text).unwrap_err().to_string();
            assert!(e.starts_with("q.jsonl: line 2: "), "{fields}: {e}");
            assert!(e.contains(want), "{fields}: {e}");
        }
    }
}
