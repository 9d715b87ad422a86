//! `vlloc verify` on a real index (the small real scans, the tiny CLIP, two generations so
//! that the previous one's segments are kept): a clean index passes and nothing is written;
//! then one kind of damage per test, each reported as a problem naming the file (exit 1), or
//! as a warning for leftovers (exit 0).
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use serde::Deserialize;

use crate::util::{SMALL_SCANS, image_dataset, index_tiny, run, run_err, tempdir};

#[derive(Deserialize, Debug)]
#[serde(deny_unknown_fields)]
struct Report {
    index: PathBuf,
    live_generation: Option<i64>,
    segments: usize,
    rows: u64,
    bytes: u64,
    graphs: usize,
    problems: usize,
    warnings: usize,
    findings: Vec<Finding>,
}

#[derive(Deserialize, Debug)]
#[serde(deny_unknown_fields)]
struct Finding {
    severity: String,
    check: String,
    file: PathBuf,
    message: String,
}

/// A pristine index, built once per run of the tests (under Cargo's scratch directory for
/// integration tests, so that nothing is left in /tmp): generation 1 from one set of
/// panoramas, generation 2 from another, so that both generations' segments are kept (3
/// scans each) and g2 has its graph.
fn pristine() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("verify-pristine");
        if dir.exists() {
            std::fs::remove_dir_all(&dir).unwrap();
        }
        let idx = dir.join("index");
        for seed in [1, 2] {
            let data = image_dataset(&dir.join(format!("v{seed}")), &SMALL_SCANS, seed);
            index_tiny(data.to_str().unwrap(), idx.to_str().unwrap());
        }
        dir
    })
}

/// A fresh copy of the pristine index, to damage.
fn index_copy() -> (tempfile::TempDir, PathBuf) {
    let dir = tempdir();
    let idx = dir.path().join("index");
    copy_dir(&pristine().join("index"), &idx);
    (dir, idx)
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
}

/// Every file under `dir` (relative path, bytes) and every directory (no bytes).
fn contents(dir: &Path) -> BTreeMap<PathBuf, Option<Vec<u8>>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let path = entry.unwrap().path();
            let rel = path.strip_prefix(dir).unwrap().to_path_buf();
            if path.is_dir() {
                out.insert(rel, None);
                stack.push(path);
            } else {
                out.insert(rel, Some(std::fs::read(&path).unwrap()));
            }
        }
    }
    out
}

/// `vlloc verify --index IDX [--json]`: (exit status, stdout); asserts nothing was written.
fn verify(idx: &Path, json: bool) -> (i32, String) {
    let before = contents(idx);
    let mut args = vec!["verify", "--index", idx.to_str().unwrap()];
    if json {
        args.push("--json");
    }
    let out = run(&args);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(
        contents(idx) == before,
        "vlloc verify changed {}",
        idx.display()
    );
    (
        out.status.code().unwrap(),
        String::from_utf8(out.stdout).unwrap(),
    )
}

fn report(idx: &Path) -> (i32, Report) {
    let (code, out) = verify(idx, true);
    (code, serde_json::from_str(&out).unwrap())
}

/// The one finding of `check`, asserting the exit status and that the finding names `file`
/// (a path ending so) and says `says`; the text output has it on one line too.
fn expect(idx: &Path, code: i32, check: &str, file: &str, says: &str) -> Report {
    let (status, r) = report(idx);
    let found: Vec<&Finding> = r.findings.iter().filter(|f| f.check == check).collect();
    assert!(
        found
            .iter()
            .any(|f| f.file.ends_with(file) && f.message.contains(says)),
        "no {check} finding on {file} saying {says:?}: {:#?}",
        r.findings
    );
    assert_eq!(status, code, "{:#?}", r.findings);
    let (status, text) = verify(idx, false);
    assert_eq!(status, code);
    assert!(
        text.lines()
            .any(|l| l.contains(file) && l.contains(says) && l.contains(check)),
        "{text}"
    );
    r
}

/// The live generation's segment of the first small scan.
fn live_segment(idx: &Path) -> PathBuf {
    idx.join(format!("vectors/{}-g2.vec", SMALL_SCANS[0]))
}

fn flip(path: &Path, at: usize) {
    let mut bytes = std::fs::read(path).unwrap();
    bytes[at] ^= 0xff;
    std::fs::write(path, bytes).unwrap();
}

fn sql(idx: &Path, statement: &str) {
    let conn = rusqlite::Connection::open(idx.join("catalog.sqlite")).unwrap();
    // As a careless hand would: without the foreign-key enforcement vlloc turns on.
    conn.execute_batch(&format!("PRAGMA foreign_keys = OFF; {statement}"))
        .unwrap();
}

