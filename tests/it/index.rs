//! `vlloc index` end to end with the tiny CLIP: summaries, reruns, bad panoramas, --strict,
//! model mismatch, SIGKILL at every stage, and readers during a commit.
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::Stdio;

use serde::Deserialize;
use vlloc::store::index_dir::IndexReader;

use crate::util::{
    SMALL_SCANS, image_dataset, run, run_err, run_ok, tempdir, tiny_model, vlloc, write_panorama,
};

#[derive(Deserialize, Debug)]
#[serde(deny_unknown_fields)]
struct Summary {
    generation: i64,
    scans: usize,
    views: usize,
    indexed: usize,
    skipped: usize,
    failed: usize,
    phrases: usize,
    seconds: f64,
    views_per_second: f64,
    failures: Vec<FailureJson>,
}

#[derive(Deserialize, Debug, Clone, PartialEq)]
#[serde(deny_unknown_fields)]
struct FailureJson {
    scan: String,
    view: String,
    path: Option<String>,
    reason: String,
}

#[derive(Deserialize, Debug)]
#[serde(deny_unknown_fields)]
struct Info {
    generation: i64,
    view_mode: String,
    dtype: String,
    model: InfoModel,
    phrases: usize,
    scans: Vec<InfoScan>,
    failed: Vec<FailureJson>,
}

#[derive(Deserialize, Debug)]
#[serde(deny_unknown_fields)]
struct InfoModel {
    name: String,
    fingerprint: String,
    dim: usize,
}

#[derive(Deserialize, Debug)]
#[serde(deny_unknown_fields)]
struct InfoScan {
    scan: String,
    views: usize,
    vectors: usize,
    failed: usize,
}

fn index_args<'a>(data: &'a str, index: &'a str, model: &'a str) -> Vec<&'a str> {
    vec![
        "index", "--data", data, "--all", "--model", model, "--index", index, "--batch", "4",
        "--json",
    ]
}

fn index(data: &Path, index: &Path) -> Summary {
    let (d, i, m) = (
        data.to_str().unwrap(),
        index.to_str().unwrap(),
        tiny_model(),
    );
    let out = run_ok(&index_args(d, i, m.to_str().unwrap()));
    serde_json::from_str(&out).unwrap()
}

