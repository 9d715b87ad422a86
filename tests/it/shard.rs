//! Sharded indexing and merge end to end with the tiny CLIP: `vlloc index --shard I/N
//! --bundle DIR` then `vlloc merge`, against one `vlloc index` run over the same scans.
//!
//! "Byte-identical" here means: the same files under `vectors/` with the same bytes (names
//! included where both indexes are new, so both commit generation 1), and the same catalog
//! content: every row of every table, compared as values, leaving out only what records when
//! a run happened (`ingested_at`, `created_at`, `started_at`, `committed_at`) and the run's
//! own summary (`generations.summary`, which says what kind of run it was and how long it
//! took). The SQLite file's bytes are not compared: page layout depends on the order of
//! writes and on free pages, which say nothing about what the index holds. Where the merged
//! index went through more generations than the reference (a killed merge leaves an aborted
//! one), the comparison is of the live generation's content: the scans' rows, each live
//! scan's segment (rows, CRC, view layout), its failures, the model and configuration.
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::Stdio;

use vlloc::store::index_dir::IndexReader;

use crate::util::{
    SMALL_SCANS, image_dataset, run, run_err, run_ok, tempdir, tiny_model, vlloc, write_panorama,
};

/// Four small real scans (8, 11, 12 and 20 views): over 2 shards 2 + 2, over 3 shards
/// 1 + 2 + 1 (`shard_of`'s pinned values).
const SCANS: [&str; 4] = [
    SMALL_SCANS[0],
    SMALL_SCANS[1],
    SMALL_SCANS[2],
    "8194nk5LbLH",
];