#[test]
fn a_clean_index_verifies_and_nothing_is_written() {
    let (_dir, idx) = index_copy();
    let (code, r) = report(&idx);
    assert_eq!(code, 0, "{:#?}", r.findings);
    assert!(r.findings.is_empty(), "{:#?}", r.findings);
    assert_eq!((r.problems, r.warnings), (0, 0));
    assert_eq!(r.index, idx);
    assert_eq!(r.live_generation, Some(2));
    // Both generations' segments (the previous is kept for readers still using it).
    assert_eq!((r.segments, r.rows, r.graphs), (6, 62, 1));
    assert!(r.bytes > 62 * 48 * 4);
    let (code, text) = verify(&idx, false);
    assert_eq!(code, 0);
    let summary = format!(
        "{}: live generation 2; checked the catalog, 6 segments (62 rows, {:.1} KiB) and 1 HNSW graph: no problems",
        idx.display(),
        r.bytes as f64 / 1024.0
    );
    assert_eq!(text.trim(), summary);
}

#[test]
fn a_damaged_phrase_vector_is_reported_and_the_previous_schema_is_a_warning() {
    let (_dir, idx) = index_copy();
    let model = "(SELECT value FROM index_config WHERE key = 'model')";
    sql(
        &idx,
        &format!(
            "INSERT INTO phrase_vectors VALUES ({model}, 'a mirror', zeroblob(48 * 4));
             INSERT INTO phrase_vectors VALUES ({model}, 'a sofa', zeroblob(12));"
        ),
    );
    let r = expect(
        &idx,
        1,
        "catalog-consistency",
        "catalog.sqlite",
        "2 phrase vector(s) of the index's model are damaged (\"a mirror\": norm 0.0000, not 1; \"a sofa\": 3 values, not 48)",
    );
    assert_eq!(r.problems, 1, "{:#?}", r.findings);

    // A catalog of the schema before phrase vectors is read as it is: a warning.
    sql(
        &idx,
        "ALTER TABLE objects DROP COLUMN a0x; ALTER TABLE objects DROP COLUMN a0y;
         ALTER TABLE objects DROP COLUMN a0z; ALTER TABLE objects DROP COLUMN a1x;
         ALTER TABLE objects DROP COLUMN a1y; ALTER TABLE objects DROP COLUMN a1z;
         DROP TABLE sight; ALTER TABLE objects DROP COLUMN rx; ALTER TABLE objects DROP COLUMN ry;
         ALTER TABLE objects DROP COLUMN rz; DROP TABLE phrase_vectors; PRAGMA user_version = 3;",
    );
    let r = expect(
        &idx,
        0,
        "catalog-schema",
        "catalog.sqlite",
        "schema version 3, older than this vlloc's (6): readers read it as it is",
    );
    assert_eq!((r.problems, r.warnings), (0, 1), "{:#?}", r.findings);
}

#[test]
fn flipped_bytes_in_a_segment_fail_its_checksum() {
    let (_dir, idx) = index_copy();
    let seg = live_segment(&idx);
    flip(&seg, 128 + 100);
    let name = seg.file_name().unwrap().to_str().unwrap();
    let r = expect(&idx, 1, "segment-checksum", name, "the data is damaged");
    assert_eq!(r.problems, 1, "{:#?}", r.findings);
}

#[test]
fn a_truncated_segment_is_reported() {
    let (_dir, idx) = index_copy();
    let seg = live_segment(&idx);
    let bytes = std::fs::read(&seg).unwrap();
    std::fs::write(&seg, &bytes[..bytes.len() - 10]).unwrap();
    let name = seg.file_name().unwrap().to_str().unwrap();
    expect(&idx, 1, "segment-header", name, "truncated");
}

#[test]
fn a_damaged_header_is_reported() {
    let (_dir, idx) = index_copy();
    let seg = live_segment(&idx);
    flip(&seg, 0);
    let name = seg.file_name().unwrap().to_str().unwrap();
    expect(&idx, 1, "segment-header", name, "bad magic");
    // A header that still parses but names another model than the index's.
    let other = idx.join(format!("vectors/{}-g2.vec", SMALL_SCANS[1]));
    flip(&other, 40);
    let name = other.file_name().unwrap().to_str().unwrap();
    expect(&idx, 1, "segment-catalog", name, "model fingerprint");
    // The header's checksum field itself.
    let third = idx.join(format!("vectors/{}-g2.vec", SMALL_SCANS[2]));
    flip(&third, 64);
    let name = third.file_name().unwrap().to_str().unwrap();
    expect(&idx, 1, "segment-checksum", name, "the header's checksum");
}