fn info(index: &Path) -> Info {
    serde_json::from_str(&run_ok(&[
        "info",
        "--index",
        index.to_str().unwrap(),
        "--json",
    ]))
    .unwrap()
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

#[test]
fn index_info_and_a_rerun_that_skips_everything() {
    let dir = tempdir();
    let data = image_dataset(&dir.path().join("data"), &SMALL_SCANS, 1);
    let idx = dir.path().join("index");
    let first = index(&data, &idx);
    assert_eq!(
        (
            first.generation,
            first.scans,
            first.views,
            first.indexed,
            first.skipped,
            first.failed,
            first.phrases
        ),
        // No question phrases: these scans have no annotation and the model no calibration.
        (1, 3, 31, 31, 0, 0, 0)
    );
    assert!(first.seconds > 0.0 && first.views_per_second > 0.0);
    let i = info(&idx);
    assert_eq!(
        (
            i.generation,
            i.view_mode.as_str(),
            i.dtype.as_str(),
            i.model.dim
        ),
        (1, "pano", "f32", 48)
    );
    assert_eq!(i.model.name, "tiny-clip-random");
    assert_eq!(i.phrases, 0);
    assert_eq!(i.model.fingerprint.len(), 64);
    let per_scan: Vec<_> = i
        .scans
        .iter()
        .map(|s| (s.scan.as_str(), s.views, s.vectors, s.failed))
        .collect();
    assert_eq!(
        per_scan,
        vec![
            ("GdvgFV5R1Z5", 12, 12, 0),
            ("YmJkqBEsHnH", 11, 11, 0),
            ("gZ6f7yhEvPG", 8, 8, 0)
        ]
    );
    assert!(i.failed.is_empty());
    let before = vector_bytes(&idx);
    let second = index(&data, &idx);
    assert_eq!(
        (second.generation, second.indexed, second.skipped),
        (2, 0, 31)
    );
    assert_eq!(vector_bytes(&idx), before);
    // Vectors are unit length.
    let snap = IndexReader::open(&idx).unwrap().snapshot(None).unwrap();
    let v = snap.scans["gZ6f7yhEvPG"].vectors.row(3);
    let norm: f32 = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    assert!((norm - 1.0).abs() < 1e-5);
}

#[test]
fn bad_panoramas_are_listed_the_rest_indexed_and_strict_keeps_the_old_generation() {
    let dir = tempdir();
    let data = image_dataset(&dir.path().join("data"), &SMALL_SCANS[..1], 1);
    let idx = dir.path().join("index");
    index(&data, &idx);
    let good = vector_bytes(&idx);
    let scan = SMALL_SCANS[0];
    let pano_dir = data.join(scan).join("matterport_stitched_images");
    let mut files: Vec<_> = std::fs::read_dir(&pano_dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    let jpeg = std::fs::read(&files[0]).unwrap();
    std::fs::write(&files[0], b"").unwrap();
    std::fs::write(&files[1], &jpeg[..jpeg.len() / 2]).unwrap();
    std::fs::write(&files[2], b"GIF89a garbage, not a panorama at all").unwrap();
    std::fs::remove_file(&files[3]).unwrap();
    // Changing one more view's image makes the run encode it.
    write_panorama(&files[4], "changed", 9);

    let (d, i, m) = (data.to_str().unwrap(), idx.to_str().unwrap(), tiny_model());
    let mut strict = index_args(d, i, m.to_str().unwrap());
    strict.push("--strict");
    let e = run_err(&strict);
    assert!(
        e.contains("--strict") && e.contains("keeps its previous generation"),
        "{e}"
    );
    assert_eq!(vector_bytes(&idx), good, "--strict lost nothing");
    assert_eq!(info(&idx).generation, 1);

    let out = run(&index_args(d, i, m.to_str().unwrap()));
    assert_eq!(out.status.code(), Some(1), "partial success exits 1");
    let summary: Summary = serde_json::from_str(&String::from_utf8_lossy(&out.stdout)).unwrap();
    assert_eq!(
        (summary.failed, summary.indexed, summary.skipped),
        (4, 1, 3)
    );
    assert_eq!(summary.failures.len(), 4);
    assert!(
        summary
            .failures
            .iter()
            .all(|f| f.scan == scan && !f.reason.is_empty())
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("4 view(s) have no vector"), "{stderr}");
    let i = info(&idx);
    assert_eq!(
        (i.scans[0].views, i.scans[0].vectors, i.scans[0].failed),
        (8, 4, 4)
    );
    let reasons: Vec<(Option<String>, String)> = i
        .failed
        .iter()
        .map(|f| (f.path.clone(), f.reason.clone()))
        .collect();
    let has = |file: &Path, word: &str| {
        reasons
            .iter()
            .any(|(p, r)| p.as_deref() == file.to_str() && r.contains(word))
    };
    assert!(has(&files[0], "0 bytes"), "{reasons:?}");
    assert!(has(&files[1], "truncated"), "{reasons:?}");
    assert!(has(&files[2], "not a PNG or JPEG"), "{reasons:?}");
    assert!(
        reasons
            .iter()
            .any(|(p, r)| p.is_none() && r.contains("no panorama found")),
        "{reasons:?}"
    );
}

#[test]
fn batch_sizes_out_of_range_are_refused_before_anything_runs() {
    let dir = tempdir();
    let data = image_dataset(&dir.path().join("data"), &SMALL_SCANS[..1], 1);
    let idx = dir.path().join("index");
    for batch in ["0", "1025", "100000000000"] {
        let (d, i) = (data.to_str().unwrap(), idx.to_str().unwrap());
        let e = run_err(&[
            "index", "--data", d, "--all", "--index", i, "--batch", batch,
        ]);
        assert!(
            e.contains("out of range") || e.contains("not a whole number"),
            "{batch}: {e}"
        );
    }
    assert!(!idx.exists(), "nothing was written");
    // The library refuses it too, naming the bound.
    let options = vlloc::index::IndexOptions {
        data: data.clone(),
        scans: vec![SMALL_SCANS[0].to_string()],
        index: idx.clone(),
        model: tiny_model(),
        batch: 100_000_000_000,
        view_mode: vlloc::index::ViewMode::Pano,
        dtype: vlloc::store::vectors::Dtype::F32,
        strict: false,
        threads: 1,
        workers: 1,
        device: vlloc::model::Device::Cpu,
    };
    let e = vlloc::index::run(&options, &vlloc::index::Quiet).unwrap_err();
    assert!(e.to_string().contains("1 to 1024"), "{e}");
    assert!(!idx.exists());
}

#[test]
fn a_different_model_is_refused() {
    let dir = tempdir();
    let data = image_dataset(&dir.path().join("data"), &SMALL_SCANS[..1], 1);
    let idx = dir.path().join("index");
    index(&data, &idx);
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
    let e = run_err(&index_args(
        data.to_str().unwrap(),
        idx.to_str().unwrap(),
        other.to_str().unwrap(),
    ));
    assert!(
        e.contains("built with model tiny-clip-random") && e.contains("another-model"),
        "{e}"
    );
}

/// Runs the indexer until it reaches `failpoint`, then SIGKILLs it.
fn index_killed_at(data: &Path, idx: &Path, failpoint: &str) {
    let m = tiny_model();
    let mut child = vlloc()
        .args(index_args(
            data.to_str().unwrap(),
            idx.to_str().unwrap(),
            m.to_str().unwrap(),
        ))
        .env("VLLOC_FAILPOINT", failpoint)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let mut reached = false;
    for line in BufReader::new(stderr).lines() {
        let line = line.unwrap();
        if line.contains("failpoint") && line.contains("reached") {
            reached = true;
            break;
        }
    }
    assert!(reached, "the indexer never reached failpoint {failpoint}");
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
}

#[test]
fn sigkill_at_any_point_leaves_a_consistent_index_and_resuming_gives_identical_bytes() {
    let dir = tempdir();
    let v1 = image_dataset(&dir.path().join("v1"), &SMALL_SCANS, 1);
    let v2 = image_dataset(&dir.path().join("v2"), &SMALL_SCANS, 2);
    // Reference: uninterrupted runs, v1 then v2.
    let reference = dir.path().join("reference");
    index(&v1, &reference);
    let bytes_v1 = vector_bytes(&reference);
    index(&v2, &reference);
    let bytes_v2 = vector_bytes(&reference);
    assert_ne!(bytes_v1, bytes_v2);

    let points = [
        "batch-encoded:1",
        "segment-written:1",
        "batch-encoded:5",
        "segment-written:3",
        "before-commit",
        "inside-commit",
        "after-commit",
    ];
    for point in points {
        let idx = dir
            .path()
            .join(format!("killed-{}", point.replace(':', "-")));
        index(&v1, &idx);
        index_killed_at(&v2, &idx, point);
        // Consistent: exactly one whole generation, v1's or (killed after commit) v2's.
        let seen = vector_bytes(&idx);
        let i = info(&idx);
        if point == "after-commit" {
            assert_eq!((i.generation, &seen), (2, &bytes_v2), "{point}");
        } else {
            assert_eq!((i.generation, &seen), (1, &bytes_v1), "{point}");
        }
        let resumed = index(&v2, &idx);
        assert_eq!(
            vector_bytes(&idx),
            bytes_v2,
            "{point}: resumed run differs from an uninterrupted one"
        );
        if point.starts_with("segment-written:3")
            || point == "before-commit"
            || point == "inside-commit"
        {
            assert_eq!(resumed.indexed, 0, "{point}: durable work was redone");
        }
        let stray: Vec<_> = std::fs::read_dir(idx.join("vectors"))
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .filter(|n| n.to_string_lossy().starts_with('.'))
            .collect();
        assert!(stray.is_empty(), "{point}: temporary files left: {stray:?}");
    }
}

#[test]
fn readers_never_see_a_torn_generation() {
    let dir = tempdir();
    let v1 = image_dataset(&dir.path().join("v1"), &SMALL_SCANS, 1);
    let v2 = image_dataset(&dir.path().join("v2"), &SMALL_SCANS, 2);
    let idx = dir.path().join("index");
    index(&v1, &idx);
    let bytes_v1 = vector_bytes(&idx);
    let done = std::sync::atomic::AtomicBool::new(false);
    let (mut snapshots, mut generations) = (0, std::collections::BTreeSet::new());
    std::thread::scope(|s| {
        let writer = s.spawn(|| {
            let m = tiny_model();
            for data in [&v2, &v1, &v2] {
                run_ok(&index_args(
                    data.to_str().unwrap(),
                    idx.to_str().unwrap(),
                    m.to_str().unwrap(),
                ));
            }
            done.store(true, std::sync::atomic::Ordering::SeqCst);
        });
        let reader = IndexReader::open(&idx).unwrap();
        let mut v2_bytes: Option<BTreeMap<String, Vec<u8>>> = None;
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
            // Every scan of one snapshot comes from the same dataset version.
            let from_v1 = bytes
                .iter()
                .filter(|(id, b)| bytes_v1.get(*id) == Some(b))
                .count();
            assert!(
                from_v1 == 0 || from_v1 == bytes.len(),
                "generation {} mixes versions",
                snap.generation
            );
            if from_v1 == 0 {
                let known = v2_bytes.get_or_insert_with(|| bytes.clone());
                assert_eq!(
                    known, &bytes,
                    "generation {} is neither version",
                    snap.generation
                );
            }
            for slice in snap.scans.values() {
                assert_eq!(slice.rows.len(), slice.scan.views.len());
                assert_eq!(slice.distances.len(), slice.scan.views.len());
            }
            snapshots += 1;
            generations.insert(snap.generation);
        }
        writer.join().unwrap();
    });
    eprintln!("{snapshots} snapshots over generations {generations:?}");
    assert!(
        snapshots > 10 && generations.len() >= 2,
        "{snapshots} snapshots, generations {generations:?}"
    );
}

/// Bytes this process has read through read(2) and friends so far (`rchar` of /proc/self/io).
fn bytes_read() -> u64 {
    let io = std::fs::read_to_string("/proc/self/io").expect("/proc/self/io");
    io.lines()
        .find_map(|l| l.strip_prefix("rchar: "))
        .and_then(|n| n.trim().parse().ok())
        .expect("rchar in /proc/self/io")
}

/// Indexing reads each panorama once: a first run (read, hash, decode, encode) reads no more
/// than a rerun that only hashes (everything stored), give or take the catalog. Measured with
/// the process's own read counter, so it runs alone in a child process of this test binary.
#[test]
fn indexing_reads_each_panorama_once() {
    const CHILD: &str = "VLLOC_TEST_READ_ONCE_CHILD";
    if std::env::var_os(CHILD).is_none() {
        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "index::indexing_reads_each_panorama_once"])
            .args(["--nocapture", "--test-threads=1"])
            .env(CHILD, "1")
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).into_owned()
            + &String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{text}");
        assert!(text.contains("1 passed"), "the child ran the test: {text}");
        return;
    }
    let dir = tempdir();
    let data = image_dataset(&dir.path().join("data"), &SMALL_SCANS[..1], 5);
    // Large, incompressible panoramas, so that reading them dominates every other read.
    let pano_dir = data.join(SMALL_SCANS[0]).join("matterport_stitched_images");
    let mut panorama_bytes = 0u64;
    for (n, entry) in std::fs::read_dir(&pano_dir).unwrap().enumerate() {
        let path = entry.unwrap().path();
        let mut state = 0x9e37_79b9u32.wrapping_add(n as u32);
        let img = image::RgbImage::from_fn(1024, 512, |_, _| {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            image::Rgb([state as u8, (state >> 8) as u8, (state >> 16) as u8])
        });
        img.save(&path).unwrap();
        panorama_bytes += std::fs::metadata(&path).unwrap().len();
    }
    let options = vlloc::index::IndexOptions {
        data: data.clone(),
        scans: vec![SMALL_SCANS[0].to_string()],
        index: dir.path().join("index"),
        model: tiny_model(),
        batch: 4,
        view_mode: vlloc::index::ViewMode::Pano,
        dtype: vlloc::store::vectors::Dtype::F32,
        strict: true,
        threads: 1,
        workers: 2,
        device: vlloc::model::Device::Cpu,
    };
    let before = bytes_read();
    let first = vlloc::index::run(&options, &vlloc::index::Quiet).unwrap();
    let first_read = bytes_read() - before;
    let before = bytes_read();
    let rerun = vlloc::index::run(&options, &vlloc::index::Quiet).unwrap();
    let rerun_read = bytes_read() - before;
    let (first, rerun) = (&first.counts, &rerun.counts);
    assert!(first.indexed > 0 && rerun.indexed == 0 && rerun.skipped == first.indexed);
    assert!(
        first_read >= panorama_bytes && rerun_read >= panorama_bytes,
        "both runs read every panorama: {first_read} and {rerun_read} of {panorama_bytes} bytes"
    );
    assert!(
        first_read < rerun_read + panorama_bytes / 4,
        "the first run read {first_read} bytes, a hashing-only rerun {rerun_read}: panoramas \
         of {panorama_bytes} bytes were read more than once"
    );
}

