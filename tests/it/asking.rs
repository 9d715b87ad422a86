//! Asking end to end: a reply in words to an asked question weighs as the structured answer
//! does, and `eval --protocol ask:K` has a simulated person answer vlloc's questions from
//! facts.jsonl, beside random questions and no questions.
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use serde_json::Value;

use crate::negation::{by_view, calibrate, calibrated_setup, locate_json, scan_of};
use crate::util::{run_err, run_ok, tempdir};

#[test]
fn a_reply_in_words_to_an_asked_question_weighs_as_the_structured_answer() {
    let dir = tempdir();
    let (data, index, _) = calibrated_setup(dir.path());
    calibrate(&data, &index, &[]);
    let scan = scan_of(&data);
    for (reply, answer) in [
        ("no", "sofa=no"),
        ("I don't see one", "sofa=no"),
        ("yes, there is a sofa", "sofa=yes"),
        ("yeah", "sofa=yes"),
    ] {
        let (said, _) = locate_json(&index, &scan, &["A room.", reply, "--asked", "sofa"]);
        let (structured, _) = locate_json(&index, &scan, &["A room.", "--answer", answer]);
        let turns = said["turns"].as_array().unwrap();
        assert_eq!(turns.len(), 2, "{said}");
        assert_eq!(turns[1]["text"], "a sofa", "{reply:?}: {said}");
        assert_same_probabilities(&said, &structured, &format!("{reply:?}"));
    }
    // Unasked, a bare "no" is no evidence: the answer is the first turn's alone.
    let (alone, _) = locate_json(&index, &scan, &["A room."]);
    let (unasked, _) = locate_json(&index, &scan, &["A room.", "no"]);
    assert_eq!(by_view(&alone), by_view(&unasked));
}

/// Asserts that two answers give every view the same probability, to 1e-6.
fn assert_same_probabilities(got: &Value, want: &Value, what: &str) {
    let (got, want) = (by_view(got), by_view(want));
    assert_eq!(got.len(), want.len(), "{what}");
    for (view, (_, p)) in &want {
        assert!(
            (got[view].1 - p).abs() < 1e-6,
            "{what} at {view}: {} vs {p}",
            got[view].1
        );
    }
}

/// `locate --server URL --scan SCAN --top 0 --json ARGS...`'s document.
fn served_locate_json(url: &str, scan: &str, args: &[&str]) -> Value {
    let mut all = vec![
        "locate", "--server", url, "--scan", scan, "--top", "0", "--json",
    ];
    all.extend_from_slice(args);
    serde_json::from_str(&run_ok(&all)).unwrap()
}