#[test]
fn a_deleted_segment_is_reported() {
    let (_dir, idx) = index_copy();
    // A segment of the previous generation: still recorded, so still checked.
    let seg = idx.join(format!("vectors/{}-g1.vec", SMALL_SCANS[0]));
    std::fs::remove_file(&seg).unwrap();
    let name = seg.file_name().unwrap().to_str().unwrap();
    expect(&idx, 1, "segment-missing", name, "missing");
}

#[test]
fn an_overwritten_catalog_page_is_reported() {
    let (_dir, idx) = index_copy();
    let catalog = idx.join("catalog.sqlite");
    // The root page of segment_views: a page in the middle of the file that SQLite reads.
    let page: u64 = rusqlite::Connection::open(&catalog)
        .unwrap()
        .query_row(
            "SELECT rootpage FROM sqlite_master WHERE name = 'segment_views'",
            [],
            |r| r.get(0),
        )
        .unwrap();
    let mut bytes = std::fs::read(&catalog).unwrap();
    let at = (page as usize - 1) * 4096;
    assert!(at > 0 && at + 4096 < bytes.len());
    bytes[at..at + 4096].fill(0xa5);
    std::fs::write(&catalog, &bytes).unwrap();
    expect(&idx, 1, "catalog-integrity", "catalog.sqlite", "");
    let (_, text) = verify(&idx, false);
    assert!(
        text.contains("malformed") || text.contains("integrity"),
        "{text}"
    );
}

#[test]
fn rows_deleted_from_the_catalog_are_reported() {
    let (_dir, idx) = index_copy();
    let file = format!("vectors/{}-g2.vec", SMALL_SCANS[0]);
    sql(&idx, &format!("DELETE FROM segments WHERE file = '{file}'"));
    expect(
        &idx,
        1,
        "catalog-foreign-keys",
        "catalog.sqlite",
        "refers to a missing row of segments",
    );
    // The segment file the catalog no longer records is a leftover.
    let r = expect(
        &idx,
        1,
        "stray-file",
        &file,
        "no segment the catalog records",
    );
    assert!(
        r.findings
            .iter()
            .any(|f| f.check == "stray-file" && f.severity == "warning")
    );
}

#[test]
fn a_view_missing_from_the_catalog_is_reported() {
    let (_dir, idx) = index_copy();
    let scan = SMALL_SCANS[1];
    sql(
        &idx,
        &format!(
            "DELETE FROM views WHERE scan = '{scan}' AND ord = (SELECT max(ord) FROM views WHERE scan = '{scan}')"
        ),
    );
    expect(
        &idx,
        1,
        "catalog-consistency",
        "catalog.sqlite",
        &format!("scan {scan} has 10 in views"),
    );
}

#[test]
fn a_line_of_sight_to_a_view_that_does_not_exist_is_reported() {
    let (_dir, idx) = index_copy();
    let scan = SMALL_SCANS[1];
    sql(&idx, &format!("INSERT INTO sight VALUES ('{scan}', 3, 99)"));
    expect(
        &idx,
        1,
        "catalog-consistency",
        "catalog.sqlite",
        &format!("scan {scan}: line of sight 3-99 does not join two of its"),
    );
}

#[test]
fn impossible_box_radii_are_reported_and_an_annotation_without_sight_or_sizes_is_a_warning() {
    let (_dir, idx) = index_copy();
    let scan = SMALL_SCANS[1];
    let object = |radii: &str| {
        format!(
            "INSERT INTO objects (scan, ord, region_index, name, mpcat40, x, y, z, rx, ry, rz) \
             VALUES ('{scan}', 0, NULL, 'piano', 'furniture', 1, 2, 1, {radii})"
        )
    };
    sql(&idx, &object("0.5, -1, 0.5"));
    expect(
        &idx,
        1,
        "catalog-consistency",
        "catalog.sqlite",
        &format!("scan {scan}: object 0 has box radii [0.5, -1.0, 0.5]"),
    );
    sql(&idx, "DELETE FROM objects");
    sql(&idx, &object("0.5, 1, 0.5"));
    sql(
        &idx,
        "UPDATE objects SET a0x = 1, a0y = 0, a0z = 0, a1x = 2, a1y = 0, a1z = 0",
    );
    expect(
        &idx,
        1,
        "catalog-consistency",
        "catalog.sqlite",
        &format!("scan {scan}: object 0 has box axes [[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]"),
    );
    // Part of a box stored, the rest NULL: read as no box (or aligned), and reported.
    for half in [
        "UPDATE objects SET a0x = NULL, a0y = NULL, a0z = NULL, a1x = NULL, a1y = NULL, a1z = NULL, ry = NULL",
        "UPDATE objects SET a0x = 1, a0y = 0, a0z = 0, a1x = 0, a1y = 1, a1z = NULL",
    ] {
        sql(&idx, "DELETE FROM objects");
        sql(&idx, &object("0.5, 1, 0.5"));
        sql(&idx, half);
        expect(
            &idx,
            1,
            "catalog-consistency",
            "catalog.sqlite",
            &format!(
                "1 object(s) have part of their box radii or axes stored, the rest NULL (first: scan {scan}, object 0)"
            ),
        );
    }
    sql(&idx, "DELETE FROM objects");
    sql(&idx, &object("NULL, NULL, NULL"));
    sql(&idx, &format!("DELETE FROM sight WHERE scan = '{scan}'"));
    let r = expect(
        &idx,
        0,
        "catalog-consistency",
        "catalog.sqlite",
        &format!("scan {scan} has annotated objects but no lines of sight and no object sizes"),
    );
    assert!(
        r.findings.iter().all(|f| f.severity == "warning"),
        "{:#?}",
        r.findings
    );
}