/// Every file under `root` (relative path) with its bytes.
fn tree_bytes(root: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                let name = path.strip_prefix(root).unwrap().display().to_string();
                out.insert(name, std::fs::read(&path).unwrap());
            }
        }
    }
    out
}

/// Sets or clears the write bits of everything under `root`.
fn set_writable(root: &Path, writable: bool) {
    use std::os::unix::fs::PermissionsExt;
    let mut stack = vec![root.to_path_buf()];
    while let Some(path) = stack.pop() {
        if path.is_dir() {
            stack.extend(std::fs::read_dir(&path).unwrap().map(|e| e.unwrap().path()));
        }
        let mode = std::fs::metadata(&path).unwrap().permissions().mode();
        let mode = if writable {
            mode | 0o200
        } else {
            mode & !0o222
        };
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).unwrap();
    }
}

/// `vlloc ARGS` as a user the file permissions apply to: as root, `nobody` through
/// `setpriv` (root ignores missing write bits); otherwise the current user.
fn run_unprivileged(args: &[&str]) -> std::process::Output {
    let root = std::process::Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| o.stdout.starts_with(b"0\n"));
    let mut command = if root {
        let mut c = std::process::Command::new("setpriv");
        c.args(["--reuid=65534", "--regid=65534", "--clear-groups"])
            .arg(env!("CARGO_BIN_EXE_vlloc"));
        c
    } else {
        vlloc()
    };
    command.args(args).output().expect("vlloc runs")
}