/// Every line of a `--per-query` file.
fn records(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn eval_ask(index: &Path, queries: &Path, extra: &[&str], per_query: &Path) -> Value {
    let mut args = vec![
        "eval",
        "--index",
        index.to_str().unwrap(),
        "--queries",
        queries.to_str().unwrap(),
        "--protocol",
        "ask:2",
        "--rerank",
        "none",
        "--per-query",
        per_query.to_str().unwrap(),
        "--json",
        "-q",
    ];
    args.extend_from_slice(extra);
    serde_json::from_str(&run_ok(&args)).unwrap()
}

/// The error of `eval --protocol ask:2`.
fn ask_err(index: &Path, queries: &Path) -> String {
    run_err(&[
        "eval",
        "--index",
        index.to_str().unwrap(),
        "--queries",
        queries.to_str().unwrap(),
        "--protocol",
        "ask:2",
    ])
}

#[test]
fn eval_ask_has_a_person_answer_from_the_facts_beside_two_controls() {
    let dir = tempdir();
    let (data, index, _) = calibrated_setup(dir.path());
    let queries = data.join("queries.jsonl");
    let no_calibration = ask_err(&index, &queries);
    assert!(
        no_calibration.contains("calibration.json"),
        "{no_calibration}"
    );
    calibrate(&data, &index, &[]);
    let per_query = dir.path().join("per-query.jsonl");
    let report = eval_ask(&index, &queries, &[], &per_query);
    let asking = &report["asking"];
    assert_eq!(asking["follow_ups"], 2);
    let n = report["modes"]["none"]["n"].as_u64().unwrap();
    assert!(n > 0);
    for asker in ["best", "random", "none"] {
        let turns = asking["turns"][asker].as_array().unwrap();
        assert_eq!(turns.len(), 3, "turns 0..=2 of {asker}");
        assert_eq!(
            turns[0], report["modes"]["none"],
            "turn 0 is the query's own answer"
        );
        assert!(turns.iter().all(|t| t["n"].as_u64() == Some(n)));
    }
    let none = asking["turns"]["none"].as_array().unwrap();
    assert!(
        none.iter().all(|t| *t == none[0]),
        "no questions, no change"
    );

    // The replies are the truth of facts.jsonl at the target, and nothing else.
    let facts: BTreeMap<(String, String), BTreeSet<String>> =
        std::fs::read_to_string(data.join("facts.jsonl"))
            .unwrap()
            .lines()
            .map(|l| {
                let f: Value = serde_json::from_str(l).unwrap();
                let key = (
                    f["scan"].as_str().unwrap().to_string(),
                    f["view"].as_str().unwrap().to_string(),
                );
                let shown = f["visible"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .chain(f["objects"].as_array().unwrap())
                    .map(|n| n.as_str().unwrap().replace('_', " "))
                    .chain([f["room_type"].as_str().unwrap().to_string()])
                    .collect();
                (key, shown)
            })
            .collect();
    let asked: Vec<Value> = records(&per_query)
        .into_iter()
        .filter(|r| r.get("asker").is_some())
        .collect();
    assert_eq!(
        asked.len() as u64,
        n * 3 * 3,
        "a record per query, asker and turn"
    );
    let mut questions = BTreeMap::<&str, usize>::new();
    for r in &asked {
        let Some(category) = r["question"].as_str() else {
            assert!(
                r["turn"] == 0 || r["asker"] == "none" || r["asker"] == "best",
                "{r}"
            );
            continue;
        };
        *questions.entry(r["asker"].as_str().unwrap()).or_default() += 1;
        let reply = r["reply"].as_str().unwrap().to_lowercase();
        let shown = &facts[&(
            r["scan"].as_str().unwrap().to_string(),
            r["target"].as_str().unwrap().to_string(),
        )];
        let yes = reply.starts_with("yes") || reply.starts_with("yeah");
        assert_eq!(yes, shown.contains(category), "{r}");
    }
    assert!(
        questions["best"] > 0 && questions["random"] > 0,
        "{questions:?}"
    );

    // A person told that every view shows nothing says no to everything.
    let empty = dir.path().join("empty-facts.jsonl");
    let blank: Vec<String> = std::fs::read_to_string(data.join("facts.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut f: Value = serde_json::from_str(l).unwrap();
            f["visible"] = Value::Array(vec![]);
            f["objects"] = Value::Array(vec![]);
            f["room_type"] = Value::String("no room".into());
            f.to_string()
        })
        .collect();
    std::fs::write(&empty, blank.join("\n") + "\n").unwrap();
    let blank_per_query = dir.path().join("blank-per-query.jsonl");
    eval_ask(
        &index,
        &queries,
        &["--facts", empty.to_str().unwrap()],
        &blank_per_query,
    );
    let replies: Vec<String> = records(&blank_per_query)
        .iter()
        .filter_map(|r| {
            r.get("reply")
                .and_then(Value::as_str)
                .map(str::to_lowercase)
        })
        .collect();
    assert!(!replies.is_empty());
    assert!(
        replies
            .iter()
            .all(|r| r.starts_with("no") || r.starts_with("i don't") || r == "nope"),
        "{replies:?}"
    );

    // Without facts.jsonl the protocol says what it needs.
    let moved = dir.path().join("queries.jsonl");
    std::fs::copy(&queries, &moved).unwrap();
    let missing = ask_err(&index, &moved);
    assert!(
        missing.contains("facts.jsonl") && missing.contains("--facts"),
        "{missing}"
    );
}

#[test]
fn a_server_reads_a_reply_to_an_asked_question_as_locate_does() {
    let dir = tempdir();
    let (index, scan, server) = crate::sessions::calibrated_server(dir.path());
    let index = Path::new(&index);
    let (local, _) = locate_json(index, &scan, &["A room.", "no", "--asked", "sofa"]);
    let remote = served_locate_json(&server.url, &scan, &["--asked", "sofa", "A room.", "no"]);
    assert_eq!(remote["turns"][1]["text"], "a sofa", "{remote}");
    assert_eq!(remote["turns"][1]["evidence"], "against", "{remote}");
    assert_same_probabilities(&remote, &local, "served");
    let long = "x".repeat(300);
    let refused = run_err(&[
        "locate",
        "--server",
        &server.url,
        "--scan",
        &scan,
        "--asked",
        &long,
        "A room.",
        "no",
    ]);
    assert!(refused.contains("at most 256"), "{refused}");
}

/// The index's phrase vectors, by phrase, read straight from its catalog.
fn phrase_rows(index: &Path) -> BTreeMap<String, Vec<u8>> {
    let conn = rusqlite::Connection::open(index.join("catalog.sqlite")).unwrap();
    let mut stmt = conn
        .prepare("SELECT phrase, vector FROM phrase_vectors ORDER BY phrase")
        .unwrap();
    stmt.query_map([], |r| Ok((r.get(0)?, r.get(1)?)))
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap()
}

fn set_phrase_vector(index: &Path, phrase: &str, vector: &[u8]) {
    let conn = rusqlite::Connection::open(index.join("catalog.sqlite")).unwrap();
    conn.execute(
        "UPDATE phrase_vectors SET vector = ?2 WHERE phrase = ?1",
        rusqlite::params![phrase, vector],
    )
    .unwrap();
}

#[test]
fn suggestions_score_the_phrase_vectors_the_index_stored() {
    let dir = tempdir();
    let (data, index, _) = calibrated_setup(dir.path());
    calibrate(&data, &index, &[]);
    let scan = scan_of(&data);
    let stored = phrase_rows(&index);
    // The building's vocabulary (its annotated categories and room types), once each.
    for phrase in ["a sofa", "a living room", "a mirror"] {
        assert!(stored.contains_key(phrase), "{phrase}: {:?}", stored.keys());
    }
    let info: Value = serde_json::from_str(&run_ok(&[
        "info",
        "--index",
        index.to_str().unwrap(),
        "--json",
    ]))
    .unwrap();
    assert_eq!(info["phrases"], stored.len(), "{info}");
    let suggest = ["A room.", "--suggest", "20"];
    let (from_index, _) = locate_json(&index, &scan, &suggest);
    let asked = from_index["suggestions"].as_array().unwrap();
    assert!(asked.len() >= 2, "{from_index}");

    // Encoded at query time instead, the vectors and so the suggestions are the same.
    let conn = rusqlite::Connection::open(index.join("catalog.sqlite")).unwrap();
    conn.execute("DELETE FROM phrase_vectors", []).unwrap();
    drop(conn);
    let (encoded, _) = locate_json(&index, &scan, &suggest);
    assert_eq!(encoded["suggestions"], from_index["suggestions"]);

    // And the stored vectors are what is scored: given the first question's phrase the
    // second one's vector, the first question is weighed otherwise.
    let (first, second) = (
        asked[0]["phrase"].as_str().unwrap(),
        asked[1]["phrase"].as_str().unwrap(),
    );
    let model = dir.path().join("model");
    let reindex = || -> Value {
        let args = crate::util::index_args(&data, &index, &model, &["--json"]);
        serde_json::from_str(&run_ok(&args)).unwrap()
    };
    // Indexed again with the rows gone, every phrase is encoded again, to the same bytes.
    let rerun = reindex();
    assert_eq!(rerun["phrases"], stored.len(), "encoded again: {rerun}");
    assert_eq!(phrase_rows(&index), stored);
    set_phrase_vector(&index, first, &stored[second]);
    let (swapped, _) = locate_json(&index, &scan, &suggest);
    let gain_of = |answer: &Value, phrase: &str| {
        answer["suggestions"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["phrase"] == phrase)
            .map(|s| {
                (
                    s["gain_bits"].as_f64().unwrap(),
                    s["p_yes"].as_f64().unwrap(),
                )
            })
    };
    let before = gain_of(&from_index, first).unwrap();
    let after = gain_of(&swapped, first);
    assert!(
        after.is_some_and(|a| a != before),
        "{before:?} -> {after:?}: {swapped}"
    );
    assert_eq!(gain_of(&swapped, second), gain_of(&from_index, second));
    // A run that finds every phrase stored encodes none.
    let again = reindex();
    assert_eq!(again["phrases"], 0, "{again}");

    // A damaged row (here all zeros: norm 0) is never trusted: its phrase is encoded
    // instead, and the next run mends it.
    set_phrase_vector(&index, first, &stored[first]);
    set_phrase_vector(&index, second, &vec![0u8; stored[second].len()]);
    let (damaged, _) = locate_json(&index, &scan, &suggest);
    assert_eq!(damaged["suggestions"], from_index["suggestions"]);
    let mended = reindex();
    assert_eq!(mended["phrases"], 1, "{mended}");
    assert_eq!(phrase_rows(&index), stored);
}

#[test]
fn a_server_weighs_structured_answers_as_locate_does_and_refuses_bad_ones() {
    let dir = tempdir();
    let (index, scan, server) = crate::sessions::calibrated_server(dir.path());
    let index = Path::new(&index);
    let answers = ["--answer", "sofa=no", "--answer", "living room=yes"];
    let mut local_args = vec!["A room."];
    local_args.extend(answers);
    let (local, _) = locate_json(index, &scan, &local_args);
    let mut remote_args = vec!["A room."];
    remote_args.extend(answers);
    let remote = served_locate_json(&server.url, &scan, &remote_args);
    assert_eq!(remote["turns"], local["turns"], "{remote}");
    assert_same_probabilities(&remote, &local, "served");
    // The answers count: without them the answer is another.
    let (alone, _) = locate_json(index, &scan, &["A room."]);
    assert_ne!(by_view(&alone), by_view(&local));

    let post = |body: Value| -> (u16, String) {
        let mut r = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .build()
            .new_agent()
            .post(&format!("{}/locate", server.url))
            .header("Content-Type", "application/json")
            .send(body.to_string())
            .unwrap();
        (r.status().as_u16(), r.body_mut().read_to_string().unwrap())
    };
    let many: Vec<Value> = (0..33)
        .map(|_| serde_json::json!({"category": "sofa", "yes": true}))
        .collect();
    for (answers, says) in [
        (
            serde_json::json!([{"category": " ", "yes": true}]),
            "answer 1: a category is 1 to 256 characters, not 0",
        ),
        (
            serde_json::json!([{"category": "x".repeat(300), "yes": true}]),
            "not 300",
        ),
        (
            serde_json::json!([{"category": "sofa", "yes": "no"}]),
            "invalid request",
        ),
        (
            serde_json::json!([{"category": "sofa", "yes": true, "why": 1}]),
            "unknown field",
        ),
        (Value::Array(many), "33 answers are over the limit of 32"),
    ] {
        let (status, text) =
            post(serde_json::json!({"text": "A room.", "scan": scan, "answers": answers}));
        assert_eq!(status, 400, "{text}");
        assert!(text.contains(says), "{says:?}: {text}");
    }
}
