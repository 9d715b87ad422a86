//! `vlloc embed` end to end on the tiny CLIP fixture.
use serde::Deserialize;

use crate::model::{golden, golden_dir, tiny_clip};
use crate::util::{paths_under, run_err, run_ok, stdout_of_success, tempdir, vlloc};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TextLine {
    text: String,
    token_ids: Vec<i64>,
    embedding: Vec<f32>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ImageLine {
    image: String,
    embedding: Vec<f32>,
}

fn model() -> String {
    tiny_clip().display().to_string()
}

#[test]
fn json_lines_in_input_order() {
    let g = golden();
    let dir = tempdir();
    let file = dir.path().join("texts.txt");
    std::fs::write(
        &file,
        format!("{}\n\n{}\n", g.texts[1].text, g.texts[2].text),
    )
    .unwrap();
    let image = golden_dir().join("images/rgb_landscape.png");
    let out = run_ok(&[
        "embed",
        "--model",
        &model(),
        "--text",
        &g.texts[0].text,
        "--text-file",
        file.to_str().unwrap(),
        "--image",
        image.to_str().unwrap(),
        "--json",
    ]);
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), 4, "{out}");
    for (i, line) in lines[..3].iter().enumerate() {
        let t: TextLine = serde_json::from_str(line).unwrap();
        assert_eq!(t.text, g.texts[i].text);
        assert_eq!(t.token_ids, g.texts[i].ids);
        let d = t
            .embedding
            .iter()
            .zip(&g.texts[i].embedding)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(d <= 1e-4, "{d}");
        let norm: f32 = t.embedding.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5);
    }
    let im: ImageLine = serde_json::from_str(lines[3]).unwrap();
    assert!(im.image.ends_with("rgb_landscape.png"));
    assert_eq!(im.embedding.len(), 48);
}

#[test]
fn plain_output_and_truncation_warning() {
    let long = "a very long description of a room ".repeat(20);
    let out = vlloc()
        .args([
            "embed",
            "--model",
            &model(),
            "--text",
            "kitchen",
            "--text",
            &long,
        ])
        .output()
        .unwrap();
    assert!(out.status.success());
    let stdout = String::from_utf8(out.stdout).unwrap();
    let stderr = String::from_utf8(out.stderr).unwrap();
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 2);
    assert!(lines[0].starts_with("text:\"kitchen\"\t"), "{}", lines[0]);
    assert_eq!(lines[0].split('\t').nth(1).unwrap().split(' ').count(), 48);
    assert!(
        stderr.contains("warning") && stderr.contains("description 2") && stderr.contains("77"),
        "{stderr}"
    );
    assert!(!stderr.contains("description 1 "), "{stderr}");
}

#[test]
fn texts_never_load_the_vision_model() {
    let dir = tempdir();
    for f in vlloc::model::MODEL_FILES {
        std::fs::copy(tiny_clip().join(f), dir.path().join(f)).unwrap();
    }
    std::fs::write(dir.path().join("vision_model.onnx"), b"garbage").unwrap();
    let m = dir.path().to_str().unwrap();
    run_ok(&["embed", "--model", m, "--text", "a bathroom"]);
    let err = run_err(&[
        "embed",
        "--model",
        m,
        "--image",
        golden_dir().join("images/grey.png").to_str().unwrap(),
    ]);
    assert!(err.contains("vision_model.onnx"), "{err}");
}

#[test]
fn errors_are_clear() {
    let err = run_err(&["embed", "--model", &model()]);
    assert!(err.contains("nothing to embed"), "{err}");
    let dir = tempdir();
    let err = run_err(&[
        "embed",
        "--model",
        dir.path().to_str().unwrap(),
        "--text",
        "x",
    ]);
    assert!(
        err.contains("missing") && err.contains("text_model.onnx"),
        "{err}"
    );
    let bad = dir.path().join("bad.jpg");
    std::fs::write(&bad, b"no").unwrap();
    let err = run_err(&[
        "embed",
        "--model",
        &model(),
        "--image",
        bad.to_str().unwrap(),
    ]);
    assert!(err.contains("bad.jpg"), "{err}");
    let err = run_err(&[
        "embed",
        "--model",
        &model(),
        "--text-file",
        "/nonexistent/t.txt",
    ]);
    assert!(err.contains("/nonexistent/t.txt"), "{err}");
}

