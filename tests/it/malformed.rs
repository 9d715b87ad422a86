//! Malformed datasets through the CLI: a clear error naming the file, exit 2, never a panic.
use std::path::Path;

use crate::util::{run_err, run_ok, tempdir};

const SCAN: &str = "TESTSCAN001";
const CONNECTIVITY: &str = r#"[{"image_id":"0a1b2c3d4e5f60718293a4b5c6d7e8f9","pose":[1,0,0,0.5,0,0,1,-1.2,0,-1,0,1.5,0,0,0,1],"included":true,"visible":[false,true,true],"unobstructed":[false,true,false],"height":1.52},{"image_id":"ffeeddccbbaa99887766554433221100","pose":[0,0,1,2.5,-1,0,0,-1.2,0,-1,0,1.6,0,0,0,1],"included":true,"visible":[true,false,false],"unobstructed":[true,false,true],"height":1.55},{"image_id":"123456789abcdef0123456789abcdef0","pose":[1,0,0,2.6,0,0,1,-1.1,0,-1,0,1.6,0,0,0,1],"included":false,"visible":[true,false,false],"unobstructed":[false,true,false],"height":1.50}]"#;
const HOUSE: &str = "ASCII 1.1
H  -  -  0 3 0 0 0 0 0 2 0  1  0 0 0 0 0  -3.2 -4.1 -0.05  6.8 5.3 2.9  0 0 0 0 0
L  0  2  -  1.6 0.6 0  -3.2 -4.1 -0.05  6.8 5.3 2.9  0 0 0 0 0
R  0 0  0 0  k  0.6 -1.5 0.01  -0.9 -4 0.01  2 1 2.6  2.59  0 0 0 0
R  1 0  0 0  h  4.4 0.6 0.02  2 -4 0.02  6.8 5.3 2.9  2.88  0 0 0 0
P  0a1b2c3d4e5f60718293a4b5c6d7e8f9  0 0  0  0.5 -1.2 1.5  0 0 0 0 0
P  ffeeddccbbaa99887766554433221100  1 1  0  2.5 -1.2 1.6  0 0 0 0 0
P  123456789abcdef0123456789abcdef0  2 -1  0  2.6 -1.1 1.6  0 0 0 0 0
";

/// Writes a one-scan dataset and returns (temp dir, data dir path).
fn dataset(connectivity: &str, house: Option<&str>) -> (tempfile::TempDir, String) {
    let dir = tempdir();
    let root = dir.path();
    std::fs::create_dir_all(root.join("connectivity")).unwrap();
    std::fs::write(
        root.join(format!("connectivity/{SCAN}_connectivity.json")),
        connectivity,
    )
    .unwrap();
    if let Some(house) = house {
        let seg = root.join(SCAN).join("house_segmentations");
        std::fs::create_dir_all(&seg).unwrap();
        std::fs::write(seg.join(format!("{SCAN}.house")), house).unwrap();
    }
    let data = root.to_str().unwrap().to_string();
    (dir, data)
}

fn info_err(connectivity: &str, house: Option<&str>) -> String {
    let (_dir, data) = dataset(connectivity, house);
    run_err(&["info", "--data", &data])
}

fn names_connectivity(e: &str) -> bool {
    e.contains(&format!("{SCAN}_connectivity.json"))
}

#[test]
fn the_valid_example_reads() {
    let (_dir, data) = dataset(CONNECTIVITY, Some(HOUSE));
    let out = run_ok(&["info", "--data", &data, "--json"]);
    assert_eq!(
        out.trim(),
        r#"{"scans":[{"scan":"TESTSCAN001","views":2,"excluded":1,"edges":1,"regions":2,"components":1}]}"#
    );
}

#[test]
fn invalid_json() {
    let e = info_err(&CONNECTIVITY[..200], None);
    assert!(names_connectivity(&e) && e.contains("invalid JSON"), "{e}");
}

#[test]
fn wrong_pose_length() {
    let e = info_err(&CONNECTIVITY.replacen("[1,0,0,0.5,", "[1,0,0.5,", 1), None);
    assert!(
        names_connectivity(&e) && e.contains("record 0") && e.contains("pose has 15 numbers"),
        "{e}"
    );
}

#[test]
fn non_finite_numbers() {
    for bad in ["NaN", "Infinity", "1e400"] {
        let e = info_err(&CONNECTIVITY.replacen("-1.2", bad, 1), None);
        assert!(
            names_connectivity(&e) && e.contains("non-finite number"),
            "{bad}: {e}"
        );
    }
    let e = info_err(
        CONNECTIVITY,
        Some(&HOUSE.replace("4.4 0.6 0.02", "4.4 inf 0.02")),
    );
    assert!(
        e.contains(".house") && e.contains("line 5") && e.contains("non-finite"),
        "{e}"
    );
}

#[test]
fn unobstructed_of_wrong_length() {
    let e = info_err(
        &CONNECTIVITY.replacen(
            r#""unobstructed":[true,false,true]"#,
            r#""unobstructed":[true,false,true,false]"#,
            1,
        ),
        None,
    );
    assert!(
        names_connectivity(&e)
            && e.contains("`unobstructed` has 4 entries but the file has 3 records"),
        "{e}"
    );
}

#[test]
fn asymmetric_unobstructed() {
    let e = info_err(
        &CONNECTIVITY.replacen(
            r#""unobstructed":[true,false,true]"#,
            r#""unobstructed":[false,false,true]"#,
            1,
        ),
        None,
    );
    assert!(
        names_connectivity(&e) && e.contains("asymmetric") && e.contains("record 0 -> 1"),
        "{e}"
    );
}

#[test]
fn unknown_region_code() {
    let e = info_err(CONNECTIVITY, Some(&HOUSE.replace("  h  4.4", "  Q  4.4")));
    assert!(
        e.contains(&format!("{SCAN}.house"))
            && e.contains("line 5")
            && e.contains("unknown region label code \"Q\""),
        "{e}"
    );
}

#[test]
fn panorama_line_naming_a_missing_region() {
    let e = info_err(
        CONNECTIVITY,
        Some(&HOUSE.replace("  1 1  0  2.5", "  1 5  0  2.5")),
    );
    assert!(
        e.contains(&format!("{SCAN}.house")) && e.contains("names region 5, which does not exist"),
        "{e}"
    );
}

#[test]
fn duplicate_view_ids() {
    let e = info_err(
        &CONNECTIVITY.replacen(
            "123456789abcdef0123456789abcdef0",
            "ffeeddccbbaa99887766554433221100",
            1,
        ),
        None,
    );
    assert!(
        names_connectivity(&e)
            && e.contains("duplicate view id ffeeddccbbaa99887766554433221100 in records 1 and 2"),
        "{e}"
    );
}

#[test]
fn missing_dataset_and_scan() {
    let dir = tempdir();
    let e = run_err(&["info", "--data", dir.path().to_str().unwrap()]);
    assert!(e.contains("no connectivity/ folder"), "{e}");
    let (_d, data) = dataset(CONNECTIVITY, None);
    let e = run_err(&["info", "--data", &data, "--scan", "NOPE"]);
    assert!(
        e.contains("NOPE_connectivity.json") && e.contains("no connectivity file"),
        "{e}"
    );
    assert!(Path::new(&data).exists());
}
