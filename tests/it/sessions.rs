//! `vlloc serve`'s sessions over a real socket: a conversation kept by the server answers as
//! `POST /locate` with all its turns, reads a bare "yes"/"no" as the answer to the question it
//! suggested (or to the one a turn names), answers with `/map`'s document when asked,
//! expires, is bounded, serialises its turns, follows a new generation, and
//! `locate --server --session` drives one from the command line.
use std::path::Path;
use std::time::{Duration, Instant};

use serde_json::{Value, json};

use crate::negation::{calibrate, calibrated_setup, locate_json, scan_of};
use crate::util::{SMALL_SCANS, Served, image_dataset, run, run_err, run_ok, tempdir};

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(60)))
        .build()
        .into()
}

/// `METHOD url/path` with a JSON body (POST) or none; the status and the JSON answer (null
/// when there is no body).
pub(crate) fn call(url: &str, method: &str, path: &str, body: Option<&Value>) -> (u16, Value) {
    let url = format!("{url}{path}");
    let agent = agent();
    let mut r = match (method, body) {
        ("POST", Some(body)) => agent
            .post(&url)
            .header("Content-Type", "application/json")
            .send(body.to_string()),
        ("GET", _) => agent.get(&url).call(),
        ("DELETE", _) => agent.delete(&url).call(),
        ("PUT", _) => agent
            .put(&url)
            .header("Content-Type", "application/json")
            .send("{}"),
        _ => panic!("{method} {path}"),
    }
    .unwrap();
    let status = r.status().as_u16();
    let text = r.body_mut().read_to_string().unwrap();
    let value = if text.is_empty() {
        Value::Null
    } else {
        serde_json::from_str(&text).unwrap_or_else(|e| panic!("{e}: {text}"))
    };
    (status, value)
}

/// Starts a session and returns its id.
fn start(url: &str, body: Value) -> String {
    let (status, session) = call(url, "POST", "/sessions", Some(&body));
    assert_eq!(status, 201, "{session}");
    session["id"].as_str().unwrap().to_string()
}

/// Says `text` in session `id`: the answer (status 200 asserted).
fn say(url: &str, id: &str, text: &str) -> Value {
    let (status, answer) = call(
        url,
        "POST",
        &format!("/sessions/{id}/turns"),
        Some(&json!({ "text": text })),
    );
    assert_eq!(status, 200, "{text}: {answer}");
    answer
}

/// The probability of every view of an answer, by view id.
fn probabilities(answer: &Value) -> Vec<(String, f64)> {
    let mut p: Vec<(String, f64)> = answer["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|h| {
            (
                h["view"].as_str().unwrap().to_string(),
                h["probability"].as_f64().unwrap(),
            )
        })
        .collect();
    p.sort_by(|a, b| a.0.cmp(&b.0));
    p
}

/// Two answers agree: the same views with the same probabilities (to the last digits that
/// encoding the same texts in other batches may move), and the same rooms.
fn assert_same_answer(a: &Value, b: &Value, what: &str) {
    let (pa, pb) = (probabilities(a), probabilities(b));
    assert_eq!(pa.len(), pb.len(), "{what}: results");
    assert!(!pa.is_empty(), "{what}: no results");
    for ((va, xa), (vb, xb)) in pa.iter().zip(&pb) {
        assert_eq!(va, vb, "{what}");
        assert!((xa - xb).abs() <= 1e-5, "{what}: {va}: {xa} vs {xb}");
    }
    let rooms = |x: &Value| -> Vec<(Value, f64)> {
        x["rooms"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| (r["region"].clone(), r["probability"].as_f64().unwrap()))
            .collect()
    };
    let (ra, rb) = (rooms(a), rooms(b));
    assert_eq!(ra.len(), rb.len(), "{what}: rooms");
    for ((ga, xa), (gb, xb)) in ra.iter().zip(&rb) {
        assert_eq!(ga, gb, "{what}: rooms");
        assert!((xa - xb).abs() <= 1e-5, "{what}: room {ga}: {xa} vs {xb}");
    }
}

