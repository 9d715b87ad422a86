//! The bundled demo model (models/demo): the default of `--model`, and it really localises.
use serde_json::Value;

use crate::util::{tempdir, tiny_model, vlloc};

/// Runs vlloc without `$VLLOC_MODEL`, so that the bundled model is the default.
fn run_default(args: &[&str]) -> (String, String) {
    let out = vlloc()
        .env_remove("VLLOC_MODEL")
        .args(args)
        .output()
        .expect("vlloc runs");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "vlloc {args:?} failed:\n{stderr}");
    (String::from_utf8(out.stdout).unwrap(), stderr)
}

#[test]
fn without_model_index_uses_the_demo_model_in_its_view_mode_and_localises() {
    let dir = tempdir();
    let data = dir.path().join("data");
    let idx = dir.path().join("index");
    let (data_s, idx_s) = (data.to_str().unwrap(), idx.to_str().unwrap());
    // A seed the demo model never saw (trained on seed 1, validated on seed 1000). Small
    // panoramas: the model sees them squashed to 224x224 either way (same metrics at 1024).
    run_default(&[
        "synth", "--out", data_s, "--scans", "2", "--seed", "4242", "--width", "256",
    ]);
    let (_, stderr) = run_default(&["index", "--data", data_s, "--all", "--index", idx_s, "-q"]);
    assert!(stderr.contains("bundled demo model"), "{stderr}");

    let (info, _) = run_default(&["info", "--index", idx_s]);
    assert!(info.contains("vlloc-demo"), "{info}");
    assert!(info.contains("view mode  squash"), "{info}");

    let queries = data.join("queries.jsonl");
    let (json, _) = run_default(&[
        "eval",
        "--index",
        idx_s,
        "--queries",
        queries.to_str().unwrap(),
        "--json",
        "-q",
    ]);
    let doc: Value = serde_json::from_str(&json).unwrap();
    let (random, model) = (&doc["random"], &doc["modes"]["none"]);
    let f = |v: &Value, k: &str| v[k].as_f64().unwrap();
    // On 12 held-out buildings it reaches ~9x random hits@1 and ~half the error; two small
    // buildings are noisier, so the bounds here leave room while still failing a random model.
    assert!(
        f(model, "hits_at_1") > 3.0 * f(random, "hits_at_1"),
        "hits@1 {} vs random {}",
        f(model, "hits_at_1"),
        f(random, "hits_at_1")
    );
    assert!(
        f(model, "error_m") < 0.8 * f(random, "error_m"),
        "error {} m vs random {} m",
        f(model, "error_m"),
        f(random, "error_m")
    );
}

#[test]
fn vlloc_model_overrides_the_bundled_model_and_a_bad_view_mode_file_is_named() {
    let dir = tempdir();
    let data = dir.path().join("data");
    let data_s = data.to_str().unwrap();
    let idx = dir.path().join("index");
    run_default(&[
        "synth", "--out", data_s, "--scans", "1", "--seed", "5", "--rooms", "2", "--width", "256",
    ]);
    let out = vlloc()
        .env("VLLOC_MODEL", tiny_model())
        .args(["index", "--data", data_s, "--all", "-q", "--index"])
        .arg(&idx)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (info, _) = run_default(&["info", "--index", idx.to_str().unwrap()]);
    assert!(
        info.contains("view mode  pano"),
        "no view_mode file: pano\n{info}"
    );
    assert!(!info.contains("vlloc-demo"), "{info}");

    // A model whose view_mode file is not a view mode: the error names the file.
    let model = dir.path().join("model");
    std::fs::create_dir(&model).unwrap();
    for entry in std::fs::read_dir(tiny_model()).unwrap() {
        let p = entry.unwrap().path();
        std::fs::copy(&p, model.join(p.file_name().unwrap())).unwrap();
    }
    std::fs::write(model.join("view_mode"), "sideways\n").unwrap();
    let out = vlloc()
        .args(["index", "--data", data_s, "--all", "-q", "--index"])
        .arg(dir.path().join("index2"))
        .arg("--model")
        .arg(&model)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("view_mode"), "{stderr}");
}
