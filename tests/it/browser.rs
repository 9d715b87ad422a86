//! `vlloc serve`'s page in a real headless Chromium, driven over the WebDriver protocol
//! (plain HTTP to Debian's /usr/bin/chromedriver; nothing is downloaded): a description
//! typed, the answer checked against `vlloc locate --json`, a second turn, a typed "no" and
//! a click on the second suggested question's Yes each read by the page's server session as
//! the reply to its question (as `locate --asked` reads it), a click on the map, the console
//! read for errors, screenshots at a desktop and a phone width under `target/screenshots/`,
//! a session the server evicted started again with the turns so far, and start over deleting
//! the session.
//!
//! A missing browser fails the test with the command that installs it (`make browser`);
//! `VLLOC_SKIP_BROWSER=1` turns that into a loud skip.
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{Value, json};

use crate::sessions::pieces_of;
use crate::util::{copy_of_tiny_model, run_ok, tempdir};

const CHROMEDRIVER: &str = "/usr/bin/chromedriver";
const CHROMIUM: &str = "/usr/bin/chromium";

/// A child process killed when dropped.
struct Killed(Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(60)))
        .build()
        .into()
}

/// One WebDriver session of chromedriver.
struct Driver {
    url: String,
    session: String,
    _chromedriver: Killed,
    _profile: tempfile::TempDir,
}

impl Driver {
    fn start() -> Option<Driver> {
        if !Path::new(CHROMEDRIVER).exists() || !Path::new(CHROMIUM).exists() {
            let message = format!(
                "the browser test needs Debian's chromium and chromium-driver ({CHROMIUM}, \
                 {CHROMEDRIVER}): run `make browser` (apt-get, as root)"
            );
            if std::env::var_os("VLLOC_SKIP_BROWSER").is_some_and(|v| v == "1") {
                eprintln!("\n\n!!!!! SKIPPED: {message} (VLLOC_SKIP_BROWSER=1) !!!!!\n\n");
                return None;
            }
            panic!("{message}; or set VLLOC_SKIP_BROWSER=1 to skip it");
        }
        let port = TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let child = Command::new(CHROMEDRIVER)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("chromedriver starts");
        let chromedriver = Killed(child);
        let url = format!("http://127.0.0.1:{port}");
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            if let Ok(mut r) = agent().get(&format!("{url}/status")).call()
                && let Ok(text) = r.body_mut().read_to_string()
                && text.contains("\"ready\":true")
            {
                break;
            }
            assert!(Instant::now() < deadline, "chromedriver did not start");
            std::thread::sleep(Duration::from_millis(100));
        }
        let profile = tempdir();
        let caps = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": {
                "binary": CHROMIUM,
                "args": [
                    "--headless", "--no-sandbox", "--disable-gpu",
                    "--disable-background-networking", "--disable-component-update",
                    "--disable-sync", "--no-first-run", "--disable-dev-shm-usage",
                    "--window-size=1280,1000",
                    format!("--user-data-dir={}", profile.path().display()),
                ],
            },
            "goog:loggingPrefs": {"browser": "ALL"},
        }}});
        let answer = send(&url, "POST", "/session", Some(caps));
        let session = answer["sessionId"]
            .as_str()
            .unwrap_or_else(|| panic!("no session: {answer}"))
            .to_string();
        Some(Driver {
            url,
            session,
            _chromedriver: chromedriver,
            _profile: profile,
        })
    }

    fn call(&self, method: &str, path: &str, body: Option<Value>) -> Value {
        send(
            &self.url,
            method,
            &format!("/session/{}{path}", self.session),
            body,
        )
    }

    fn goto(&self, url: &str) {
        self.call("POST", "/url", Some(json!({ "url": url })));
    }

    /// Runs `script` (a function body; `arguments` are `args`) in the page and returns its value.
    fn js(&self, script: &str, args: Value) -> Value {
        self.call(
            "POST",
            "/execute/sync",
            Some(json!({"script": script, "args": args})),
        )
    }

    /// Waits until `script` returns something truthy; returns it.
    fn wait_for(&self, what: &str, script: &str) -> Value {
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            let v = self.js(script, json!([]));
            if !(v.is_null() || v == false || v == "" || v == 0) {
                return v;
            }
            assert!(Instant::now() < deadline, "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn element(&self, css: &str) -> String {
        let v = self.call(
            "POST",
            "/element",
            Some(json!({"using": "css selector", "value": css})),
        );
        v.as_object()
            .and_then(|o| o.values().next())
            .and_then(Value::as_str)
            .unwrap_or_else(|| panic!("no element {css}: {v}"))
            .to_string()
    }

    fn type_into(&self, css: &str, text: &str) {
        let id = self.element(css);
        self.call(
            "POST",
            &format!("/element/{id}/value"),
            Some(json!({ "text": text })),
        );
    }

    fn click(&self, css: &str) {
        let id = self.element(css);
        let v = self.call("POST", &format!("/element/{id}/click"), Some(json!({})));
        assert!(v.is_null(), "click {css}: {v}");
    }

    fn resize(&self, width: u32, height: u32) {
        self.call(
            "POST",
            "/window/rect",
            Some(json!({"width": width, "height": height})),
        );
    }

    fn screenshot(&self, path: &Path) {
        let v = self.call("GET", "/screenshot", None);
        let png = base64_decode(v.as_str().expect("a screenshot"));
        assert!(png.starts_with(b"\x89PNG"), "a PNG");
        std::fs::write(path, png).unwrap();
    }

    /// The browser's console since the last call (chromedriver's log endpoint).
    fn console(&self) -> Vec<Value> {
        let v = self.call("POST", "/se/log", Some(json!({"type": "browser"})));
        v.as_array().cloned().unwrap_or_default()
    }
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = agent()
            .delete(&format!("{}/session/{}", self.url, self.session))
            .call();
    }
}

