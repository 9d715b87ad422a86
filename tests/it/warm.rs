//! `locate --warm`: the warm process over a real Unix socket. The same bytes as in-process,
//! a dead socket replaced, a foreign or loose one never used, one process for concurrent
//! first calls, idle exit, a new generation picked up, `serve --status` and `--stop`. Each
//! test has its own runtime directory (`VLLOC_RUNTIME_DIR`) and stops its processes.
use std::io::{Read, Write};
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::os::unix::net::UnixListener;
use std::path::{Path, PathBuf};
use std::process::Output;
use std::time::{Duration, Instant};

use crate::util::{SMALL_SCANS, image_dataset, index_tiny, index_with, tempdir, tiny_model, vlloc};

/// A test's runtime directory and index; stops the index's warm process when dropped.
struct Warm {
    runtime: PathBuf,
    index: String,
}

impl Warm {
    fn new(dir: &Path, index: &str) -> Warm {
        Warm {
            runtime: dir.join("run"),
            index: index.to_string(),
        }
    }

    fn run(&self, args: &[&str], env: &[(&str, &str)]) -> Output {
        let mut c = vlloc();
        c.args(args).env("VLLOC_RUNTIME_DIR", &self.runtime);
        for (k, v) in env {
            c.env(k, v);
        }
        c.output().unwrap()
    }

    fn ok(&self, args: &[&str], env: &[(&str, &str)]) -> (String, String) {
        let out = self.run(args, env);
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(out.status.success(), "vlloc {args:?} failed:\n{stderr}");
        (String::from_utf8(out.stdout).unwrap(), stderr)
    }

    /// `locate ARGS --index INDEX`, warm or not: (stdout, stderr).
    fn locate(&self, warm: bool, args: &[&str]) -> (String, String) {
        let mut all = vec!["locate", "--index", &self.index, "--threads", "1"];
        all.extend_from_slice(args);
        if warm {
            all.push("--warm");
        }
        self.ok(&all, &[])
    }

    fn status(&self) -> String {
        self.ok(&["serve", "--status", "--index", &self.index], &[])
            .0
    }

    /// The pid of the running warm process, if `--status` finds one.
    fn pid(&self) -> Option<u32> {
        let status = self.status();
        let pid = status.split("pid ").nth(1)?;
        Some(pid.split(',').next().unwrap().parse().unwrap())
    }

    fn socket(&self) -> PathBuf {
        let status = self.status();
        let at = status.find("socket ").expect("status names the socket") + "socket ".len();
        let rest = &status[at..];
        PathBuf::from(
            rest.trim_end_matches([')', '\n'])
                .split(')')
                .next()
                .unwrap()
                .trim(),
        )
    }
}

impl Drop for Warm {
    fn drop(&mut self) {
        let _ = self.run(&["serve", "--stop", "--index", &self.index], &[]);
    }
}

/// Whether process `pid` is alive (a zombie is not).
fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/status")).is_ok_and(|s| {
        !s.lines()
            .any(|l| l.starts_with("State:") && l.contains('Z'))
    })
}

/// The pids of warm processes serving `index`.
fn warm_processes(index: &str) -> Vec<u32> {
    let mut pids = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<&[u8]> = cmdline.split(|&b| b == 0).collect();
        if args.contains(&b"--warm".as_slice())
            && args.iter().any(|a| a.ends_with(index.as_bytes()))
            && alive(pid)
        {
            pids.push(pid);
        }
    }
    pids
}

fn build(dir: &Path, scans: &[&str]) -> String {
    let data = image_dataset(&dir.join("data"), scans, 3);
    let idx = dir.join("index");
    index_tiny(data.to_str().unwrap(), idx.to_str().unwrap());
    std::fs::canonicalize(idx).unwrap().display().to_string()
}

