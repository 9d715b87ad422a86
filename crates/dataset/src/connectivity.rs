//! Reader of Matterport3DSimulator navigation graphs, `connectivity/<scan>_connectivity.json`.
//!
//! Produces the raw records (one per panorama, in file order) and, from them, the included
//! views and navigable edges exactly as the simulator's `NavGraph.cpp` and the R2R evaluation
//! define them: i–j is an edge iff `included[i] && included[j] && unobstructed[i][j]`, i ≠ j,
//! weighted by the 3-D Euclidean distance between the pose translations. Used by
//! [`crate::Dataset::load_scan`] and by `vlloc synth --graph-from`.
use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::error::{DatasetError, describe_json_error, read_text};

/// The largest connectivity file read (the largest of the 90 real scans is 1.5 MB).
pub const MAX_FILE_BYTES: u64 = 64 << 20;

/// One element of a connectivity file: a panorama, included in the graph or not.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewRecord {
    /// Panorama id (the skybox file prefix), 32 lowercase hex characters in Matterport3D.
    pub image_id: String,
    /// Camera-to-world 4x4 matrix, row-major; the translation is entries 3, 7 and 11.
    pub pose: [f64; 16],
    /// Whether the simulator's graph contains this view (overlapping duplicates are not).
    pub included: bool,
    /// Which other views can be seen from here (not used for navigation; the lines of sight
    /// of [`crate::Scan::sight`]).
    #[serde(default)]
    pub visible: Vec<bool>,
    /// Which other views can be walked to directly.
    pub unobstructed: Vec<bool>,
    /// Estimated camera height above the floor, in metres (informational).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub height: Option<f64>,
}

impl ViewRecord {
    /// The camera centre `(pose[3], pose[7], pose[11])`, in metres, z up.
    pub fn position(&self) -> [f64; 3] {
        [self.pose[3], self.pose[7], self.pose[11]]
    }
}

/// Reads and validates a connectivity file.
pub fn read_connectivity(path: &Path) -> Result<Vec<ViewRecord>, DatasetError> {
    let text = read_text(path, MAX_FILE_BYTES)?;
    parse_connectivity(&text, path)
}

/// Parses and validates connectivity JSON; `path` only names the source in errors.
///
/// Rejected: invalid JSON, non-finite numbers, a pose that is not 16 numbers, `visible` or
/// `unobstructed` whose length is not the number of records, asymmetric `unobstructed`,
/// duplicate or unusable view ids.
pub fn parse_connectivity(text: &str, path: &Path) -> Result<Vec<ViewRecord>, DatasetError> {
    let values: Vec<serde_json::Value> = serde_json::from_str(text)
        .map_err(|e| DatasetError::malformed(path, describe_json_error(text, &e)))?;
    let n = values.len();
    let mut records = Vec::with_capacity(n);
    for (i, value) in values.into_iter().enumerate() {
        let record = parse_record(value, n)
            .map_err(|problem| DatasetError::malformed(path, format!("record {i}: {problem}")))?;
        records.push(record);
    }
    check_unique_ids(&records).map_err(|p| DatasetError::malformed(path, p))?;
    check_symmetric(&records).map_err(|p| DatasetError::malformed(path, p))?;
    Ok(records)
}

fn parse_record(value: serde_json::Value, n: usize) -> Result<ViewRecord, String> {
    let id_hint = value
        .get("image_id")
        .and_then(|v| v.as_str())
        .map(|s| format!(" (view {s})"))
        .unwrap_or_default();
    if let Some(pose) = value.get("pose").and_then(|p| p.as_array())
        && pose.len() != 16
    {
        return Err(format!(
            "pose has {} numbers, expected 16 (a row-major 4x4 matrix){id_hint}",
            pose.len()
        ));
    }
    let record: ViewRecord = serde_json::from_value(value).map_err(|e| format!("{e}{id_hint}"))?;
    check_view_id(&record.image_id)?;
    if let Some(bad) = record.pose.iter().position(|x| !x.is_finite()) {
        return Err(format!("pose entry {bad} is not finite{id_hint}"));
    }
    if let Some(h) = record.height
        && !h.is_finite()
    {
        return Err(format!("height is not finite{id_hint}"));
    }
    if record.unobstructed.len() != n {
        return Err(format!(
            "`unobstructed` has {} entries but the file has {n} records{id_hint}",
            record.unobstructed.len()
        ));
    }
    if !record.visible.is_empty() && record.visible.len() != n {
        return Err(format!(
            "`visible` has {} entries but the file has {n} records{id_hint}",
            record.visible.len()
        ));
    }
    Ok(record)
}

