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
    Command::new(env!("CARGO_BIN_EXE_vlloc"))
}

/// Runs `vlloc ARGS`, returning its output.
pub fn run(args: &[&str]) -> Output {
    vlloc().args(args).output().expect("vlloc runs")
}

/// Runs `vlloc ARGS` and asserts success, returning stdout.
pub fn run_ok(args: &[&str]) -> String {
    let out = run(args);
    assert!(
        out.status.success(),
        "vlloc {args:?} failed ({}):\n{}",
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