fn dataset(root: &Path, seed: u32) -> PathBuf {
    image_dataset(root, &SCANS, seed)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn model() -> String {
    tiny_model().to_str().unwrap().to_string()
}

/// `vlloc index` over every scan into `idx` (exit 0 or 1: a dataset may have bad images).
fn index_all(data: &Path, idx: &Path) {
    let m = model();
    let out = run(&[
        "index",
        "--data",
        s(data),
        "--all",
        "--model",
        &m,
        "--index",
        s(idx),
        "--batch",
        "4",
        "-q",
    ]);
    assert!(matches!(out.status.code(), Some(0 | 1)), "{out:?}");
}

fn bundle_args<'a>(data: &'a str, bundle: &'a str, shard: &'a str, m: &'a str) -> Vec<&'a str> {
    vec![
        "index", "--data", data, "--all", "--model", m, "--bundle", bundle, "--shard", shard,
        "--batch", "4", "--json",
    ]
}

/// Writes the N shard bundles of `data` under `dir/<name>-I`, returning their paths.
fn bundles(data: &Path, dir: &Path, name: &str, n: u32) -> Vec<PathBuf> {
    let m = model();
    (0..n)
        .map(|i| {
            let b = dir.join(format!("{name}-{i}"));
            let shard = format!("{i}/{n}");
            let out = run(&bundle_args(s(data), s(&b), &shard, &m));
            assert!(matches!(out.status.code(), Some(0 | 1)), "{out:?}");
            b
        })
        .collect()
}

/// `vlloc merge` as `tools/ray_index.py` runs it: with the bundles' model, so that it also
/// stores the question phrases `vlloc index` stores.
fn merge_args(idx: &Path, bundles: &[PathBuf]) -> Vec<String> {
    let mut a = vec!["merge".to_string(), "--model".into(), model()];
    a.extend(bare_merge_args(idx, bundles).into_iter().skip(1));
    a
}

/// `vlloc merge` without a model: for the refusals, which are about the bundles.
fn bare_merge_args(idx: &Path, bundles: &[PathBuf]) -> Vec<String> {
    let mut a = vec![
        "merge".to_string(),
        "--index".into(),
        s(idx).into(),
        "--json".into(),
    ];
    a.extend(bundles.iter().map(|b| s(b).to_string()));
    a
}

fn merge(idx: &Path, bundles: &[PathBuf]) -> serde_json::Value {
    let args = merge_args(idx, bundles);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let out = run(&args);
    assert!(matches!(out.status.code(), Some(0 | 1)), "{out:?}");
    serde_json::from_slice(&out.stdout).unwrap()
}

fn merge_err(idx: &Path, bundles: &[PathBuf]) -> String {
    let args = bare_merge_args(idx, bundles);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    run_err(&args)
}

/// The files of a directory tree: relative path -> length and sha256 of the bytes (so that
/// a difference prints short), `skip` folders left out.
fn tree(root: &Path, skip: &[&str]) -> BTreeMap<String, String> {
    fn walk(dir: &Path, root: &Path, skip: &[&str], out: &mut BTreeMap<String, String>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            let rel = path.strip_prefix(root).unwrap().display().to_string();
            if skip.contains(&rel.as_str()) {
                continue;
            }
            if path.is_dir() {
                walk(&path, root, skip, out);
            } else {
                use sha2::Digest;
                let bytes = std::fs::read(&path).unwrap();
                let sum = hex::encode(sha2::Sha256::digest(&bytes));
                out.insert(rel, format!("{} bytes, sha256 {sum}", bytes.len()));
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(root, root, skip, &mut out);
    out
}

/// Every scan's vector bytes in the live generation.
fn vector_bytes(index: &Path) -> BTreeMap<String, Vec<u8>> {
    let snap = IndexReader::open(index).unwrap().snapshot(None).unwrap();
    snap.scans
        .iter()
        .map(|(id, s)| {
            (
                id.clone(),
                s.vectors.encoded_rows(0, s.vectors.rows()).to_vec(),
            )
        })
        .collect()
}

fn rows(index: &Path, sql: &str) -> Vec<String> {
    let catalog = vlloc::store::Catalog::open_read_only(&index.join("catalog.sqlite")).unwrap();
    let conn = catalog.connection();
    let mut stmt = conn.prepare(sql).unwrap();
    let n = stmt.column_count();
    stmt.query_map([], |r| {
        Ok((0..n)
            .map(|i| match r.get_ref(i).unwrap() {
                rusqlite::types::ValueRef::Text(t) => String::from_utf8_lossy(t).into_owned(),
                other => format!("{other:?}"),
            })
            .collect::<Vec<_>>()
            .join("|"))
    })
    .unwrap()
    .map(Result::unwrap)
    .collect()
}

/// Every table's rows but for the times and run summaries (see the module docs).
fn catalog_dump(index: &Path) -> BTreeMap<String, Vec<String>> {
    let tables = rows(
        index,
        "SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name",
    );
    let volatile = [
        "ingested_at",
        "created_at",
        "started_at",
        "committed_at",
        "summary",
    ];
    tables
        .into_iter()
        .map(|t| {
            let columns: Vec<String> =
                rows(index, &format!("SELECT name FROM pragma_table_info('{t}')"))
                    .into_iter()
                    .filter(|c| !volatile.contains(&c.as_str()))
                    .collect();
            let list = columns.join(", ");
            let dump = rows(index, &format!("SELECT {list} FROM {t} ORDER BY {list}"));
            (t, dump)
        })
        .collect()
}

/// The live generation's content, independent of generation numbers and segment ids.
fn live_content(index: &Path) -> BTreeMap<String, Vec<String>> {
    let mut dump = catalog_dump(index);
    for t in [
        "generations",
        "segments",
        "segment_views",
        "generation_scans",
        "failures",
    ] {
        dump.remove(t);
    }
    let live = "(SELECT max(generation) FROM generations WHERE state = 'committed')";
    let segments = rows(
        index,
        &format!(
            "SELECT g.scan, s.rows, s.checksum, v.ord, v.view, v.content_hash, v.row_start, v.row_count
             FROM generation_scans g JOIN segments s USING (segment) JOIN segment_views v USING (segment)
             WHERE g.generation = {live} ORDER BY g.scan, v.ord"
        ),
    );
    let failures = rows(
        index,
        &format!(
            "SELECT scan, view, path, reason FROM failures WHERE generation = {live} ORDER BY scan, view"
        ),
    );
    dump.insert("live segments".into(), segments);
    dump.insert("live failures".into(), failures);
    dump
}

fn generation(index: &Path) -> i64 {
    IndexReader::open(index)
        .unwrap()
        .live_generation()
        .unwrap()
        .unwrap()
}

/// Damages the dataset's first scan: one empty panorama (a failure the index records).
fn break_one_panorama(data: &Path) {
    let dir = data.join(SCANS[0]).join("matterport_stitched_images");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    std::fs::write(&files[0], b"").unwrap();
}

#[test]
fn sharded_bundles_merge_to_the_bytes_of_one_run() {
    let dir = tempdir();
    let data = dataset(&dir.path().join("data"), 1);
    break_one_panorama(&data);
    let reference = dir.path().join("reference");
    index_all(&data, &reference);
    let want_vectors = tree(&reference.join("vectors"), &[]);
    let want_catalog = catalog_dump(&reference);
    assert_eq!(want_vectors.len(), SCANS.len());
    assert_eq!(
        want_catalog["views"].len(),
        8 + 11 + 12 + 20,
        "the dump reads the rows"
    );
    assert_eq!(want_catalog["failures"].len(), 1);
    for n in [2u32, 3] {
        let b = bundles(&data, dir.path(), &format!("of{n}"), n);
        for (k, order) in [b.clone(), b.iter().rev().cloned().collect()]
            .iter()
            .enumerate()
        {
            let idx = dir.path().join(format!("merged-{n}-{k}"));
            let summary = merge(&idx, order);
            assert_eq!(summary["scans"], SCANS.len(), "{summary}");
            assert_eq!(summary["failed"], 1, "{summary}");
            assert_eq!(summary["generation"], 1);
            assert_eq!(
                tree(&idx.join("vectors"), &[]),
                want_vectors,
                "{n} shards: vector files"
            );
            assert_eq!(catalog_dump(&idx), want_catalog, "{n} shards: catalog rows");
        }
    }
    // A merge of some of the shards says which are missing.
    let b = bundles(&data, dir.path(), "of3", 3);
    let args = merge_args(&dir.path().join("partial"), &b[..2]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let stderr = String::from_utf8_lossy(&run(&args).stderr).into_owned();
    assert!(
        stderr.contains("shard(s) 2 of 3 are not in this merge"),
        "{stderr}"
    );
    // The same through a locate: identical answers.
    let idx = dir.path().join("merged-3");
    merge(&idx, &bundles(&data, dir.path(), "of3", 3));
    let ask = |i: &Path| {
        run_ok(&[
            "locate",
            "--index",
            s(i),
            "--model",
            &model(),
            "--scan",
            SCANS[3],
            "--json",
            "a kitchen",
        ])
    };
    assert_eq!(ask(&idx), ask(&reference));
}

#[test]
fn an_empty_shard_is_a_bundle_too_and_the_shard_flags_are_checked() {
    let dir = tempdir();
    let data = dataset(&dir.path().join("data"), 1);
    let m = model();
    // gZ6f7yhEvPG is in shard 1 of 3: shard 0 of those scans is empty.
    let empty = dir.path().join("empty");
    let out: serde_json::Value = serde_json::from_str(&run_ok(&[
        "index",
        "--data",
        s(&data),
        "--scans",
        SCANS[0],
        "--model",
        &m,
        "--bundle",
        s(&empty),
        "--shard",
        "0/3",
        "--json",
    ]))
    .unwrap();
    assert_eq!(
        (out["scans"].as_u64(), out["views"].as_u64()),
        (Some(0), Some(0)),
        "{out}"
    );
    let idx = dir.path().join("index");
    let summary = merge(&idx, std::slice::from_ref(&empty));
    assert_eq!(summary["scans"], 0);
    let d = s(&data);
    for (args, says) in [
        (vec!["--shard", "3/3"], "shard 3 does not exist"),
        (vec!["--shard", "0/0"], "out of range"),
        (vec!["--shard", "0/70000"], "out of range: 1 to 65536"),
        (vec!["--shard", "x"], "expected I/N"),
    ] {
        let mut a = vec![
            "index",
            "--data",
            d,
            "--all",
            "--model",
            &m,
            "--bundle",
            s(&empty),
        ];
        a.extend(args);
        let e = run_err(&a);
        assert!(e.contains(says), "{e}");
    }
    let e = run_err(&[
        "index", "--data", d, "--all", "--model", &m, "--shard", "0/2",
    ]);
    assert!(e.contains("--bundle"), "{e}");
    let e = run_err(&[
        "index", "--data", d, "--all", "--model", &m, "--bundle", "b", "--index", "i",
    ]);
    assert!(e.contains("cannot be used with"), "{e}");
    let e = run_err(&["merge", "--index", s(&idx)]);
    assert!(e.contains("BUNDLE"), "{e}");
    // --strict: a bad panorama leaves the bundle unfinished, and says so.
    break_one_panorama(&data);
    let strict = dir.path().join("strict");
    let mut a = bundle_args(d, s(&strict), "1/3", &m);
    a.push("--strict");
    let e = run_err(&a);
    assert!(
        e.contains("--strict") && e.contains("the bundle is not finished"),
        "{e}"
    );
    assert!(!strict.join("manifest.json").exists());
    let out = run(&bundle_args(d, s(&strict), "1/3", &m));
    assert_eq!(
        out.status.code(),
        Some(1),
        "partial: one view without a vector"
    );
    assert!(strict.join("manifest.json").exists());
}

#[test]
fn a_finished_bundle_is_immutable_and_a_rerun_of_its_job_does_nothing() {
    let dir = tempdir();
    let data = dataset(&dir.path().join("data"), 1);
    let m = model();
    let b = dir.path().join("b");
    run_ok(&bundle_args(s(&data), s(&b), "1/2", &m));
    let before = tree(&b, &[]);
    assert!(before.contains_key("manifest.json"));
    assert!(
        !b.join("partial").exists(),
        "the resume journal is gone once finished"
    );
    let again: serde_json::Value =
        serde_json::from_str(&run_ok(&bundle_args(s(&data), s(&b), "1/2", &m))).unwrap();
    assert_eq!(again["already_complete"], true, "{again}");
    assert_eq!(again["indexed"], 0);
    assert_eq!(tree(&b, &[]), before, "nothing written");
    let e = run_err(&bundle_args(s(&data), s(&b), "0/2", &m));
    assert!(
        e.contains("already a finished bundle") && e.contains("shard 1/2"),
        "{e}"
    );
    // Shard 1 of 2 holds gZ6f7yhEvPG: change one of its images.
    let pano = data.join(SCANS[0]).join("matterport_stitched_images");
    let first = std::fs::read_dir(&pano)
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    write_panorama(&first, "changed", 7);
    let e = run_err(&bundle_args(s(&data), s(&b), "1/2", &m));
    assert!(e.contains("immutable") && e.contains("have changed"), "{e}");
    assert_eq!(tree(&b, &[]), before, "nothing written");
    // A damaged finished bundle is not taken for a finished job.
    let vec = b.join(format!("vectors/{}.vec", SCANS[0]));
    let mut bytes = std::fs::read(&vec).unwrap();
    bytes[200] ^= 1;
    std::fs::write(&vec, bytes).unwrap();
    let e = run_err(&bundle_args(s(&data), s(&b), "1/2", &m));
    assert!(
        e.contains(s(&vec)) && e.contains("damaged bundle file"),
        "{e}"
    );
}

#[test]
fn merge_into_an_existing_index_keeps_unchanged_segments_and_replaces_changed_scans() {
    let dir = tempdir();
    let v1 = dataset(&dir.path().join("v1"), 1);
    let v2 = dataset(&dir.path().join("v2"), 2);
    let idx = dir.path().join("index");
    index_all(&v1, &idx);
    let files_v1 = tree(&idx.join("vectors"), &[]);
    // The same content again: a new generation, not one vector rewritten.
    let summary = merge(&idx, &bundles(&v1, dir.path(), "v1", 2));
    assert_eq!(
        (summary["written"].as_u64(), summary["reused"].as_u64()),
        (Some(0), Some(4))
    );
    assert_eq!(generation(&idx), 2);
    assert_eq!(
        tree(&idx.join("vectors"), &[]),
        files_v1,
        "no segment rewritten"
    );
    // One changed scan from a bundle: it replaces the live one, the others carry over; as
    // `vlloc index --scans` of that scan would.
    let m = model();
    let one = dir.path().join("one");
    run_ok(&[
        "index",
        "--data",
        s(&v2),
        "--scans",
        SCANS[3],
        "--model",
        &m,
        "--bundle",
        s(&one),
        "--batch",
        "4",
    ]);
    let summary = merge(&idx, std::slice::from_ref(&one));
    assert_eq!(
        (summary["written"].as_u64(), summary["reused"].as_u64()),
        (Some(1), Some(0))
    );
    let reference = dir.path().join("reference");
    index_all(&v1, &reference);
    run_ok(&[
        "index",
        "--data",
        s(&v2),
        "--scans",
        SCANS[3],
        "--model",
        &m,
        "--index",
        s(&reference),
        "--batch",
        "4",
        "-q",
    ]);
    assert_eq!(vector_bytes(&idx), vector_bytes(&reference));
    assert_eq!(live_content(&idx), live_content(&reference));
}

#[test]
fn merge_refusals_name_the_problem_and_commit_nothing() {
    let dir = tempdir();
    let v1 = dataset(&dir.path().join("v1"), 1);
    let v2 = dataset(&dir.path().join("v2"), 2);
    let m = model();
    let idx = dir.path().join("index");
    index_all(&v1, &idx);
    let before = (
        vector_bytes(&idx),
        catalog_dump(&idx),
        tree(&idx.join("vectors"), &[]),
    );
    let unchanged = |what: &str| {
        assert_eq!(
            (
                vector_bytes(&idx),
                catalog_dump(&idx),
                tree(&idx.join("vectors"), &[])
            ),
            before,
            "{what}: the index changed"
        );
    };
    let one = |name: &str, data: &Path, extra: &[&str]| {
        let b = dir.path().join(name);
        let mut a = vec![
            "index",
            "--data",
            s(data),
            "--scans",
            SCANS[0],
            "--model",
            &m,
            "--bundle",
            s(&b),
        ];
        a.extend(extra);
        let out = run(&a);
        assert!(out.status.success(), "{out:?}");
        b
    };
    let good = one("good", &v1, &[]);

    // Another model: a copy of the tiny CLIP under another name (another fingerprint).
    let other = dir.path().join("other-model");
    std::fs::create_dir_all(&other).unwrap();
    for f in std::fs::read_dir(tiny_model()).unwrap() {
        let f = f.unwrap();
        std::fs::copy(f.path(), other.join(f.file_name())).unwrap();
    }
    let config = other.join("config.json");
    let mut c: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&config).unwrap()).unwrap();
    c["name"] = "another-model".into();
    std::fs::write(&config, c.to_string()).unwrap();
    let b = dir.path().join("other");
    run_ok(&[
        "index",
        "--data",
        s(&v1),
        "--scans",
        SCANS[1],
        "--model",
        s(&other),
        "--bundle",
        s(&b),
    ]);
    let e = merge_err(&idx, &[good.clone(), b.clone()]);
    assert!(
        e.contains("different models")
            && e.contains(s(&good))
            && e.contains(s(&b))
            && e.contains("tiny-clip-random")
            && e.contains("another-model"),
        "{e}"
    );
    unchanged("mixed models");
    // Against the index's own model, alone: the index refuses it as `vlloc index` would.
    let e = merge_err(&idx, std::slice::from_ref(&b));
    assert!(
        e.contains("built with model tiny-clip-random") && e.contains("another-model"),
        "{e}"
    );
    unchanged("a bundle of another model than the index's");

    let squash = one("squash", &v1, &["--view-mode", "squash"]);
    let e = merge_err(&idx, &[good.clone(), squash.clone()]);
    assert!(
        e.contains("view mode pano") && e.contains("view mode squash"),
        "{e}"
    );
    let f16 = one("f16", &v1, &["--dtype", "f16"]);
    let e = merge_err(&idx, &[good.clone(), f16.clone()]);
    assert!(e.contains("dtype f32") && e.contains("dtype f16"), "{e}");
    unchanged("mixed view modes and dtypes");

    // The same scan with other images in two bundles.
    let changed = one("changed", &v2, &[]);
    let e = merge_err(&idx, &[good.clone(), changed.clone()]);
    assert!(
        e.contains(&format!("scan {} is in", SCANS[0]))
            && e.contains(s(&good))
            && e.contains(s(&changed))
            && e.contains("images of view"),
        "{e}"
    );
    unchanged("a conflicting scan");
    // The same scan with the same content twice: taken once.
    let twin = one("twin", &v1, &[]);
    let summary = merge(&dir.path().join("fresh"), &[good.clone(), twin.clone()]);
    assert_eq!(
        (summary["scans"].as_u64(), summary["deduplicated"].as_u64()),
        (Some(1), Some(1))
    );

    // Damaged manifests: truncated, one digit changed (still JSON), missing.
    let copy = |name: &str| {
        let to = dir.path().join(name);
        std::fs::create_dir_all(&to).unwrap();
        for rel in tree(&good, &[]).keys() {
            let p = to.join(rel);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::copy(good.join(rel), p).unwrap();
        }
        to
    };
    let truncated = copy("truncated");
    let manifest = truncated.join("manifest.json");
    let bytes = std::fs::read(&manifest).unwrap();
    std::fs::write(&manifest, &bytes[..bytes.len() / 2]).unwrap();
    let e = merge_err(&idx, &[good.clone(), truncated.clone()]);
    assert!(
        e.contains(s(&manifest)) && e.contains("damaged bundle manifest"),
        "{e}"
    );
    let edited = copy("edited");
    let manifest = edited.join("manifest.json");
    let text = std::fs::read_to_string(&manifest).unwrap();
    let text = text.replacen("\"records\":", "\"records\":1", 1);
    std::fs::write(&manifest, text).unwrap();
    let e = merge_err(&idx, std::slice::from_ref(&edited));
    assert!(
        e.contains(s(&manifest)) && e.contains("does not match its checksum"),
        "{e}"
    );
    let unfinished = copy("unfinished");
    std::fs::remove_file(unfinished.join("manifest.json")).unwrap();
    let e = merge_err(&idx, std::slice::from_ref(&unfinished));
    assert!(e.contains("not a finished bundle"), "{e}");
    // A damaged segment and a damaged distance matrix.
    for (name, rel) in [
        ("bad-vectors", format!("vectors/{}.vec", SCANS[0])),
        ("bad-distances", format!("distances/{}.f32", SCANS[0])),
    ] {
        let bad = copy(name);
        let file = bad.join(&rel);
        let mut bytes = std::fs::read(&file).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 1;
        std::fs::write(&file, bytes).unwrap();
        let e = merge_err(&idx, &[good.clone(), bad]);
        assert!(
            e.contains(s(&file)) && e.contains("damaged bundle file: sha256"),
            "{e}"
        );
    }
    unchanged("damaged bundles");
    assert_eq!(generation(&idx), 1);
}

/// Runs `vlloc ARGS` with `VLLOC_FAILPOINT=failpoint` until it reaches it, then SIGKILLs it.
fn killed_at(args: &[&str], failpoint: &str) {
    let mut child = vlloc()
        .args(args)
        .env("VLLOC_FAILPOINT", failpoint)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let reached = BufReader::new(stderr)
        .lines()
        .map(Result::unwrap)
        .any(|l| l.contains("failpoint") && l.contains("reached"));
    assert!(
        reached,
        "vlloc {args:?} never reached failpoint {failpoint}"
    );
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
}

#[test]
fn sigkill_while_writing_a_bundle_then_rerunning_gives_the_same_bundle() {
    let dir = tempdir();
    let data = dataset(&dir.path().join("data"), 1);
    let m = model();
    // Shard 0 of 2: GdvgFV5R1Z5 (12 views) then 8194nk5LbLH (20 views).
    let reference = dir.path().join("reference");
    run_ok(&bundle_args(s(&data), s(&reference), "0/2", &m));
    let want = tree(&reference, &[]);
    for point in [
        "batch-encoded:2",
        "bundle-scan-written:1",
        "batch-encoded:5",
        "bundle-scan-written:2",
        "bundle-before-manifest",
        "bundle-manifest-written",
    ] {
        let b = dir
            .path()
            .join(format!("killed-{}", point.replace(':', "-")));
        killed_at(&bundle_args(s(&data), s(&b), "0/2", &m), point);
        let idx = dir
            .path()
            .join(format!("index-{}", point.replace(':', "-")));
        if point == "bundle-manifest-written" {
            // The manifest is durable: a whole bundle, whatever else was left.
            merge(&idx, std::slice::from_ref(&b));
        } else {
            let e = merge_err(&idx, std::slice::from_ref(&b));
            assert!(e.contains("not a finished bundle"), "{point}: {e}");
            assert!(
                !idx.join("catalog.sqlite").exists(),
                "{point}: the index was touched"
            );
        }
        let rerun: serde_json::Value =
            serde_json::from_str(&run_ok(&bundle_args(s(&data), s(&b), "0/2", &m))).unwrap();
        if point.starts_with("bundle-scan-written") || point == "bundle-before-manifest" {
            let done = if point.ends_with(":1") { 1 } else { 2 };
            assert_eq!(rerun["resumed"], done, "{point}: {rerun}");
        }
        assert_eq!(tree(&b, &[]), want, "{point}: the resumed bundle differs");
    }
}

#[test]
fn sigkill_at_any_point_of_a_merge_leaves_the_old_generation_and_a_rerun_gives_identical_bytes() {
    let dir = tempdir();
    let v1 = dataset(&dir.path().join("v1"), 1);
    let v2 = dataset(&dir.path().join("v2"), 2);
    let reference = dir.path().join("reference");
    index_all(&v1, &reference);
    let bytes_v1 = vector_bytes(&reference);
    index_all(&v2, &reference);
    let bytes_v2 = vector_bytes(&reference);
    let content_v2 = live_content(&reference);
    let b2 = bundles(&v2, dir.path(), "v2", 3);
    for point in [
        "merge-verified",
        "segment-written:1",
        "segment-written:3",
        "merge-before-commit",
        "inside-commit",
        "after-commit",
    ] {
        let idx = dir
            .path()
            .join(format!("killed-{}", point.replace(':', "-")));
        index_all(&v1, &idx);
        let args = merge_args(&idx, &b2);
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        killed_at(&args, point);
        let (g, seen) = (generation(&idx), vector_bytes(&idx));
        if point == "after-commit" {
            assert_eq!((g, &seen), (2, &bytes_v2), "{point}");
        } else {
            assert_eq!((g, &seen), (1, &bytes_v1), "{point}");
        }
        merge(&idx, &b2);
        assert_eq!(
            vector_bytes(&idx),
            bytes_v2,
            "{point}: rerun differs from one run"
        );
        assert_eq!(
            live_content(&idx),
            content_v2,
            "{point}: catalog differs from one run"
        );
        let stray: Vec<_> = std::fs::read_dir(idx.join("vectors"))
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .filter(|n| n.to_string_lossy().starts_with('.'))
            .collect();
        assert!(stray.is_empty(), "{point}: temporary files left: {stray:?}");
    }
}

#[test]
fn readers_never_see_a_torn_merge() {
    let dir = tempdir();
    let v1 = dataset(&dir.path().join("v1"), 1);
    let v2 = dataset(&dir.path().join("v2"), 2);
    let (b1, b2) = (
        bundles(&v1, dir.path(), "v1", 2),
        bundles(&v2, dir.path(), "v2", 3),
    );
    let idx = dir.path().join("index");
    merge(&idx, &b1);
    let bytes_v1 = vector_bytes(&idx);
    let done = std::sync::atomic::AtomicBool::new(false);
    let (mut snapshots, mut generations) = (0, std::collections::BTreeSet::new());
    std::thread::scope(|sc| {
        let writer = sc.spawn(|| {
            for b in [&b2, &b1, &b2, &b1, &b2] {
                merge(&idx, b);
            }
            done.store(true, std::sync::atomic::Ordering::SeqCst);
        });
        let reader = IndexReader::open(&idx).unwrap();
        let mut bytes_v2: Option<BTreeMap<String, Vec<u8>>> = None;
        while !done.load(std::sync::atomic::Ordering::SeqCst) {
            let snap = reader.snapshot(None).unwrap();
            let bytes: BTreeMap<String, Vec<u8>> = snap
                .scans
                .iter()
                .map(|(id, s)| {
                    (
                        id.clone(),
                        s.vectors.encoded_rows(0, s.vectors.rows()).to_vec(),
                    )
                })
                .collect();
            assert_eq!(bytes.len(), SCANS.len());
            if bytes != bytes_v1 {
                let known = bytes_v2.get_or_insert_with(|| bytes.clone());
                assert_eq!(
                    known, &bytes,
                    "generation {} mixes versions",
                    snap.generation
                );
                assert!(
                    bytes.iter().all(|(id, b)| bytes_v1[id] != *b),
                    "generation {} mixes versions",
                    snap.generation
                );
            }
            snapshots += 1;
            generations.insert(snap.generation);
        }
        writer.join().unwrap();
    });
    assert!(
        snapshots > 10 && generations.len() >= 2,
        "{snapshots} snapshots, generations {generations:?}"
    );
}

#[test]
fn merge_with_the_model_stores_the_phrase_vectors_one_run_would() {
    let dir = tempdir();
    let data = dir.path().join("data");
    run_ok(&[
        "synth",
        "--out",
        s(&data),
        "--scans",
        "2",
        "--seed",
        "5",
        "--rooms",
        "3",
        "--width",
        "64",
    ]);
    let reference = dir.path().join("reference");
    index_all(&data, &reference);
    let phrases = |i: &Path| {
        rows(
            i,
            "SELECT model, phrase, vector FROM phrase_vectors ORDER BY phrase",
        )
    };
    let want = phrases(&reference);
    assert!(
        want.len() > 3,
        "a synthetic building's vocabulary: {want:?}"
    );
    let b = bundles(&data, dir.path(), "of2", 2);
    let merged = dir.path().join("merged");
    let summary = merge(&merged, &b);
    assert_eq!(summary["phrases"], want.len(), "{summary}");
    assert_eq!(phrases(&merged), want);
    assert_eq!(catalog_dump(&merged), catalog_dump(&reference));

    // Without a model nothing is encoded (suggestions encode the phrases when asked) ...
    let bare = dir.path().join("bare");
    let args = bare_merge_args(&bare, &b);
    let out = run(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["phrases"], 0, "{summary}");
    assert!(phrases(&bare).is_empty());
    // ... and another model than the bundles' is refused before the index is touched.
    let other = tiny_model().with_file_name("tiny-clip-int8");
    let e = run_err(&[
        "merge",
        "--index",
        s(&bare),
        "--model",
        s(&other),
        s(&b[0]),
        s(&b[1]),
    ]);
    assert!(
        e.contains("tiny-clip-int8") && e.contains("not the one the bundles were encoded with"),
        "{e}"
    );
    assert_eq!(generation(&bare), 1, "nothing committed");
}