/// The pieces of an answer's `turns` that came from turn `k`: (evidence, text).
pub(crate) fn pieces_of(answer: &Value, k: u64) -> Vec<(String, String)> {
    answer["turns"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|t| t["part_of"] == k)
        .map(|t| {
            (
                t["evidence"].as_str().unwrap().to_string(),
                t["text"].as_str().unwrap().to_string(),
            )
        })
        .collect()
}

fn categories(answer: &Value) -> Vec<String> {
    answer["suggestions"]
        .as_array()
        .map(|s| {
            s.iter()
                .map(|s| s["category"].as_str().unwrap().to_string())
                .collect()
        })
        .unwrap_or_default()
}

/// A calibrated synthetic building's index, its scan, and `vlloc serve` over it.
pub(crate) fn calibrated_server(dir: &Path) -> (String, String, Served) {
    let (data, index, _) = calibrated_setup(dir);
    calibrate(&data, &index, &[]);
    let i = index.to_str().unwrap().to_string();
    let server = crate::util::serve(&["--index", &i]);
    (i, scan_of(&data), server)
}

/// A calibrated synthetic building: each turn of a session answers as `/locate` with every
/// turn so far, a bare "no" and a bare "yes" answer the question suggested first, and the
/// session can be read back, deleted, and refused when unknown.
#[test]
fn a_session_answers_as_locate_with_all_its_turns_and_reads_bare_answers() {
    let dir = tempdir();
    let (index, scan, server) = calibrated_server(dir.path());
    let (i, url) = (index.as_str(), server.url.as_str());

    // Every question the building allows, so that one answered would show if asked again.
    let (status, created) = call(
        url,
        "POST",
        "/sessions",
        Some(&json!({"scan": scan, "top": 0, "suggest": 20})),
    );
    assert_eq!(status, 201, "{created}");
    let id = created["id"].as_str().unwrap().to_string();
    assert_eq!(id.len(), 32);
    assert!(id.bytes().all(|b| b.is_ascii_hexdigit()), "{id}");
    assert_eq!(created["scan"], scan.as_str());
    assert_eq!(created["suggest"], 20);
    assert_eq!(created["turns"], json!([]));
    assert_eq!(created["answer"], Value::Null);
    assert_ne!(
        start(url, json!({ "scan": scan })),
        id,
        "every session its own id"
    );

    let locate = |turns: &[&str]| {
        let body = json!({"turns": turns, "scan": scan, "top": 0, "suggest": 20});
        let (status, answer) = call(url, "POST", "/locate", Some(&body));
        assert_eq!(status, 200, "{answer}");
        answer
    };
    // Turns said one at a time answer as /locate with all of them at once.
    // Neither turn is a reply to the question asked before it ("there is a window" is no
    // "yes"), so /locate without questions reads them alike.
    let said = ["A room with a sofa.", "there is a window, but no bed"];
    let mut answer = Value::Null;
    let mut asked_before = vec![Value::Null];
    for k in 0..said.len() {
        answer = say(url, &id, said[k]);
        asked_before.push(
            categories(&answer)
                .first()
                .map_or(Value::Null, |c| json!(c)),
        );
        let at_once = locate(&said[..=k]);
        assert_same_answer(&answer, &at_once, &format!("turn {k}"));
        assert_eq!(
            answer["turns"], at_once["turns"],
            "turn {k}: the same pieces"
        );
        assert_eq!(answer["text"], at_once["text"]);
        assert_eq!(categories(&answer), categories(&at_once), "turn {k}");
        assert!(answer["generation"].as_i64().unwrap() >= 1);
        assert!(answer["timings"]["encode_ms"].as_f64().unwrap() >= 0.0);
    }

    // A "no" replies to the question the last answer put first: the same evidence as saying
    // its thing is not there.
    let asked = categories(&answer)
        .into_iter()
        .next()
        .expect("the calibrated model suggests questions");
    let (_, session) = call(url, "GET", &format!("/sessions/{id}"), None);
    assert_eq!(session["asked_next"], asked.as_str());
    assert_eq!(session["asked"], json!(asked_before[..2]));
    let answer = say(url, &id, "I don't see one");
    let denied = format!("there is no {asked}");
    let spelled_out = locate(&[said[0], said[1], &denied]);
    assert_same_answer(&answer, &spelled_out, "a bare no");
    assert_eq!(pieces_of(&answer, 2), pieces_of(&spelled_out, 2));
    assert_eq!(pieces_of(&answer, 2)[0].0, "against");
    assert!(
        !categories(&answer).contains(&asked),
        "what was answered is not asked again: {:?}",
        categories(&answer)
    );

    // A "yes": as `locate --asked CATEGORY` reads it, evidence that the thing is in view.
    let asked_next = categories(&answer)
        .into_iter()
        .next()
        .expect("more questions");
    let answer = say(url, &id, "Yes, I do.");
    let (cli, _) = locate_json(
        Path::new(i),
        &scan,
        &[
            "--suggest",
            "20",
            said[0],
            said[1],
            &denied,
            "Yes, I do.",
            "--asked",
            &asked_next,
        ],
    );
    assert_same_answer(&answer, &cli, "a bare yes");
    assert_eq!(answer["turns"], cli["turns"]);
    assert_eq!(pieces_of(&answer, 3)[0].0, "present");

    // The session as it stands: its turns, how each was read, the last answer.
    let (status, session) = call(url, "GET", &format!("/sessions/{id}"), None);
    assert_eq!(status, 200);
    assert_eq!(
        session["turns"],
        json!([said[0], said[1], "I don't see one", "Yes, I do."])
    );
    assert_eq!(
        session["asked"],
        json!([asked_before[0], asked_before[1], asked, asked_next])
    );
    assert_eq!(session["answer"]["results"], answer["results"]);
    assert_eq!(session["top"], 0);

    // Refusals: bad bodies, unknown scans, unknown or malformed ids, other methods.
    for (body, want) in [
        (json!({"scan": "NOPE"}), 404),
        (json!({"scan": scan, "index": "/etc"}), 400),
        (json!({"scan": scan, "rerank": "sideways"}), 400),
        (json!({"scan": scan, "temperature": 0}), 400),
        (json!({"scan": scan, "suggest": 21}), 400),
        (json!({"top": 1}), 400),
    ] {
        let (status, answer) = call(url, "POST", "/sessions", Some(&body));
        assert_eq!(status, want, "{body}: {answer}");
        assert!(answer["error"].is_string());
    }
    let turns = format!("/sessions/{id}/turns");
    for (body, want) in [
        (json!({"text": "  "}), 400),
        (json!({"text": "a bed", "scan": scan}), 400),
        (json!({"text": "word ".repeat(1000)}), 413),
    ] {
        assert_eq!(call(url, "POST", &turns, Some(&body)).0, want, "{body}");
    }
    assert_eq!(call(url, "GET", &turns, None).0, 405);
    assert_eq!(call(url, "PUT", &format!("/sessions/{id}"), None).0, 405);
    assert_eq!(call(url, "GET", "/sessions", None).0, 405);
    assert_eq!(
        call(url, "GET", &format!("/sessions/{id}/other"), None).0,
        404
    );
    let (_, session) = call(url, "GET", &format!("/sessions/{id}"), None);
    assert_eq!(
        session["turns"].as_array().unwrap().len(),
        4,
        "refusals add no turn"
    );

    let (status, body) = call(url, "DELETE", &format!("/sessions/{id}"), None);
    assert_eq!((status, body), (204, Value::Null));
    let unknown = "0123456789abcdef0123456789abcdef";
    for path in [
        format!("/sessions/{id}"),
        format!("/sessions/{unknown}"),
        "/sessions/..%2F..%2Fetc".to_string(),
    ] {
        let (status, answer) = call(url, "GET", &path, None);
        assert_eq!(status, 404, "{path}: {answer}");
    }
    let (status, answer) = call(url, "DELETE", &format!("/sessions/{id}"), None);
    assert_eq!(status, 404);
    assert!(
        answer["error"]
            .as_str()
            .unwrap()
            .contains("POST /sessions starts one"),
        "{answer}"
    );
    let (status, _) = call(url, "POST", &turns, Some(&json!({"text": "a bed"})));
    assert_eq!(status, 404);

    cli_sessions(url, &scan, &locate);
}

