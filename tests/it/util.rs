//! Test harness: the built `vlloc` binary, temp dirs, and the shared real data.
#![allow(dead_code)]
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// `../shared` beside the repository (CI lays it there too); `VLLOC_SHARED` overrides.
pub fn shared_dir() -> PathBuf {
    std::env::var_os("VLLOC_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared"))
}

/// The real Matterport3D graphs dataset (connectivity only).
pub fn mp3d_dir() -> PathBuf {
    let dir = shared_dir().join("data/mp3d");
    assert!(
        dir.join("connectivity").is_dir(),
        "real Matterport3D graphs not found at {} (set VLLOC_SHARED)",
        dir.display()
    );
    dir
}

/// A `vlloc` command.
pub fn vlloc() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_vlloc"));
    // The tests' models are mostly temporary copies: keep their `.ort` session cache entries
    // under target/ rather than in the user's cache directory.
    c.env(
        "VLLOC_ORT_CACHE",
        Path::new(env!("CARGO_TARGET_TMPDIR")).join("ort-cache"),
    );
    c
}

/// Runs `vlloc ARGS`, returning its output.
pub fn run(args: &[&str]) -> Output {
    vlloc().args(args).output().expect("vlloc runs")
}

/// Runs `vlloc ARGS` and asserts success, returning stdout.
pub fn run_ok(args: &[&str]) -> String {
    stdout_of_success(run(args), &format!("vlloc {args:?}"))
}

/// The stdout of a run (`what`, in the message) that must have succeeded.
pub fn stdout_of_success(out: Output, what: &str) -> String {
    assert!(
        out.status.success(),
        "{what} failed ({}):\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("utf-8 stdout")
}

/// Runs `vlloc ARGS`, asserts it fails cleanly (exit 2, no panic), returns stderr.
pub fn run_err(args: &[&str]) -> String {
    let out = run(args);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(
        out.status.code(),
        Some(2),
        "vlloc {args:?}: expected exit 2, stderr:\n{stderr}"
    );
    assert!(
        !stderr.contains("panicked"),
        "vlloc {args:?} panicked:\n{stderr}"
    );
    stderr
}

/// A fresh temporary directory.
pub fn tempdir() -> tempfile::TempDir {
    tempfile::tempdir().expect("temp dir")
}

/// Every file and directory under `dir`, at any depth, sorted.
pub fn paths_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            out.extend(paths_under(&path));
        }
        out.push(path);
    }
    out.sort();
    out
}

/// The tiny random-weight CLIP fixture (real CLIP tokenizer and preprocessing).
pub fn tiny_model() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-clip")
}

/// A copy of the tiny CLIP fixture in `dir/model`, to damage or add files to.
pub fn copy_of_tiny_model(dir: &Path) -> PathBuf {
    let copy = dir.join("model");
    std::fs::create_dir(&copy).unwrap();
    for entry in std::fs::read_dir(tiny_model()).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), copy.join(entry.file_name())).unwrap();
    }
    copy
}

/// Small real scans (8, 11 and 12 included views) used by the index tests.
pub const SMALL_SCANS: [&str; 3] = ["gZ6f7yhEvPG", "YmJkqBEsHnH", "GdvgFV5R1Z5"];

/// A dataset of real navigation graphs with small generated JPEG panoramas, one per record
/// (128 x 64, content derived from `seed` and the view id). Returns the dataset root.
pub fn image_dataset(root: &Path, scans: &[&str], seed: u32) -> PathBuf {
    use vlloc::dataset::connectivity::read_connectivity;
    let conn = root.join("connectivity");
    std::fs::create_dir_all(&conn).unwrap();
    for scan in scans {
        let name = format!("{scan}_connectivity.json");
        let src = mp3d_dir().join("connectivity").join(&name);
        std::fs::copy(&src, conn.join(&name)).unwrap();
        let dir = root.join(scan).join("matterport_stitched_images");
        std::fs::create_dir_all(&dir).unwrap();
        for record in read_connectivity(&src).unwrap() {
            write_panorama(
                &dir.join(format!("{}.jpg", record.image_id)),
                &record.image_id,
                seed,
            );
        }
    }
    root.to_path_buf()
}

/// Writes one generated panorama (deterministic for the id and seed).
pub fn write_panorama(path: &Path, id: &str, seed: u32) {
    let h = id.bytes().fold(seed.wrapping_mul(2654435761), |a, b| {
        a.wrapping_mul(31).wrapping_add(b as u32)
    });
    let img = image::RgbImage::from_fn(128, 64, |x, y| {
        let band = (x / 16 + y / 16) % 4;
        image::Rgb([
            ((h >> (band * 3)) as u8).wrapping_add((x * 2) as u8),
            ((h >> 8) as u8).wrapping_add((y * 3) as u8),
            ((h >> 16) as u8) ^ ((band * 60) as u8),
        ])
    });
    img.save(path).unwrap();
}

/// `vlloc index --data DATA --all --model <tiny CLIP> --index INDEX -q`, asserting success.
pub fn index_tiny(data: &str, index: &str) {
    index_with(data, tiny_model().to_str().unwrap(), index);
}

/// An index under `dir` of one real graph (SMALL_SCANS[0]) and no panoramas, so that no view
/// has a vector; `vlloc index` commits it and exits 1 to say so.
pub fn index_without_vectors(dir: &Path) -> PathBuf {
    let data = dir.join("data");
    std::fs::create_dir_all(data.join("connectivity")).unwrap();
    let name = format!("{}_connectivity.json", SMALL_SCANS[0]);
    std::fs::copy(
        mp3d_dir().join("connectivity").join(&name),
        data.join("connectivity").join(&name),
    )
    .unwrap();
    let idx = dir.join("index");
    let out = run(&index_args(&data, &idx, &tiny_model(), &[]));
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    idx
}

/// `vlloc index --data DATA --all --model MODEL --index INDEX -q`, asserting success.
/// `vlloc index --data DATA --all --model MODEL --index IDX -q EXTRA...`.
pub fn index_args<'a>(
    data: &'a Path,
    idx: &'a Path,
    model: &'a Path,
    extra: &[&'a str],
) -> Vec<&'a str> {
    let mut args = vec![
        "index",
        "--data",
        data.to_str().unwrap(),
        "--all",
        "--model",
        model.to_str().unwrap(),
        "--index",
        idx.to_str().unwrap(),
        "-q",
    ];
    args.extend_from_slice(extra);
    args
}

pub fn index_with(data: &str, model: &str, index: &str) {
    run_ok(&index_args(
        Path::new(data),
        Path::new(index),
        Path::new(model),
        &[],
    ));
}

/// A `vlloc serve` child process, killed when dropped, and the URL it listens on.
pub struct Served {
    child: std::process::Child,
    /// `http://127.0.0.1:PORT`.
    pub url: String,
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts `vlloc serve --listen 127.0.0.1:0 ARGS...` and waits for its "listening on" line.
pub fn serve(args: &[&str]) -> Served {
    use std::io::{BufRead, BufReader};
    let mut child = vlloc()
        .arg("serve")
        .args(args)
        .args(["--listen", "127.0.0.1:0"])
        .stderr(std::process::Stdio::piped())
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let mut lines = BufReader::new(stderr).lines();
    let url = loop {
        let line = lines.next().expect("server output").unwrap();
        if let Some(rest) = line.split("listening on ").nth(1) {
            break rest.split_whitespace().next().unwrap().to_string();
        }
    };
    // Keep draining stderr so the server never blocks on a full pipe.
    std::thread::spawn(move || for _ in lines {});
    Served { child, url }
}
