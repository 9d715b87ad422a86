//! `vlloc index --device`: `cuda` on a machine without the GPU build of ONNX Runtime (or with
//! the CPU build named by `ORT_DYLIB_PATH`) is an error naming what is missing, before anything
//! is written, never a silent run on the CPU; `cpu` is the default run; bad values are refused.
use std::path::Path;

use crate::util::{SMALL_SCANS, image_dataset, run_ok, tempdir, tiny_model, vlloc};

fn index_args<'a>(data: &'a str, model: &'a str, out: &'a str, bundle: bool) -> Vec<&'a str> {
    vec![
        "index",
        "--data",
        data,
        "--all",
        "--model",
        model,
        if bundle { "--bundle" } else { "--index" },
        out,
        "-q",
    ]
}

fn fails(args: &[&str], env: Option<(&str, &Path)>) -> String {
    let mut c = vlloc();
    c.args(args);
    if let Some((k, v)) = env {
        c.env(k, v);
    } else {
        c.env_remove("ORT_DYLIB_PATH");
    }
    let out = c.output().unwrap();
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn cuda_without_the_gpu_build_is_a_clear_error_and_writes_nothing() {
    let dir = tempdir();
    let data = image_dataset(&dir.path().join("data"), &SMALL_SCANS[..1], 1);
    let (d, m) = (data.to_str().unwrap(), tiny_model());
    let m = m.to_str().unwrap();
    let cpu_lib = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join(".deps/onnxruntime/lib/libonnxruntime.so.1.31.1");
    let gpu_build = Path::new(env!("CARGO_MANIFEST_DIR")).join(".deps/onnxruntime-gpu");
    for bundle in [false, true] {
        let out = dir.path().join(if bundle { "bundle" } else { "index" });
        let o = out.to_str().unwrap();
        for device in ["cuda", "cuda:1"] {
            let mut args = index_args(d, m, o, bundle);
            args.extend(["--device", device]);
            // The CPU build named explicitly: it has no CUDA execution provider.
            let e = fails(&args, Some(("ORT_DYLIB_PATH", &cpu_lib)));
            assert!(
                e.contains("no CUDA execution provider")
                    && e.contains("CPU build")
                    && e.contains("make ort-gpu")
                    && e.contains("libonnxruntime.so.1.31.1"),
                "{e}"
            );
            // Nothing named: the GPU build is looked for, and (on this machine) not found.
            if !gpu_build.exists() {
                let e = fails(&args, None);
                assert!(
                    e.contains("no GPU build of ONNX Runtime found")
                        && e.contains(".deps/onnxruntime-gpu/lib/")
                        && e.contains("make ort-gpu"),
                    "{e}"
                );
            }
            assert!(!out.exists(), "--device {device}: nothing written");
        }
    }
    // A bad value, before anything else.
    for (bad, says) in [
        ("gpu", "expected cpu, cuda or cuda:N"),
        ("cuda:x", "expected cpu, cuda or cuda:N"),
        ("cuda:5000", "out of range: 0 to 1023"),
    ] {
        let mut args = index_args(d, m, "never", false);
        args.extend(["--device", bad]);
        let e = fails(&args, None);
        assert!(e.contains(says), "{bad}: {e}");
    }
    // The CPU, named or not, gives the same vectors.
    let a = dir.path().join("a");
    let b = dir.path().join("b");
    run_ok(&index_args(d, m, a.to_str().unwrap(), false));
    let mut args = index_args(d, m, b.to_str().unwrap(), false);
    args.extend(["--device", "cpu"]);
    run_ok(&args);
    let read = |p: &Path| {
        let snap = vlloc::store::index_dir::IndexReader::open(p)
            .unwrap()
            .snapshot(None)
            .unwrap();
        let s = &snap.scans[SMALL_SCANS[0]];
        s.vectors.encoded_rows(0, s.vectors.rows()).to_vec()
    };
    assert_eq!(read(&a), read(&b));
}