#[test]
fn an_index_without_a_single_vector_verifies_without_a_panic() {
    // The real graphs alone: every view lacks its panorama, so the HNSW graph has no point.
    let dir = tempdir();
    let idx = crate::util::index_without_vectors(dir.path());
    assert!(idx.join("hnsw/g1/manifest.json").exists());
    let (status, r) = report(&idx);
    assert!(
        r.findings.iter().all(|f| f.check != "hnsw-corrupt"),
        "{:#?}",
        r.findings
    );
    assert!(status == 0 || status == 1, "{status}: {:#?}", r.findings);
}

#[test]
fn a_damaged_or_deleted_graph_file_is_reported() {
    let (_dir, idx) = index_copy();
    let g2 = idx.join("hnsw/g2");
    let data = g2.join("graph.hnsw.data");
    let len = std::fs::metadata(&data).unwrap().len() as usize;
    flip(&data, len / 2);
    expect(
        &idx,
        1,
        "hnsw-corrupt",
        "hnsw/g2/graph.hnsw.data",
        "the manifest says",
    );
    std::fs::remove_file(g2.join("graph.hnsw.graph")).unwrap();
    expect(
        &idx,
        1,
        "hnsw-corrupt",
        "hnsw/g2/graph.hnsw.graph",
        "missing",
    );
    // No graph at all is only a warning: `--approx` searches exactly.
    std::fs::remove_dir_all(&g2).unwrap();
    let r = expect(&idx, 0, "hnsw-missing", "hnsw/g2", "searches exactly");
    assert_eq!((r.problems, r.warnings, r.graphs), (0, 1, 0));
}

#[test]
fn a_graph_of_other_vectors_is_reported() {
    let (_dir, idx) = index_copy();
    let manifest = idx.join("hnsw/g2/manifest.json");
    let text = std::fs::read_to_string(&manifest).unwrap();
    let stale = text.replacen(
        &format!("{}-g2.vec", SMALL_SCANS[0]),
        &format!("{}-g1.vec", SMALL_SCANS[0]),
        1,
    );
    assert_ne!(stale, text);
    std::fs::write(&manifest, stale).unwrap();
    expect(
        &idx,
        1,
        "hnsw-stale",
        "hnsw/g2/manifest.json",
        "was built from",
    );
}

#[test]
fn leftovers_of_a_killed_writer_are_warnings() {
    let (_dir, idx) = index_copy();
    let tmp = format!("vectors/.{}-g3.vec.tmp-4242", SMALL_SCANS[0]);
    std::fs::write(idx.join(&tmp), b"partial").unwrap();
    std::fs::create_dir(idx.join("hnsw/.g3.tmp-4242")).unwrap();
    std::fs::write(idx.join("vectors/old-g0.vec"), b"old").unwrap();
    let r = expect(&idx, 0, "stray-file", &tmp, "temporary file");
    expect(
        &idx,
        0,
        "stray-file",
        "hnsw/.g3.tmp-4242",
        "unfinished graph",
    );
    expect(
        &idx,
        0,
        "stray-file",
        "vectors/old-g0.vec",
        "no segment the catalog records",
    );
    assert_eq!((r.problems, r.warnings), (0, 3), "{:#?}", r.findings);
    let (_, text) = verify(&idx, false);
    assert!(
        text.trim_end().ends_with("0 problems and 3 warnings"),
        "{text}"
    );
}

#[test]
fn no_index_is_a_usage_error() {
    let dir = tempdir();
    let e = run_err(&["verify", "--index", dir.path().to_str().unwrap()]);
    assert!(
        e.contains("not a vlloc index") && e.contains("catalog.sqlite"),
        "{e}"
    );
    let missing = dir.path().join("nope");
    let e = run_err(&["verify", "--index", missing.to_str().unwrap()]);
    assert!(
        e.contains("nope") && e.contains("no such index directory"),
        "{e}"
    );
}