/// View ids become file names (panoramas, skybox faces), so they must be plain tokens.
pub(crate) fn check_view_id(id: &str) -> Result<(), String> {
    if id.is_empty() {
        return Err("empty image_id".into());
    }
    if !id
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
    {
        return Err(format!(
            "image_id {id:?} has characters other than letters, digits, '_' and '-'"
        ));
    }
    Ok(())
}

fn check_unique_ids(records: &[ViewRecord]) -> Result<(), String> {
    let mut seen: HashMap<&str, usize> = HashMap::with_capacity(records.len());
    for (i, r) in records.iter().enumerate() {
        if let Some(first) = seen.insert(r.image_id.as_str(), i) {
            return Err(format!(
                "duplicate view id {} in records {first} and {i}",
                r.image_id
            ));
        }
    }
    Ok(())
}

fn check_symmetric(records: &[ViewRecord]) -> Result<(), String> {
    for (i, a) in records.iter().enumerate() {
        for (j, b) in records.iter().enumerate().skip(i + 1) {
            if a.unobstructed[j] != b.unobstructed[i] {
                return Err(format!(
                    "`unobstructed` is asymmetric: record {i} -> {j} is {} but {j} -> {i} is {} \
                     (views {} and {})",
                    a.unobstructed[j], b.unobstructed[i], a.image_id, b.image_id
                ));
            }
        }
    }
    Ok(())
}

/// Navigable edges between records, as `(record_i, record_j, metres)` with i < j.
pub fn navigable_edges(records: &[ViewRecord]) -> Vec<(usize, usize, f64)> {
    let mut edges = Vec::new();
    for (i, a) in records.iter().enumerate() {
        if !a.included {
            continue;
        }
        for (j, b) in records.iter().enumerate().skip(i + 1) {
            if b.included && a.unobstructed[j] {
                edges.push((i, j, euclidean(a.position(), b.position())));
            }
        }
    }
    edges
}

/// 3-D distance in metres (z included, as R2R's `load_nav_graphs`).
pub fn euclidean(a: [f64; 3], b: [f64; 3]) -> f64 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

/// Writes records in the real layout: one JSON array on a single line, no trailing newline.
pub fn write_connectivity(records: &[ViewRecord], out: impl std::io::Write) -> std::io::Result<()> {
    serde_json::to_writer(out, records).map_err(std::io::Error::other)
}

#[cfg(test)]
mod tests {
    use super::*;