/// A turn may say which suggested question it replies to (`"asked"`: the person answered the
/// second one), and may ask for `/map`'s document (`"map": true`, the page's one request a
/// turn); bad values of either are 400s that name the field.
#[test]
fn a_turn_names_the_question_it_replies_to_and_brings_the_map() {
    let dir = tempdir();
    let (index, scan, server) = calibrated_server(dir.path());
    let (i, url) = (index.as_str(), server.url.as_str());
    let settings = json!({"scan": scan, "top": 0, "suggest": 3});
    let turn =
        |id: &str, body: Value| call(url, "POST", &format!("/sessions/{id}/turns"), Some(&body));

    // With "map": true the first turn answers as POST /map with that turn: the same drawing,
    // distances and ranking, and /locate's document beside them.
    let first = "A room with a sofa.";
    let id = start(url, settings.clone());
    let (status, drawn) = turn(&id, json!({"text": first, "map": true}));
    assert_eq!(status, 200, "{drawn}");
    let body = json!({"turns": [first], "scan": scan, "top": 0, "suggest": 3});
    let (status, mapped) = call(url, "POST", "/map", Some(&body));
    assert_eq!(status, 200, "{mapped}");
    assert!(drawn["svg"].as_str().unwrap().contains("<svg"), "{drawn}");
    for field in ["scan", "svg", "distances", "order"] {
        assert_eq!(drawn[field], mapped[field], "{field}");
    }
    assert_same_answer(&drawn["answer"], &mapped["answer"], "the map's answer");
    let (_, session) = call(url, "GET", &format!("/sessions/{id}"), None);
    assert_eq!(
        session["answer"]["results"], drawn["answer"]["results"],
        "the session keeps the answer"
    );

    // "asked" names the second suggestion: a bare yes replies to it, as `locate --asked`
    // reads it, and not to the first (the session's rule without "asked").
    let suggested = categories(&drawn["answer"]);
    assert!(suggested.len() >= 2, "two questions: {suggested:?}");
    let yes = "Yes, I do.";
    let (status, answer) = turn(&id, json!({"text": yes, "asked": suggested[1]}));
    assert_eq!(status, 200, "{answer}");
    let (cli, _) = locate_json(
        Path::new(i),
        &scan,
        &["--suggest", "3", first, yes, "--asked", &suggested[1]],
    );
    assert_same_answer(&answer, &cli, "a yes to the second question");
    assert_eq!(answer["turns"], cli["turns"]);
    assert_eq!(pieces_of(&answer, 1)[0].0, "present");
    let (_, session) = call(url, "GET", &format!("/sessions/{id}"), None);
    assert_eq!(session["asked"], json!([null, suggested[1]]));
    // The same yes without "asked" (or with null) replies to the first question instead.
    for asked in [None, Some(Value::Null)] {
        let other = start(url, settings.clone());
        say(url, &other, first);
        let mut body = json!({ "text": yes });
        if let Some(asked) = asked {
            body["asked"] = asked;
        }
        let (status, to_first) = turn(&other, body);
        assert_eq!(status, 200, "{to_first}");
        assert_ne!(
            pieces_of(&to_first, 1),
            pieces_of(&answer, 1),
            "another thing"
        );
        let (_, session) = call(url, "GET", &format!("/sessions/{other}"), None);
        assert_eq!(session["asked"], json!([null, suggested[0]]));
    }

    // Bad values: a 400 whose message names the field; the session is left as it was.
    let long = "x".repeat(257);
    for (body, names) in [
        (json!({"text": "no", "asked": ""}), "\"asked\" is empty"),
        (json!({"text": "no", "asked": "  "}), "\"asked\" is empty"),
        (
            json!({"text": "no", "asked": long}),
            "\"asked\" is 257 characters",
        ),
        (
            json!({"text": "no", "asked": 5}),
            "\"asked\" must be a category",
        ),
        (
            json!({"text": "no", "asked": ["mirror"]}),
            "\"asked\" must be a category",
        ),
        (
            json!({"text": "a bed", "map": "yes"}),
            "\"map\" must be true or false",
        ),
        (
            json!({"text": "a bed", "map": 1}),
            "\"map\" must be true or false",
        ),
    ] {
        let (status, refused) = turn(&id, body.clone());
        assert_eq!(status, 400, "{body}: {refused}");
        let message = refused["error"].as_str().unwrap();
        assert!(message.contains(names), "{body}: {message}");
    }
    let (_, session) = call(url, "GET", &format!("/sessions/{id}"), None);
    assert_eq!(
        session["turns"],
        json!([first, yes]),
        "refusals add no turn"
    );
}