#[test]
fn a_read_only_index_is_queried_and_no_reader_writes_a_byte() {
    // Issue 20 item 5: `chmod -R a-w` made locate and info fail with "attempt to write a
    // readonly database", and a 0-byte catalog got a schema written into it by locate.
    use std::os::unix::fs::PermissionsExt;
    let dir = tempdir();
    // `nobody` must reach the index and the model (tempdirs are 0700).
    std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    let data = image_dataset(&dir.path().join("data"), &SMALL_SCANS[..1], 7);
    let idx = dir.path().join("index");
    index(&data, &idx);
    let before = tree_bytes(&idx);
    set_writable(&idx, false);
    let i = idx.to_str().unwrap();
    let located = run_unprivileged(&["locate", "--index", i, "--json", "a kitchen"]);
    let informed = run_unprivileged(&["info", "--index", i, "--json"]);
    set_writable(&idx, true);
    for (what, out) in [("locate", &located), ("info", &informed)] {
        assert!(
            out.status.success(),
            "{what} on a read-only index failed:\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let answer: vlloc::wire::LocateJson = serde_json::from_slice(&located.stdout).unwrap();
    assert!(!answer.results.is_empty());
    // And as the owner, with write access, readers still leave every byte alone.
    run_ok(&["locate", "--index", i, "--json", "a kitchen"]);
    run_ok(&["info", "--index", i]);
    assert_eq!(
        tree_bytes(&idx),
        before,
        "a reader changed the index directory"
    );

    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    std::fs::write(empty.join("catalog.sqlite"), b"").unwrap();
    let stderr = run_err(&["locate", "--index", empty.to_str().unwrap(), "a kitchen"]);
    assert!(
        stderr.contains("catalog.sqlite") && stderr.contains("empty (0 bytes)"),
        "{stderr}"
    );
    assert_eq!(
        tree_bytes(&empty),
        BTreeMap::from([("catalog.sqlite".to_string(), Vec::new())]),
        "locate wrote into a 0-byte catalog"
    );
}

#[test]
fn thread_and_worker_counts_out_of_range_are_refused() {
    // `--threads 100000000` hung creating threads; now every count is bounded.
    let m = tiny_model();
    let m = m.to_str().unwrap();
    for n in ["0", "1025", "100000000"] {
        for args in [
            vec!["embed", "--model", m, "--text", "hi", "--threads", n],
            vec!["serve", "--index", "nowhere", "--workers", n],
            vec!["bench", "--sections", "memory", "--threads", n],
        ] {
            let e = run_err(&args);
            assert!(e.contains("out of range: 1 to 1024"), "{args:?}: {e}");
        }
    }
}

#[test]
fn a_scan_named_twice_in_scans_is_indexed_once() {
    let dir = tempdir();
    let data = image_dataset(&dir.path().join("data"), &SMALL_SCANS[..2], 1);
    let idx = dir.path().join("index");
    let (d, i, m) = (data.to_str().unwrap(), idx.to_str().unwrap(), tiny_model());
    let twice = format!("{0},{1},{0}", SMALL_SCANS[0], SMALL_SCANS[1]);
    let out = run_ok(&[
        "index",
        "--data",
        d,
        "--scans",
        &twice,
        "--model",
        m.to_str().unwrap(),
        "--index",
        i,
        "--json",
    ]);
    let summary: Summary = serde_json::from_str(&out).unwrap();
    assert_eq!((summary.generation, summary.scans), (1, 2));
}