    const EXAMPLE: &str = r#"[{"image_id":"0a1b2c3d4e5f60718293a4b5c6d7e8f9","pose":[1,0,0,0.5,0,0,1,-1.2,0,-1,0,1.5,0,0,0,1],"included":true,"visible":[false,true,true],"unobstructed":[false,true,false],"height":1.52},
 {"image_id":"ffeeddccbbaa99887766554433221100","pose":[0,0,1,2.5,-1,0,0,-1.2,0,-1,0,1.6,0,0,0,1],"included":true,"visible":[true,false,false],"unobstructed":[true,false,true],"height":1.55},
 {"image_id":"123456789abcdef0123456789abcdef0","pose":[1,0,0,2.6,0,0,1,-1.1,0,-1,0,1.6,0,0,0,1],"included":false,"visible":[true,false,false],"unobstructed":[false,true,false],"height":1.50}]"#;

    fn parse(text: &str) -> Result<Vec<ViewRecord>, DatasetError> {
        parse_connectivity(text, Path::new("x_connectivity.json"))
    }

    fn err(text: &str) -> String {
        parse(text).unwrap_err().to_string()
    }

    #[test]
    fn formats_md_example_gives_one_edge() {
        let records = parse(EXAMPLE).unwrap();
        assert_eq!(records.len(), 3);
        assert_eq!(records[1].position(), [2.5, -1.2, 1.6]);
        let edges = navigable_edges(&records);
        assert_eq!(edges.len(), 1, "view 2 is excluded, so 1-2 is no edge");
        assert_eq!((edges[0].0, edges[0].1), (0, 1));
        assert!((edges[0].2 - 2.002498).abs() < 1e-6);
    }

    #[test]
    fn lines_of_sight_join_included_views_either_record_names() {
        // Record 1 sees record 0 only; record 0 sees 1 and the excluded 2.
        let records = parse(EXAMPLE).unwrap();
        let scan = crate::Scan::from_records("x", &records, None);
        assert_eq!(scan.sight, vec![(0, 1)]);
        // One direction is enough.
        let one_way = EXAMPLE.replacen(
            r#""visible":[false,true,true]"#,
            r#""visible":[false,false,false]"#,
            1,
        );
        let scan = crate::Scan::from_records("x", &parse(&one_way).unwrap(), None);
        assert_eq!(scan.sight, vec![(0, 1)]);
        let none = one_way.replacen(
            r#""visible":[true,false,false],"unobstructed":[true,false,true]"#,
            r#""visible":[false,false,false],"unobstructed":[true,false,true]"#,
            1,
        );
        let scan = crate::Scan::from_records("x", &parse(&none).unwrap(), None);
        assert!(scan.sight.is_empty());
    }

    #[test]
    fn integer_literals_in_pose_are_accepted() {
        let records = parse(EXAMPLE).unwrap();
        assert_eq!(records[0].pose[15], 1.0);
    }

    #[test]
    fn invalid_json_names_file_and_position() {
        let e = err(r#"[{"image_id": "a", "pose": [1,2"#);
        assert!(e.contains("x_connectivity.json"), "{e}");
        assert!(e.contains("invalid JSON"), "{e}");
        assert!(e.contains("line 1"), "{e}");
    }

    #[test]
    fn nan_and_infinity_are_called_non_finite() {
        for bad in ["NaN", "Infinity", "-Infinity", "1e999"] {
            let text = EXAMPLE.replacen("0.5", bad, 1);
            let e = err(&text);
            assert!(e.contains("non-finite number"), "{bad}: {e}");
            assert!(
                e.contains(&format!("`{bad}`")),
                "the whole number is named: {e}"
            );
        }
    }

    #[test]
    fn a_missing_field_is_not_called_invalid_json() {
        let e = err(r#"[{"image_id": "a", "included": true}]"#);
        assert!(
            e.contains("missing field `pose`") && !e.contains("invalid JSON"),
            "{e}"
        );
    }

    #[test]
    fn wrong_pose_length() {
        let text = EXAMPLE.replacen("[1,0,0,0.5,", "[0,0,0.5,", 1);
        let e = err(&text);
        assert!(
            e.contains("record 0") && e.contains("pose has 15 numbers"),
            "{e}"
        );
    }

    #[test]
    fn unobstructed_of_wrong_length() {
        let text = EXAMPLE.replacen(
            r#""unobstructed":[true,false,true]"#,
            r#""unobstructed":[true,false]"#,
            1,
        );
        let e = err(&text);
        assert!(
            e.contains("record 1") && e.contains("`unobstructed` has 2 entries"),
            "{e}"
        );
    }

    #[test]
    fn asymmetric_unobstructed() {
        let text = EXAMPLE.replacen(
            r#""unobstructed":[false,true,false]"#,
            r#""unobstructed":[false,true,true]"#,
            1,
        );
        let e = err(&text);
        assert!(
            e.contains("asymmetric") && e.contains("record 0 -> 2"),
            "{e}"
        );
    }

    #[test]
    fn duplicate_view_ids() {
        let text = EXAMPLE.replacen(
            "ffeeddccbbaa99887766554433221100",
            "0a1b2c3d4e5f60718293a4b5c6d7e8f9",
            1,
        );
        let e = err(&text);
        assert!(
            e.contains("duplicate view id") && e.contains("records 0 and 1"),
            "{e}"
        );
    }

    #[test]
    fn missing_field_and_bad_id() {
        let e = err(&EXAMPLE.replacen(r#""included":true,"#, "", 1));
        assert!(e.contains("record 0") && e.contains("included"), "{e}");
        let e = err(&EXAMPLE.replacen("0a1b2c3d4e5f60718293a4b5c6d7e8f9", "../etc/passwd", 1));
        assert!(e.contains("image_id"), "{e}");
    }

    #[test]
    fn round_trips_through_writer() {
        let records = parse(EXAMPLE).unwrap();
        let mut out = Vec::new();
        write_connectivity(&records, &mut out).unwrap();
        let again = parse(std::str::from_utf8(&out).unwrap()).unwrap();
        assert_eq!(records, again);
    }
}