fn wait_until(limit: Duration, mut done: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + limit;
    while !done() {
        if Instant::now() > deadline {
            return false;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    true
}

#[test]
fn warm_answers_are_byte_identical_and_status_and_stop_report_it() {
    let dir = tempdir();
    let idx = build(dir.path(), &SMALL_SCANS);
    let warm = Warm::new(dir.path(), &idx);
    assert!(warm.status().starts_with("no warm process for "));

    let text = "a kitchen with a table";
    let cases: Vec<Vec<&str>> = vec![
        vec![text],
        vec![text, "--json"],
        vec![text, "--scan", "gZ6f7yhEvPG"],
        vec![text, "--scan", "gZ6f7yhEvPG", "--json", "--top", "0"],
        vec![
            text,
            "there is no sofa",
            "--scan",
            "YmJkqBEsHnH",
            "--rerank",
            "expected-distance",
        ],
        vec![text, "--approx", "--json", "--top", "3"],
        vec![
            text,
            "--temperature",
            "0.5",
            "--rerank",
            "smooth:1.5",
            "--scan",
            "GdvgFV5R1Z5",
        ],
    ];
    let mut first = true;
    for args in &cases {
        let (cold, cold_err) = warm.locate(false, args);
        let (hot, hot_err) = warm.locate(true, args);
        assert_eq!(hot, cold, "stdout of {args:?}");
        if first {
            assert!(hot_err.contains("started a warm process"), "{hot_err}");
            first = false;
        } else {
            assert_eq!(hot_err, cold_err, "stderr of {args:?}");
        }
    }
    // A request the engine refuses is refused in the same words, and a directory that is not
    // an index starts nothing.
    let refused = |args: &[&str]| {
        let out = warm.run(args, &[]);
        assert_eq!(out.status.code(), Some(2));
        String::from_utf8(out.stderr).unwrap()
    };
    let bad = [
        "locate",
        "--index",
        &idx,
        text,
        "--scan",
        "nope",
        "--threads",
        "1",
    ];
    assert_eq!(refused(&[&bad[..], &["--warm"]].concat()), refused(&bad));
    let none = dir.path().join("none");
    let none = none.to_str().unwrap();
    let bad = ["locate", "--index", none, text];
    assert_eq!(refused(&[&bad[..], &["--warm"]].concat()), refused(&bad));

    // VLLOC_WARM=1 asks for it too, and is answered by the same process.
    let pid = warm.pid().expect("a warm process runs");
    let args = ["locate", "--index", &idx, text, "--json"];
    let (by_env, err) = warm.ok(&args, &[("VLLOC_WARM", "1")]);
    assert_eq!(by_env, warm.locate(false, &[text, "--json"]).0);
    assert!(!err.contains("started"), "{err}");
    assert_eq!(warm.pid(), Some(pid));
    assert_eq!(warm_processes(&idx), vec![pid]);

    // The socket is 0600 in a 0700 directory.
    let socket = warm.socket();
    let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode(&socket), 0o600);
    assert_eq!(mode(&warm.runtime), 0o700);

    let status = warm.status();
    assert!(
        status.contains("running") && status.contains("generation 1"),
        "{status}"
    );
    assert!(
        status.contains(&format!("{} answered", cases.len() + 1)),
        "{status}"
    );
    // Every request said the same description: encoded once, then answered from the text
    // cache, and the answers above were still byte for byte the one-shot ones.
    assert!(
        status.contains(&format!(
            "text cache 1 of 4096 ({} hits, 1 misses)",
            cases.len()
        )),
        "{status}"
    );

    let (stopped, _) = warm.ok(&["serve", "--stop", "--index", &idx], &[]);
    assert!(
        stopped.contains(&format!("stopped the warm process {pid}")),
        "{stopped}"
    );
    assert!(wait_until(Duration::from_secs(5), || !alive(pid)));
    assert!(!socket.exists());
    assert!(warm.status().starts_with("no warm process"));
    let (again, _) = warm.ok(&["serve", "--stop", "--index", &idx], &[]);
    assert!(again.starts_with("no warm process"), "{again}");
}

#[test]
fn a_dead_socket_is_replaced_and_a_foreign_or_loose_one_is_never_used() {
    let dir = tempdir();
    let idx = build(dir.path(), &SMALL_SCANS[..1]);
    let warm = Warm::new(dir.path(), &idx);
    let socket = warm.socket();
    let text = "a bedroom with a bed";
    let (cold, _) = warm.locate(false, &[text]);

    // A socket file nobody listens on (a warm process killed): replaced, no error.
    drop(UnixListener::bind(&socket).unwrap());
    std::fs::set_permissions(&socket, std::fs::Permissions::from_mode(0o600)).unwrap();
    assert!(warm.status().contains("a dead socket"));
    let (hot, err) = warm.locate(true, &[text]);
    assert_eq!(hot, cold);
    assert!(!err.contains("warning"), "{err}");
    let pid = warm
        .pid()
        .expect("the dead socket was replaced by a live process");
    warm.ok(&["serve", "--stop", "--index", &idx], &[]);
    assert!(wait_until(Duration::from_secs(5), || !alive(pid)));

    // A listening socket of another user, and one of ours with mode 0666: never connected
    // to, and left in place.
    let listener = UnixListener::bind(&socket).unwrap();
    listener.set_nonblocking(true).unwrap();
    for (uid, mode) in [(65534, 0o600), (0, 0o666), (0, 0o660)] {
        std::os::unix::fs::chown(&socket, Some(uid), None).unwrap();
        std::fs::set_permissions(&socket, std::fs::Permissions::from_mode(mode)).unwrap();
        let (hot, err) = warm.locate(true, &[text]);
        assert_eq!(hot, cold, "uid {uid} mode {mode:o}");
        assert!(err.contains("not using the warm socket"), "{err}");
        if uid != 0 {
            assert!(err.contains("owned by uid 65534"), "{err}");
        } else {
            assert!(err.contains(&format!("mode {mode:o}")), "{err}");
        }
        assert!(
            listener.accept().is_err(),
            "the refused socket was connected to (uid {uid} mode {mode:o})"
        );
        assert_eq!(std::fs::metadata(&socket).unwrap().uid(), uid);
        assert!(warm_processes(&idx).is_empty());
        let status = warm.run(&["serve", "--status", "--index", &idx], &[]);
        assert!(!status.status.success());
        assert!(String::from_utf8_lossy(&status.stderr).contains("not using the warm socket"));
    }
}

#[test]
fn concurrent_first_calls_all_answer_and_start_one_process() {
    let dir = tempdir();
    let idx = build(dir.path(), &SMALL_SCANS[..2]);
    let warm = Warm::new(dir.path(), &idx);
    let text = "a hallway with stairs";
    let (cold, _) = warm.locate(false, &[text, "--json"]);
    let calls: Vec<_> = (0..4)
        .map(|_| {
            let mut c = vlloc();
            c.args([
                "locate",
                "--index",
                &idx,
                text,
                "--json",
                "--warm",
                "--threads",
                "1",
            ])
            .env("VLLOC_RUNTIME_DIR", &warm.runtime);
            c.stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let mut started = 0;
    for call in calls {
        let out = call.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{err}");
        assert_eq!(String::from_utf8(out.stdout).unwrap(), cold);
        started += usize::from(err.contains("started a warm process"));
    }
    assert_eq!(started, 1, "exactly one call starts the warm process");
    let pid = warm.pid().expect("it runs");
    assert_eq!(warm_processes(&idx), vec![pid]);
}

#[test]
fn the_warm_process_exits_when_idle() {
    let dir = tempdir();
    let idx = build(dir.path(), &SMALL_SCANS[..1]);
    let warm = Warm::new(dir.path(), &idx);
    let args = ["locate", "--index", &idx, "a bathroom", "--warm"];
    warm.ok(&args, &[("VLLOC_WARM_IDLE", "2")]);
    let pid = warm.pid().expect("it runs");
    let socket = warm.socket();
    assert!(warm.status().contains("of 2 s"));
    // Status does not keep it alive; it goes within the idle time and a watchdog tick.
    assert!(
        wait_until(Duration::from_secs(10), || !alive(pid)),
        "still running"
    );
    assert!(!socket.exists(), "its socket is removed");
    assert!(warm.status().starts_with("no warm process"));
}

#[test]
fn a_new_generation_is_answered_by_the_same_warm_process() {
    let dir = tempdir();
    let data = image_dataset(&dir.path().join("data"), &SMALL_SCANS, 3);
    let d = data.to_str().unwrap();
    let idx = dir.path().join("index");
    let m = tiny_model();
    let m = m.to_str().unwrap();
    let index = |scans: &str| {
        crate::util::run_ok(&[
            "index",
            "--data",
            d,
            "--scans",
            scans,
            "--model",
            m,
            "--index",
            idx.to_str().unwrap(),
            "-q",
        ])
    };
    index("gZ6f7yhEvPG");
    let idx = std::fs::canonicalize(&idx).unwrap().display().to_string();
    let warm = Warm::new(dir.path(), &idx);
    let text = ["a living room with a sofa", "--json", "--top", "0"];
    let (before, _) = warm.locate(true, &text);
    let pid = warm.pid().unwrap();
    assert!(warm.status().contains("generation 1"));

    index("gZ6f7yhEvPG,YmJkqBEsHnH");
    let (cold, _) = warm.locate(false, &text);
    let (hot, _) = warm.locate(true, &text);
    assert_eq!(hot, cold);
    assert_ne!(hot, before, "the new scan's views are in the answer");
    assert_eq!(warm.pid(), Some(pid), "the same process");
    assert!(warm.status().contains("generation 2"));

    // A new index made in the same directory: the process is stale, exits, and the call is
    // answered as a one-shot locate answers it (by a new warm process).
    std::fs::remove_dir_all(&idx).unwrap();
    index_with(d, m, &idx);
    let (cold, _) = warm.locate(false, &text);
    let (hot, _) = warm.locate(true, &text);
    assert_eq!(hot, cold);
    assert!(wait_until(Duration::from_secs(5), || !alive(pid)));
    assert_ne!(warm.pid(), Some(pid));
}

#[test]
fn a_process_of_another_build_or_a_changed_model_is_replaced() {
    let dir = tempdir();
    let data = image_dataset(&dir.path().join("data"), &SMALL_SCANS[..1], 3);
    let model = crate::util::copy_of_tiny_model(dir.path());
    let idx = dir.path().join("index");
    index_with(
        data.to_str().unwrap(),
        model.to_str().unwrap(),
        idx.to_str().unwrap(),
    );
    let idx = std::fs::canonicalize(&idx).unwrap().display().to_string();
    let warm = Warm::new(dir.path(), &idx);
    let text = ["a kitchen", "--json"];
    let (cold, _) = warm.locate(false, &text);

    // Another build (a copy of the binary: another modification time) started by hand.
    let old = dir.path().join("vlloc-old");
    std::fs::copy(env!("CARGO_BIN_EXE_vlloc"), &old).unwrap();
    let mut other = std::process::Command::new(&old);
    other
        .args([
            "serve",
            "--warm",
            "--index",
            &idx,
            "--idle",
            "60",
            "--threads",
            "1",
        ])
        .env("VLLOC_RUNTIME_DIR", &warm.runtime)
        .env("VLLOC_ORT_CACHE", "off")
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null());
    let mut other = other.spawn().unwrap();
    assert!(wait_until(Duration::from_secs(60), || warm.pid().is_some()));
    assert!(warm.status().contains("another vlloc build"));
    let (hot, err) = warm.locate(true, &text);
    assert_eq!(hot, cold);
    assert!(err.contains("started a warm process"), "{err}");
    // The old build's process was asked to stop.
    assert!(wait_until(Duration::from_secs(5), || other
        .try_wait()
        .unwrap()
        .is_some()));
    let pid = warm.pid().unwrap();
    assert_ne!(pid, other.id());

    // A request this build cannot read (an op of a later one): from a client expecting
    // another identity it is a mismatch, so that client replaces the process; without an
    // identity it is an error.
    let later_op = |expect: &str| {
        let body = format!(r#"{{{expect}"op": {{"translate": {{"to": "fr"}}}}}}"#);
        let mut stream = std::os::unix::net::UnixStream::connect(warm.socket()).unwrap();
        stream
            .set_read_timeout(Some(Duration::from_secs(30)))
            .unwrap();
        stream
            .write_all(&(body.len() as u32).to_be_bytes())
            .unwrap();
        stream.write_all(body.as_bytes()).unwrap();
        let mut len = [0u8; 4];
        stream.read_exact(&mut len).unwrap();
        let mut reply = vec![0u8; u32::from_be_bytes(len) as usize];
        stream.read_exact(&mut reply).unwrap();
        String::from_utf8(reply).unwrap()
    };
    let other_build =
        r#""expect": {"protocol": 99, "build": "later", "index": "/x", "model": null}, "#;
    let reply = later_op(other_build);
    assert!(reply.starts_with(r#"{"mismatch":"#), "{reply}");
    let reply = later_op("");
    assert!(reply.starts_with(r#"{"error":"#), "{reply}");
    assert_eq!(warm.pid(), Some(pid), "still answering");

    // The model's files change (same bytes, a new modification time): the process is
    // stale, exits, and a new one answers.
    let file = model.join("text_model.onnx");
    let f = std::fs::File::options().write(true).open(&file).unwrap();
    f.set_modified(std::time::SystemTime::now() + Duration::from_secs(5))
        .unwrap();
    let (hot, err) = warm.locate(true, &text);
    assert_eq!(hot, cold);
    assert!(err.contains("started a warm process"), "{err}");
    assert!(wait_until(Duration::from_secs(5), || !alive(pid)));
    assert_ne!(warm.pid(), Some(pid));
}

#[test]
fn embed_text_through_the_warm_process_prints_the_same_bytes() {
    let dir = tempdir();
    let idx = build(dir.path(), &SMALL_SCANS[..1]);
    let warm = Warm::new(dir.path(), &idx);
    let long = "a very long description of a room ".repeat(20);
    let m = tiny_model();
    for json in [false, true] {
        let mut args = vec![
            "embed",
            "--text",
            "a kitchen",
            "--text",
            &long,
            "--threads",
            "1",
        ];
        args.extend(["--text", "a hall with stairs"]);
        if json {
            args.push("--json");
        }
        let mut cold_args = args.clone();
        cold_args.extend(["--model", m.to_str().unwrap()]);
        let (cold, cold_err) = warm.ok(&cold_args, &[]);
        let mut hot_args = args.clone();
        hot_args.extend(["--warm", "--index", &idx]);
        let (hot, hot_err) = warm.ok(&hot_args, &[]);
        assert_eq!(hot, cold);
        assert_eq!(cold.lines().count(), 3);
        fn warning(e: &str) -> Vec<&str> {
            e.lines().filter(|l| l.contains("tokens")).collect()
        }
        assert_eq!(warning(&hot_err), warning(&cold_err));
        assert_eq!(warning(&cold_err).len(), 1, "{cold_err}");
    }
    let status = warm.status();
    assert!(status.contains("2 answered"), "{status}");
}