/// One WebDriver command; returns its `value` (an error answer panics with its message).
fn send(url: &str, method: &str, path: &str, body: Option<Value>) -> Value {
    let full = format!("{url}{path}");
    let mut r = match (method, body) {
        ("GET", _) => agent().get(&full).call(),
        ("DELETE", _) => agent().delete(&full).call(),
        (_, body) => agent()
            .post(&full)
            .header("Content-Type", "application/json")
            .send(body.unwrap_or(json!({})).to_string()),
    }
    .unwrap_or_else(|e| panic!("{method} {path}: {e}"));
    let status = r.status().as_u16();
    let text = r.body_mut().read_to_string().unwrap();
    let v: Value = serde_json::from_str(&text).unwrap_or_else(|_| panic!("{path}: {text}"));
    assert_eq!(status, 200, "{method} {path}: {v}");
    v["value"].clone()
}

/// Standard base64 (the screenshots), without a dependency for it.
fn base64_decode(text: &str) -> Vec<u8> {
    let value = |c: u8| match c {
        b'A'..=b'Z' => c - b'A',
        b'a'..=b'z' => c - b'a' + 26,
        b'0'..=b'9' => c - b'0' + 52,
        b'+' => 62,
        b'/' => 63,
        _ => panic!("not base64: {c}"),
    };
    let bytes: Vec<u8> = text.bytes().filter(|&c| c != b'=' && c != b'\n').collect();
    let mut out = Vec::with_capacity(bytes.len() * 3 / 4);
    for chunk in bytes.chunks(4) {
        let n = chunk
            .iter()
            .enumerate()
            .fold(0u32, |n, (i, &c)| n | (value(c) as u32) << (18 - 6 * i));
        out.extend_from_slice(&n.to_be_bytes()[1..chunk.len()]);
    }
    out
}

/// The page's server, keeping one session at a time: a session the test starts beside the
/// page's evicts it, as a busy server would.
fn start_server(index: &str, data: &str) -> crate::util::Served {
    crate::util::serve(&["--index", index, "--data", data, "--max-sessions", "1"])
}

/// `GET url/path`: the status and the JSON answer.
fn get(url: &str, path: &str) -> (u16, Value) {
    crate::sessions::call(url, "GET", path, None)
}

/// The category of the first question the page shows.
fn asked_first(driver: &Driver) -> String {
    let v = driver.wait_for(
        "the suggested questions",
        "const l = document.querySelector('#ask .questions li'); return l && l.dataset.category",
    );
    v.as_str().unwrap().to_string()
}

