//! Reader of `facts.jsonl`, the ground truth `vlloc synth` writes beside its queries: per
//! view, the room it is in and what the renderer actually drew in its panorama.
//!
//! One JSON object per line: `{"scan", "view", "room_type", "region_index", "level",
//! "visible", "objects", "wall", "floor"}`; `visible` holds mpcat40 category names and
//! `objects` the finer object names, both sorted and without repeats. Read by the
//! calibration of "is X visible from this view" and by question asking; blank lines are
//! skipped; every error names the file and the line.
use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::error::{DatasetError, describe_json_error, read_text};

/// The largest facts file read (a line is a few hundred bytes; a million views fit).
pub const MAX_FILE_BYTES: u64 = 1 << 30;

/// The longest name or phrase in a facts line, in characters.
pub const MAX_NAME_CHARS: usize = 256;

/// The most names in one `visible` or `objects` list (the synthetic catalogue has ~40).
pub const MAX_NAMES: usize = 1024;

/// What one view of a synthetic building shows.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewFacts {
    /// The scan.
    pub scan: String,
    /// The view id.
    pub view: String,
    /// The room's Matterport region name ("bathroom", "living room", ...).
    pub room_type: String,
    /// The room's region index in the scan's `.house` file.
    pub region_index: usize,
    /// The room's level index.
    pub level: usize,
    /// mpcat40 category names drawn in the panorama (not occluded), sorted.
    pub visible: Vec<String>,
    /// Object names drawn in the panorama ("piano", "coat rack"), sorted: finer than the
    /// mpcat40 categories, which lump a piano and a coat rack together as "furniture".
    #[serde(default)]
    pub objects: Vec<String>,
    /// The walls as descriptions name them ("blue walls with white stripes").
    pub wall: String,
    /// The floor as descriptions name it ("grey floor tiles").
    pub floor: String,
}

/// Reads a facts file.
pub fn read_facts(path: &Path) -> Result<Vec<ViewFacts>, DatasetError> {
    parse_facts(&read_text(path, MAX_FILE_BYTES)?, path)
}

/// Checks a list of names: non-empty, bounded, sorted without repeats.
fn check_names(field: &str, names: &[String]) -> Result<(), String> {
    if names.len() > MAX_NAMES {
        return Err(format!(
            "`{field}` has {} names, over the limit of {MAX_NAMES}",
            names.len()
        ));
    }
    for (k, n) in names.iter().enumerate() {
        check_name(field, n)?;
        if k > 0 && names[k - 1] >= *n {
            return Err(format!(
                "`{field}` is not sorted without repeats ({:?} before {n:?})",
                names[k - 1]
            ));
        }
    }
    Ok(())
}

fn check_name(field: &str, s: &str) -> Result<(), String> {
    if s.trim().is_empty() {
        return Err(format!("`{field}` has an empty name"));
    }
    if s.chars().count() > MAX_NAME_CHARS {
        return Err(format!(
            "`{field}` has a name over {MAX_NAME_CHARS} characters"
        ));
    }
    Ok(())
}

/// Parses facts JSON Lines; `path` only names the source in errors.
pub fn parse_facts(text: &str, path: &Path) -> Result<Vec<ViewFacts>, DatasetError> {
    let mut facts = Vec::new();
    let mut seen: HashMap<(String, String), usize> = HashMap::new();
    for (i, line) in text.lines().enumerate() {
        let n = i + 1;
        if line.trim().is_empty() {
            continue;
        }
        let bad = |p: String| DatasetError::malformed(path, format!("line {n}: {p}"));
        let f: ViewFacts =
            serde_json::from_str(line).map_err(|e| bad(describe_json_error(line, &e)))?;
        for (field, s) in [
            ("scan", &f.scan),
            ("view", &f.view),
            ("room_type", &f.room_type),
            ("wall", &f.wall),
            ("floor", &f.floor),
        ] {
            check_name(field, s).map_err(bad)?;
        }
        check_names("visible", &f.visible).map_err(bad)?;
        check_names("objects", &f.objects).map_err(bad)?;
        if let Some(first) = seen.insert((f.scan.clone(), f.view.clone()), n) {
            return Err(bad(format!(
                "view {} of scan {} again (first on line {first})",
                f.view, f.scan
            )));
        }
        facts.push(f);
    }
    Ok(facts)
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"{"scan":"s","view":"v","room_type":"bedroom","region_index":2,"level":0,"visible":["bed","window"],"objects":["bed","window"],"wall":"blue walls","floor":"grey carpet"}"#;

    fn parse(text: &str) -> Result<Vec<ViewFacts>, DatasetError> {
        parse_facts(text, Path::new("facts.jsonl"))
    }

    #[test]
    fn reads_a_line() {
        let f = parse(&format!("{GOOD}\n\n")).unwrap();
        assert_eq!(f.len(), 1);
        assert_eq!(f[0].region_index, 2);
        assert_eq!(f[0].visible, ["bed", "window"]);
        assert_eq!(f[0].floor, "grey carpet");
    }

    #[test]
    fn each_error_names_file_and_line() {
        let cases: Vec<(String, &str)> = vec![
            ("not json".into(), "invalid JSON"),
            (GOOD.replace("\"level\":0,", ""), "level"),
            (
                GOOD.replace("\"level\":0", "\"level\":-1"),
                "expected usize",
            ),
            (GOOD.replace("\"wall\"", "\"walls\""), "walls"),
            (
                GOOD.replace("[\"bed\",\"window\"],\"o", "[\"window\",\"bed\"],\"o"),
                "not sorted",
            ),
            (
                GOOD.replace("[\"bed\",\"window\"],\"o", "[\"bed\",\"bed\"],\"o"),
                "not sorted",
            ),
            (
                GOOD.replace("[\"bed\",\"window\"],\"o", "[\"\"],\"o"),
                "empty name",
            ),
            (
                GOOD.replace("\"bedroom\"", "\" \""),
                "`room_type` has an empty name",
            ),
            (
                GOOD.replace("\"bedroom\"", &format!("\"{}\"", "x".repeat(300))),
                "over 256",
            ),
            (GOOD.to_string(), "again (first on line 1)"),
        ];
        for (line, want) in cases {
            let e = parse(&format!("{GOOD}\n{line}\n")).unwrap_err().to_string();
            assert!(e.starts_with("facts.jsonl: line 2: "), "{line}: {e}");
            assert!(e.contains(want), "{line}: {e}");
        }
    }

    #[test]
    fn reads_a_file_and_refuses_what_is_not_one() {
        let dir = std::env::temp_dir().join(format!("vlloc-facts-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("facts.jsonl");
        std::fs::write(&p, format!("{GOOD}\n")).unwrap();
        assert_eq!(read_facts(&p).unwrap().len(), 1);
        std::fs::write(&p, b"\xff\n").unwrap();
        assert!(
            read_facts(&p)
                .unwrap_err()
                .to_string()
                .contains("not UTF-8")
        );
        let e = read_facts(&dir).unwrap_err().to_string();
        assert!(e.contains("not a regular file"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