/// `vlloc locate --server URL --session new|ID`.
fn cli_sessions(url: &str, scan: &str, locate: &dyn Fn(&[&str]) -> Value) {
    let out = run(&[
        "locate",
        "--server",
        url,
        "--session",
        "new",
        "--scan",
        scan,
        "--top",
        "0",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let id = String::from_utf8(out.stdout).unwrap().trim().to_string();
    assert_eq!(id.len(), 32, "the id alone on stdout: {id}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains(&format!("vlloc: session {id}")), "{stderr}");
    let said = ["A room with a sofa.", "there is a window"];
    let mut answer = Value::Null;
    for turn in said {
        answer = serde_json::from_str(&run_ok(&[
            "locate",
            "--server",
            url,
            "--session",
            &id,
            "--json",
            turn,
        ]))
        .unwrap();
    }
    assert_same_answer(&answer, &locate(&said), "locate --session");
    assert_eq!(answer["turns"], locate(&said)["turns"]);
    let table = run_ok(&["locate", "--server", url, "--session", &id, "a lamp"]);
    assert!(table.contains("rank") && table.contains("ask: "), "{table}");
    let (_, session) = call(url, "GET", &format!("/sessions/{id}"), None);
    assert_eq!(session["turns"].as_array().unwrap().len(), 3);

    // Turns given with --session new are its first turns; the id goes to stderr.
    let out = run(&[
        "locate",
        "--server",
        url,
        "--session",
        "new",
        "--scan",
        scan,
        "--top",
        "0",
        "--json",
        said[0],
        said[1],
    ]);
    assert!(out.status.success());
    let answer: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_same_answer(&answer, &locate(&said), "locate --session new TURNS");
    assert!(String::from_utf8_lossy(&out.stderr).contains("vlloc: session "));

    let err = run_err(&[
        "locate",
        "--server",
        url,
        "--session",
        &id,
        "--top",
        "3",
        "a bed",
    ]);
    assert!(err.contains("--top is a setting of the session"), "{err}");
    let err = run_err(&["locate", "--server", url, "--session", "new", "a bed"]);
    assert!(err.contains("needs --scan"), "{err}");
    let err = run_err(&["locate", "--server", url, "--session", &id]);
    assert!(err.contains("say the next turn"), "{err}");
    let err = run_err(&[
        "locate",
        "--server",
        url,
        "--session",
        "../../locate",
        "a bed",
    ]);
    assert!(err.contains("not a session id"), "{err}");
    let gone = "0123456789abcdef0123456789abcdef";
    let err = run_err(&["locate", "--server", url, "--session", gone, "a bed"]);
    assert!(err.contains("404"), "{err}");
}

/// A server of a tiny-model index of the first small scan built under `dir` (the second
/// scan's data is there too, to index later), started with `args`.
fn small_server(dir: &Path, args: &[&str]) -> (Served, String, String) {
    let data = image_dataset(&dir.join("data"), &SMALL_SCANS[..2], 4);
    let idx = dir.join("index");
    let (d, i) = (data.to_str().unwrap(), idx.to_str().unwrap());
    crate::util::run_ok(&[
        "index",
        "--data",
        d,
        "--scans",
        SMALL_SCANS[0],
        "--model",
        crate::util::tiny_model().to_str().unwrap(),
        "--index",
        i,
        "-q",
    ]);
    let mut all = vec!["--index", i];
    all.extend(args);
    (crate::util::serve(&all), d.to_string(), i.to_string())
}

#[test]
fn an_idle_session_expires() {
    let dir = tempdir();
    let (server, _, _) = small_server(dir.path(), &["--session-idle", "1"]);
    let url = server.url.as_str();
    let id = start(url, json!({"scan": SMALL_SCANS[0]}));
    say(url, &id, "a kitchen");
    assert_eq!(call(url, "GET", &format!("/sessions/{id}"), None).0, 200);
    // The server last used it before this instant: 1.2 s later it has been idle over 1 s.
    std::thread::sleep(Duration::from_millis(1200));
    let (status, answer) = call(url, "GET", &format!("/sessions/{id}"), None);
    assert_eq!(status, 404, "{answer}");
    assert!(
        answer["error"].as_str().unwrap().contains("over 1 s"),
        "{answer}"
    );
    let err = run_err(&["serve", "--index", "x", "--session-idle", "0"]);
    assert!(err.contains("session-idle"), "{err}");
    let err = run_err(&["serve", "--index", "x", "--max-sessions", "10001"]);
    assert!(err.contains("max-sessions"), "{err}");
}

/// At most `--max-sessions` are kept (the one used longest ago goes first), two turns posted
/// at once on one session both land one after the other, a session has at most 32 turns,
/// and a session goes on over a newly committed generation.
#[test]
fn sessions_are_bounded_serialise_their_turns_and_follow_new_generations() {
    let dir = tempdir();
    let (server, d, i) = small_server(dir.path(), &["--max-sessions", "2"]);
    let url = server.url.as_str();
    let scan = SMALL_SCANS[0];
    let first = start(url, json!({ "scan": scan }));
    let second = start(url, json!({ "scan": scan }));
    // The first is used after the second was made: the second is the one used longest ago.
    assert_eq!(call(url, "GET", &format!("/sessions/{first}"), None).0, 200);
    let third = start(url, json!({ "scan": scan }));
    let kept = |id: &str| call(url, "GET", &format!("/sessions/{id}"), None).0;
    assert_eq!(kept(&second), 404, "evicted");
    assert_eq!((kept(&first), kept(&third)), (200, 200));
    let (_, health) = call(url, "GET", "/health", None);
    assert_eq!(health["sessions"], 2);

    // Two turns at once on one session: both land, one after the other (the later answer
    // fuses both turns, the earlier only its own).
    let said = ["a kitchen with a table", "a bedroom with a bed"];
    let barrier = std::sync::Barrier::new(2);
    let answers: Vec<Value> = std::thread::scope(|s| {
        let posts: Vec<_> = said
            .iter()
            .map(|text| {
                let (barrier, third) = (&barrier, &third);
                s.spawn(move || {
                    barrier.wait();
                    say(url, third, text)
                })
            })
            .collect();
        posts.into_iter().map(|p| p.join().unwrap()).collect()
    });
    let mut lines: Vec<usize> = answers
        .iter()
        .map(|a| a["text"].as_str().unwrap().lines().count())
        .collect();
    lines.sort();
    assert_eq!(lines, [1, 2], "one answer per turn, the second with both");
    let (_, session) = call(url, "GET", &format!("/sessions/{third}"), None);
    let mut turns: Vec<&str> = session["turns"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_str().unwrap())
        .collect();
    turns.sort();
    assert_eq!(turns, [said[1], said[0]]);

    // A session has at most 32 turns.
    for k in turns.len()..32 {
        say(url, &third, &format!("a hallway with {k} doors"));
    }
    let path = format!("/sessions/{third}/turns");
    let (status, answer) = call(url, "POST", &path, Some(&json!({"text": "a door"})));
    assert_eq!(status, 409, "{answer}");
    assert!(answer["error"].as_str().unwrap().contains("32 turns"));

    // A new generation: the session goes on over it, without encoding its turns again.
    let before = say(url, &first, "a kitchen");
    run_ok(&[
        "index",
        "--data",
        &d,
        "--scans",
        SMALL_SCANS[1],
        "--model",
        crate::util::tiny_model().to_str().unwrap(),
        "--index",
        &i,
        "-q",
    ]);
    let deadline = Instant::now() + Duration::from_secs(20);
    while call(url, "GET", "/health", None).1["scans"] != 2 {
        assert!(Instant::now() < deadline, "no new generation");
        std::thread::sleep(Duration::from_millis(100));
    }
    let after = say(url, &first, "a table");
    assert!(
        after["generation"].as_i64() > before["generation"].as_i64(),
        "{} then {}",
        before["generation"],
        after["generation"]
    );
    assert_eq!(after["text"], "a kitchen\na table");

    // The server's rules hold on the session routes: its own Host, no Origin but its own,
    // JSON posts. A page elsewhere can neither start, read, continue nor delete a session.
    let host = url.trim_start_matches("http://");
    let port = host.rsplit(':').next().unwrap();
    let body = format!(r#"{{"scan": "{scan}"}}"#);
    let raw = |method: &str, path: &str, headers: &str| {
        let body = if method == "POST" { body.as_str() } else { "" };
        let request = format!(
            "{method} {path} HTTP/1.1\r\n{headers}Content-Length: {}\r\nConnection: close\r\n\r\n{body}",
            body.len()
        );
        crate::serve::raw_request(url, request.as_bytes()).0
    };
    let json = "Content-Type: application/json\r\n";
    let routes = [
        ("POST", "/sessions".to_string()),
        ("GET", format!("/sessions/{first}")),
        ("POST", format!("/sessions/{first}/turns")),
        ("DELETE", format!("/sessions/{first}")),
    ];
    for (method, path) in &routes {
        let foreign_host = format!("Host: evil.example:{port}\r\n{json}");
        assert_eq!(raw(method, path, &foreign_host), 421, "{method} {path}");
        let foreign_origin = format!("Host: {host}\r\nOrigin: http://evil.example\r\n{json}");
        assert_eq!(raw(method, path, &foreign_origin), 403, "{method} {path}");
    }
    let plain = format!("Host: {host}\r\nContent-Type: text/plain\r\n");
    assert_eq!(raw("POST", "/sessions", &plain), 415);
    assert_eq!(
        raw("POST", &format!("/sessions/{first}/turns"), &plain),
        415
    );
    assert_eq!(kept(&first), 200, "refused requests leave the session be");
    let own = format!("Host: {host}\r\nOrigin: http://{host}\r\n{json}");
    assert_eq!(raw("POST", "/sessions", &own), 201);
    let huge = json!({ "text": "a".repeat(100_000) });
    let (status, _) = call(
        url,
        "POST",
        &format!("/sessions/{first}/turns"),
        Some(&huge),
    );
    assert_eq!(status, 413, "the body limit holds");
}