fn screenshots() -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/screenshots");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn the_page_answers_like_locate_in_a_real_browser() {
    let started = Instant::now();
    let Some(driver) = Driver::start() else {
        return;
    };
    let dir = tempdir();
    let data = dir.path().join("data");
    let idx = dir.path().join("index");
    let (d, i) = (data.to_str().unwrap(), idx.to_str().unwrap());
    run_ok(&[
        "synth", "--out", d, "--scans", "2", "--seed", "3", "--rooms", "5", "--width", "256",
    ]);
    // The tiny model with a calibration (the demo model's curves under its fingerprint), so
    // that a negated phrase counts against views.
    let model = copy_of_tiny_model(dir.path());
    crate::util::index_with(d, model.to_str().unwrap(), i);
    let info: Value = serde_json::from_str(&run_ok(&["info", "--index", i, "--json"])).unwrap();
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/demo/calibration.json");
    let mut calibration: Value = serde_json::from_slice(&std::fs::read(demo).unwrap()).unwrap();
    calibration["model_fingerprint"] = info["model"]["fingerprint"].clone();
    std::fs::write(model.join("calibration.json"), calibration.to_string()).unwrap();
    let server = start_server(i, d);
    let url = server.url.clone();
    let ready = Instant::now();

    driver.goto(&format!("{url}/"));
    driver.wait_for("the scans", "return document.body.dataset.ready");
    let options = driver.js(
        "return [...document.querySelectorAll('#scan option')].map(o => o.value)",
        json!([]),
    );
    let scans: Vec<String> = serde_json::from_value(options).unwrap();
    assert_eq!(scans.len(), 2, "{scans:?}");
    // Pick the second scan with the keyboard: focus the picker, arrow down.
    driver.type_into("#scan", "\u{E015}");
    driver.wait_for(
        "the second scan chosen",
        &format!(
            "return document.querySelector('#scan').value === {:?}",
            scans[1]
        ),
    );
    let scan = scans[1].as_str();

    let first = "I'm in a kitchen with a table and a window";
    driver.type_into("#text", &format!("{first}\u{E007}"));
    driver.wait_for(
        "the first answer",
        "return document.body.dataset.answered === '1'",
    );
    let shown = |driver: &Driver| -> Vec<String> {
        let v = driver.js(
            "return [...document.querySelectorAll('#guesses button')].map(b => b.dataset.view)",
            json!([]),
        );
        serde_json::from_value(v).unwrap()
    };
    let locate_with = |extra: &[&str], turns: &[&str]| -> Value {
        let mut args = vec![
            "locate", "--index", i, "--json", "--scan", scan, "--top", "5",
        ];
        args.extend(extra);
        args.extend(turns);
        serde_json::from_str(&run_ok(&args)).unwrap()
    };
    let locate = |turns: &[&str]| locate_with(&[], turns);
    let views = |doc: &Value| -> Vec<String> {
        doc["results"]
            .as_array()
            .unwrap()
            .iter()
            .map(|h| h["view"].as_str().unwrap().to_string())
            .collect()
    };
    let cli = locate(&[first]);
    assert_eq!(
        shown(&driver),
        views(&cli),
        "the page shows locate's ranking"
    );
    assert_eq!(
        driver.js(
            "return document.querySelectorAll('#turns > li').length",
            json!([])
        ),
        1
    );
    let room = driver.js(
        "return document.querySelector('#room').textContent",
        json!([]),
    );
    let top_room = &cli["rooms"][0];
    let room_text = room.as_str().unwrap();
    if let Some(t) = top_room["type"].as_str() {
        assert!(room_text.contains(t), "{room_text} names {t}");
    }
    assert!(
        room_text.contains('%') || room_text.contains("match"),
        "{room_text}"
    );
    assert_eq!(
        driver.js("return document.activeElement.id", json!([])),
        "text",
        "the text box keeps the focus for the next turn"
    );
    let map_before = driver.js(
        "return document.querySelector('#map svg').outerHTML",
        json!([]),
    );
    assert!(map_before.as_str().unwrap().contains(&scan.to_string()));
    // Thumbnails of the top guesses load.
    driver.wait_for(
        "the thumbnails",
        "return [...document.querySelectorAll('#guesses img')].every(i => i.complete && i.naturalWidth > 0)",
    );

    // A second turn, with a negation: the conversation, the answer and the map follow. It is
    // typed while questions are shown, so it goes as the reply to the first, which it is not
    // ("there is no bed" names its own thing): locate --asked reads it the same.
    let first_question = asked_first(&driver);
    let second = "there is no bed";
    driver.type_into("#text", &format!("{second}\u{E007}"));
    driver.wait_for(
        "the second answer",
        "return document.body.dataset.answered === '2'",
    );
    let cli = locate_with(&["--asked", &first_question], &[first, second]);
    assert_eq!(shown(&driver), views(&cli), "after two turns");
    assert_eq!(
        driver.js(
            "return document.querySelectorAll('#turns > li').length",
            json!([])
        ),
        2
    );
    let against = cli["turns"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|t| t["evidence"] == "against")
        .count();
    assert!(against > 0, "locate read the negation: {}", cli["turns"]);
    assert_eq!(
        driver.js(
            "return document.querySelectorAll('#turns .tag.against').length",
            json!([])
        ),
        against
    );
    let map_after = driver.js(
        "return document.querySelector('#map svg').outerHTML",
        json!([]),
    );
    assert_ne!(map_before, map_after, "the map is redrawn");
    assert!(map_after.as_str().unwrap().contains(second));

    // Suggested questions, as the engine ranks them.
    let asked = driver.js(
        "return [...document.querySelectorAll('#ask .questions li')].map(l => l.dataset.category)",
        json!([]),
    );
    let cli_suggested = locate_with(
        &["--suggest", "3", "--asked", &first_question],
        &[first, second],
    );
    let expected: Vec<&str> = cli_suggested["suggestions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["category"].as_str().unwrap())
        .collect();
    assert_eq!(asked, json!(expected), "the page asks what locate suggests");
    assert!(expected.len() >= 2, "two questions to answer: {expected:?}");

    // A typed "no" replies to the first question: evidence against its thing, as `locate
    // --asked` reads it. Without the question it would be no evidence at all.
    let denied = expected[0].to_string();
    let no = "no, I don't see one";
    driver.type_into("#text", &format!("{no}\u{E007}"));
    driver.wait_for(
        "the answer to the typed no",
        "return document.body.dataset.answered === '3'",
    );
    let cli = locate_with(&["--asked", &denied], &[first, second, no]);
    assert_eq!(shown(&driver), views(&cli), "after the typed no");
    assert_eq!(pieces_of(&cli, 2)[0].0, "against", "{}", cli["turns"]);
    assert_eq!(
        driver.js(
            "return [...document.querySelectorAll('#turns > li:nth-child(3) .tag')].map(t => t.className)",
            json!([])
        ),
        json!(["tag against"]),
        "the page shows the no read against {denied}"
    );
    let unasked = locate(&[first, second, no]);
    assert!(
        pieces_of(&unasked, 2).is_empty(),
        "without its question a bare no is no evidence: {}",
        unasked["turns"]
    );

    // A click on the second question's Yes: the turn says it replies to that question, so it
    // is a yes to it (evidence "present"), not a description, and not a reply to the first.
    let second_question = driver.js(
        "return document.querySelectorAll('#ask .questions li')[1].dataset.category",
        json!([]),
    );
    let second_question = second_question.as_str().unwrap().to_string();
    let yes = driver.js(
        "return document.querySelectorAll('#ask .questions li')[1].querySelector('.answer').dataset.turn",
        json!([]),
    );
    let yes = yes.as_str().unwrap().to_string();
    assert!(yes.starts_with("Yes, "), "{yes}");
    driver.click("#ask .questions li:nth-child(2) .answer");
    driver.wait_for(
        "the answer to the question",
        "return document.body.dataset.answered === '4'",
    );
    assert_eq!(
        driver.js(
            "return document.querySelectorAll('#turns > li').length",
            json!([])
        ),
        4
    );
    // `locate --asked` names the question of the last turn only: the no before is spelled out
    // as what it was read as (tests/it/sessions.rs checks the two agree).
    let spelled_out = format!("there is no {denied}");
    let cli = locate_with(
        &["--asked", &second_question],
        &[first, second, &spelled_out, &yes],
    );
    assert_eq!(shown(&driver), views(&cli), "after the yes");
    assert_eq!(pieces_of(&cli, 3)[0].0, "present", "{}", cli["turns"]);
    let as_description = locate(&[first, second, no, &yes]);
    assert!(
        pieces_of(&as_description, 3)
            .iter()
            .all(|(e, _)| e == "for"),
        "read as a description, the yes would be evidence for: {}",
        as_description["turns"]
    );
    assert_eq!(
        driver.js(
            "return document.querySelectorAll('#turns > li:nth-child(4) .tag.present').length",
            json!([])
        ),
        1,
        "the page shows the yes"
    );
    // The server's session holds the conversation as the page said it.
    let page_session = driver.js("return document.body.dataset.session", json!([]));
    let page_session = page_session.as_str().expect("a session").to_string();
    let (status, session) = get(&url, &format!("/sessions/{page_session}"));
    assert_eq!(status, 200, "{session}");
    assert_eq!(session["turns"], json!([first, second, no, yes]));
    let asked_so_far = json!([null, first_question, denied, second_question]);
    assert_eq!(session["asked"], asked_so_far);
    let map_answered = driver.js(
        "return document.querySelector('#map svg').outerHTML",
        json!([]),
    );
    assert_ne!(
        map_after, map_answered,
        "the map is redrawn after the answer"
    );

    // A click on the map's second guess shows its panorama and its rank.
    driver.click("#map circle[data-rank='2']");
    driver.wait_for(
        "the panorama",
        "const i = document.querySelector('#pano-img'); return !document.querySelector('#pano').hidden && i.complete && i.naturalWidth > 0",
    );
    let caption = driver.js(
        "return document.querySelector('#pano-cap').textContent",
        json!([]),
    );
    let caption = caption.as_str().unwrap();
    assert!(caption.contains(&views(&cli)[1]), "{caption}");
    assert!(caption.contains("rank 2 of"), "{caption}");

    let shots = screenshots();
    driver.resize(1280, 1400);
    std::thread::sleep(Duration::from_millis(300));
    driver.screenshot(&shots.join("desktop.png"));
    driver.resize(390, 2400);
    std::thread::sleep(Duration::from_millis(300));
    let width = driver.js("return window.innerWidth", json!([]));
    driver.screenshot(&shots.join("phone.png"));
    let overflow = driver.js(
        "return document.documentElement.scrollWidth > window.innerWidth",
        json!([]),
    );
    assert_eq!(
        overflow, false,
        "the page fits a phone's width ({width} px)"
    );

    let errors: Vec<Value> = driver
        .console()
        .into_iter()
        .filter(|e| e["level"] == "SEVERE" || e["level"] == "WARNING")
        .collect();
    assert!(errors.is_empty(), "the browser's console: {errors:?}");

    // A session the server dropped: another client's session evicts the page's (the server
    // keeps one), so the next turn's 404 makes the page say so, start a new session with the
    // four turns so far (each with its question) and say the new turn there.
    driver.resize(1280, 1000);
    let (status, other) =
        crate::sessions::call(&url, "POST", "/sessions", Some(&json!({ "scan": scan })));
    assert_eq!(status, 201, "{other}");
    assert_eq!(get(&url, &format!("/sessions/{page_session}")).0, 404);
    let next_question = asked_first(&driver);
    let fifth = "a lamp by the door";
    driver.type_into("#text", &format!("{fifth}\u{E007}"));
    driver.wait_for(
        "the answer after the new session",
        "return document.body.dataset.answered === '5'",
    );
    let said = driver.js(
        "return document.querySelector('#status').textContent",
        json!([]),
    );
    let said = said.as_str().unwrap();
    assert!(
        said.contains("no longer had this conversation")
            && said.contains("started again with the 4 earlier turns"),
        "{said}"
    );
    let renewed = driver.js("return document.body.dataset.session", json!([]));
    let renewed = renewed.as_str().expect("a new session").to_string();
    assert_ne!(renewed, page_session);
    let (status, session) = get(&url, &format!("/sessions/{renewed}"));
    assert_eq!(status, 200, "{session}");
    assert_eq!(session["turns"], json!([first, second, no, yes, fifth]));
    let mut asked_now = asked_so_far.as_array().unwrap().clone();
    asked_now.push(json!(next_question));
    assert_eq!(
        session["asked"],
        json!(asked_now),
        "every turn with its question"
    );
    assert_eq!(
        shown(&driver),
        views(&session["answer"]),
        "the page shows the new session's answer"
    );
    assert_eq!(
        driver.js(
            "return document.querySelectorAll('#turns > li').length",
            json!([])
        ),
        5
    );
    // The one console error is the browser's note of that 404.
    let errors: Vec<Value> = driver
        .console()
        .into_iter()
        .filter(|e| e["level"] == "SEVERE" || e["level"] == "WARNING")
        .filter(|e| {
            let m = e["message"].as_str().unwrap_or_default();
            !(m.contains(&format!("/sessions/{page_session}/turns")) && m.contains("404"))
        })
        .collect();
    assert!(errors.is_empty(), "the browser's console: {errors:?}");

    // Start over empties the conversation and deletes the session.
    driver.click("#restart");
    driver.wait_for(
        "an empty conversation",
        "return document.querySelectorAll('#turns > li').length === 0 && !document.body.dataset.answered && !document.body.dataset.session",
    );
    let deadline = Instant::now() + Duration::from_secs(10);
    while get(&url, &format!("/sessions/{renewed}")).0 != 404 {
        assert!(Instant::now() < deadline, "start over deletes the session");
        std::thread::sleep(Duration::from_millis(100));
    }
    assert_eq!(get(&url, "/health").1["sessions"], 0);
    eprintln!(
        "browser test: {:.1} s in all, {:.1} s in the browser; screenshots in {}",
        started.elapsed().as_secs_f64(),
        ready.elapsed().as_secs_f64(),
        shots.display()
    );
}