#[test]
fn a_wrong_onnx_runtime_library_says_how_to_fix_it() {
    for lib in [
        "/nonexistent/libonnxruntime.so",
        "/lib/x86_64-linux-gnu/libm.so.6",
    ] {
        if lib.starts_with("/lib") && !std::path::Path::new(lib).exists() {
            continue;
        }
        let out = vlloc()
            .args(["embed", "--model", &model(), "--text", "x"])
            .env("ORT_DYLIB_PATH", lib)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{stderr}");
        assert!(
            stderr.contains("make ort")
                && stderr.contains("ORT_DYLIB_PATH")
                && stderr.contains(lib),
            "{stderr}"
        );
    }
}

#[test]
fn text_file_from_stdin() {
    use std::io::Write;
    use std::process::Stdio;
    let mut child = vlloc()
        .args(["embed", "--model", &model(), "--text-file", "-", "--json"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(b"a kitchen\n\n  \na hallway\n")
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let texts: Vec<String> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<TextLine>(l).unwrap().text)
        .collect();
    assert_eq!(texts, ["a kitchen", "a hallway"]);
}

#[test]
fn a_pathological_tokenizer_pattern_is_an_error_naming_the_file_not_a_panic() {
    // Issue 20 item 7: the regex engine's backtracking limit panicked (exit 101).
    let dir = tempdir();
    let copy = crate::util::copy_of_tiny_model(dir.path());
    let path = copy.join("tokenizer.json");
    let mut json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    // Nested alternation under a star: exponential backtracking before the `$` fails.
    json["pre_tokenizer"]["pretokenizers"][0]["pattern"]["Regex"] =
        "(\\p{L}|\\p{L}\\p{L}|\\p{L}\\p{L}\\p{L})*$".into();
    std::fs::write(&path, serde_json::to_vec(&json).unwrap()).unwrap();
    let text = format!("{}!", "a".repeat(72));
    let stderr = run_err(&["embed", "--model", copy.to_str().unwrap(), "--text", &text]);
    assert!(
        stderr.contains("tokenizer.json") && stderr.contains("retry-limit"),
        "{stderr}"
    );
    assert_eq!(
        stderr.lines().count(),
        1,
        "one line, no panic report:\n{stderr}"
    );
}

#[test]
fn descriptions_and_text_files_are_bounded() {
    // A description over the limit is refused before any tokenizing...
    let long = "a kitchen with a table. ".repeat(200);
    let stderr = run_err(&["embed", "--model", &model(), "--text", &long]);
    assert!(
        stderr.contains("4800 characters is over the limit of 4096"),
        "{stderr}"
    );
    // ...and a text file without end stops at its bound instead of filling memory.
    let stderr = run_err(&["embed", "--model", &model(), "--text-file", "/dev/zero"]);
    assert!(
        stderr.contains("--text-file /dev/zero: over 64 MiB"),
        "{stderr}"
    );
}

#[test]
fn a_model_json_file_is_read_within_a_bound() {
    let dir = tempdir();
    let copy = crate::util::copy_of_tiny_model(dir.path());
    // A sparse 65 MiB tokenizer.json: refused by its size, before a byte is parsed.
    let path = copy.join("tokenizer.json");
    std::fs::OpenOptions::new()
        .write(true)
        .open(&path)
        .unwrap()
        .set_len(65 << 20)
        .unwrap();
    let stderr = run_err(&["embed", "--model", copy.to_str().unwrap(), "--text", "hi"]);
    assert!(
        stderr.contains("tokenizer.json") && stderr.contains("over the 64 MiB limit"),
        "{stderr}"
    );
}

/// ONNX Runtime 1.31 writes a device id and a telemetry upload queue into the user's cache
/// directory when its environment is created, unless `ORT_DISABLE_TELEMETRY=1`: the binary
/// sets it, so a run leaves a home directory as it found it (its own `.ort` cache off here).
#[test]
fn the_runtime_writes_nothing_into_the_users_home() {
    let dir = tempdir();
    let home = dir.path().join("home");
    std::fs::create_dir(&home).unwrap();
    let out = vlloc()
        .env("HOME", &home)
        .env("XDG_CACHE_HOME", home.join(".cache"))
        .env("VLLOC_ORT_CACHE", "off")
        .env_remove("ORT_DISABLE_TELEMETRY")
        .args(["embed", "--model", &model(), "--text", "a bedroom"])
        .output()
        .unwrap();
    stdout_of_success(out, "vlloc embed with an empty HOME");
    let written = paths_under(&home);
    assert!(written.is_empty(), "written under HOME: {written:?}");
}
