//! Reader of query files: JSON Lines of `{"scan", "view", "text", optional "id"}`.
//!
//! Used by `vlloc eval`; `vlloc synth` writes them. Blank lines are skipped; a query
//! without an id gets `line-<n>`.
use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::error::{DatasetError, describe_json_error, read_text};

/// The largest query file read (a million descriptions fit in far less).
pub const MAX_FILE_BYTES: u64 = 1 << 30;

/// One description of a known place.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Query {
    /// Unique id within the file.
    pub id: String,
    /// Scan the person is in.
    pub scan: String,
    /// The view they are at (the target).
    pub view: String,
    /// What they said.
    pub text: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawQuery {
    scan: String,
    view: String,
    text: String,
    #[serde(default)]
    id: Option<serde_json::Value>,
}

/// Reads a query file.
pub fn read_queries(path: &Path) -> Result<Vec<Query>, DatasetError> {
    parse_queries(&read_text(path, MAX_FILE_BYTES)?, path)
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
            text: raw.text,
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
}
