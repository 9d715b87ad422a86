//! Negation end to end: `vlloc calibrate` fits a calibration beside a model, and `locate` and
//! `eval` weigh a phrase said to be absent by 1 − q(phrase | view) with it, and not at all
//! without one.
use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::util::{copy_of_tiny_model, run_err, run_ok, tempdir};

/// A one-flat synthetic dataset with dialogues and negations, indexed with a copy of the tiny
/// model: (data, index, model copy).
pub(crate) fn calibrated_setup(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let data = dir.join("data");
    let index = dir.join("index");
    let model = copy_of_tiny_model(dir);
    run_ok(&[
        "synth",
        "--out",
        data.to_str().unwrap(),
        "--seed",
        "3",
        "--rooms",
        "4",
        "--width",
        "128",
        "--queries-per-view",
        "1",
        "--dialogues-per-view",
        "1",
        "--negations-per-view",
        "1",
    ]);
    crate::util::index_with(
        data.to_str().unwrap(),
        model.to_str().unwrap(),
        index.to_str().unwrap(),
    );
    (data, index, model)
}

pub(crate) fn calibrate(data: &Path, index: &Path, extra: &[&str]) -> String {
    crate::util::stdout_of_success(calibrate_output(data, index, extra), "vlloc calibrate")
}

/// What `vlloc calibrate` on `data`'s facts and queries over `index` printed, and how it ended.
fn calibrate_output(data: &Path, index: &Path, extra: &[&str]) -> std::process::Output {
    let facts = data.join("facts.jsonl");
    let queries = data.join("queries.jsonl");
    let mut args = vec![
        "calibrate",
        "--index",
        index.to_str().unwrap(),
        "--facts",
        facts.to_str().unwrap(),
        "--queries",
        queries.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    crate::util::run(&args)
}

pub(crate) fn locate_json(index: &Path, scan: &str, turns: &[&str]) -> (Value, String) {
    let mut args = vec![
        "locate",
        "--index",
        index.to_str().unwrap(),
        "--scan",
        scan,
        "--top",
        "0",
        "--json",
    ];
    args.extend_from_slice(turns);
    let out = crate::util::run(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    (
        serde_json::from_slice(&out.stdout).unwrap(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The error of `vlloc locate --scan SCAN TEXT`, which must fail.
fn locate_err(index: &Path, scan: &str, text: &str) -> String {
    run_err(&[
        "locate",
        "--index",
        index.to_str().unwrap(),
        "--scan",
        scan,
        text,
    ])
}

/// view id -> (score, probability) of a `locate --top 0 --json` answer.
pub(crate) fn by_view(answer: &Value) -> std::collections::BTreeMap<String, (f64, f64)> {
    answer["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|h| {
            (
                h["view"].as_str().unwrap().to_string(),
                (
                    h["score"].as_f64().unwrap(),
                    h["probability"].as_f64().unwrap(),
                ),
            )
        })
        .collect()
}

pub(crate) fn scan_of(data: &Path) -> String {
    std::fs::read_to_string(data.join("connectivity/scans.txt"))
        .unwrap()
        .lines()
        .next()
        .unwrap()
        .to_string()
}

#[test]
fn calibrating_on_an_index_without_lines_of_sight_says_so() {
    let dir = tempdir();
    let (data, index, _model) = calibrated_setup(dir.path());
    let scan = scan_of(&data);
    let conn = rusqlite::Connection::open(index.join("catalog.sqlite")).unwrap();
    conn.execute("DELETE FROM sight", []).unwrap();
    drop(conn);
    let out = calibrate_output(&data, &index, &[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains(&format!(
            "warning: scan {scan} has annotated objects but no lines of sight:"
        )),
        "{stderr}"
    );
}

#[test]
fn a_calibrated_model_weighs_a_phrase_said_to_be_absent_by_one_minus_q() {
    let dir = tempdir();
    let (data, index, model) = calibrated_setup(dir.path());
    let scan = scan_of(&data);

    // No calibration yet: the negated phrase is not used, and the user is told.
    let (plain, _) = locate_json(&index, &scan, &["A bathroom."]);
    let (unweighed, stderr) = locate_json(&index, &scan, &["A bathroom.", "There is no window."]);
    assert!(
        stderr.contains("calibration.json") && stderr.contains("a window"),
        "{stderr}"
    );
    assert_eq!(by_view(&unweighed), by_view(&plain));

    let printed = calibrate(&data, &index, &[]);
    let path = model.join("calibration.json");
    assert!(printed.contains(path.to_str().unwrap()), "{printed}");
    // Beside the curves, what the annotation alone tells (a log-loss, at most the base
    // rate's, which is at most ln 2).
    let alone: f64 = printed
        .split("the annotation alone (the score left out): log-loss ")
        .nth(1)
        .and_then(|rest| rest.split(',').next())
        .and_then(|x| x.parse().ok())
        .unwrap_or_else(|| panic!("no annotation-alone line: {printed}"));
    assert!(
        alone > 0.0 && alone <= std::f64::consts::LN_2 + 1e-9,
        "{printed}"
    );
    let mut calibration: Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    assert!(
        calibration["annotated"]["shared"]["room"].as_f64().unwrap() > 0.0,
        "synthetic .house objects give curves that use them: {}",
        calibration["annotated"]
    );
    // The brute force below is of the curves of the score alone (the annotated ones also
    // need each view's room contents: their arithmetic is unit-tested in the library).
    calibration["annotated"] = Value::Null;
    std::fs::write(&path, calibration.to_string()).unwrap();
    assert!(calibration["fitted_on"]["dialogues"].as_u64().unwrap() > 0);
    assert!(calibration["fitted_on"]["pairs"].as_u64().unwrap() > 0);
    let t = calibration["turn_temperature"].as_f64().unwrap();
    let shared = &calibration["visibility"]["shared"];
    let curve = calibration["visibility"]["categories"]
        .get("window")
        .unwrap_or(shared);
    let (a, b) = (curve["a"].as_f64().unwrap(), curve["b"].as_f64().unwrap());

    // The fused answer is the description's softmax times 1 − q of the phrase, renormalised.
    let (window, _) = locate_json(&index, &scan, &["a window"]);
    let (negated, stderr) = locate_json(&index, &scan, &["A bathroom.", "There is no window."]);
    assert!(!stderr.contains("warning"), "{stderr}");
    let turns = negated["turns"].as_array().unwrap();
    assert_eq!(turns.len(), 2, "{turns:?}");
    assert_eq!(turns[1]["text"], "a window");
    assert_eq!(turns[1]["evidence"], "against");
    assert_eq!(turns[0]["evidence"], "for");
    let table = run_ok(&[
        "locate",
        "--index",
        index.to_str().unwrap(),
        "--scan",
        &scan,
        "A bathroom.",
        "There is no window.",
    ]);
    assert!(
        table.starts_with("read as: for \"A bathroom.\"; against \"a window\"\n"),
        "{table}"
    );
    let plain_table = run_ok(&[
        "locate",
        "--index",
        index.to_str().unwrap(),
        "--scan",
        &scan,
        "A bathroom.",
    ]);
    assert!(!plain_table.contains("read as"), "{plain_table}");
    let (p, w, n) = (by_view(&plain), by_view(&window), by_view(&negated));
    let unnormalised: Vec<(String, f64)> = p
        .iter()
        .map(|(v, (_, prob))| {
            let q = 1.0 / (1.0 + (-(a * w[v].0 + b)).exp());
            (v.clone(), prob * (1.0 - q))
        })
        .collect();
    let z: f64 = unnormalised.iter().map(|u| u.1).sum();
    for (v, u) in &unnormalised {
        let got = n[v].1;
        assert!(
            (got - u / z).abs() < 1e-5,
            "view {v}: {got} against {}",
            u / z
        );
    }
    // A structured answer: no is the same evidence as the negation, yes weighs by q.
    let (answered_no, _) = locate_json(&index, &scan, &["--answer", "window=no", "A bathroom."]);
    assert_eq!(by_view(&answered_no), n);
    let (answered_yes, _) = locate_json(&index, &scan, &["--answer", "window=yes", "A bathroom."]);
    assert_eq!(answered_yes["turns"][1]["evidence"], "present");
    let y = by_view(&answered_yes);
    let unnormalised: Vec<(String, f64)> = p
        .iter()
        .map(|(v, (_, prob))| {
            let q = 1.0 / (1.0 + (-(a * w[v].0 + b)).exp());
            (v.clone(), prob * q)
        })
        .collect();
    let z: f64 = unnormalised.iter().map(|u| u.1).sum();
    for (v, u) in &unnormalised {
        assert!(
            (y[v].1 - u / z).abs() < 1e-5,
            "view {v}: {} against {}",
            y[v].1,
            u / z
        );
    }
    let bad = run_err(&[
        "locate",
        "--index",
        index.to_str().unwrap(),
        "--scan",
        &scan,
        "--answer",
        "window=maybe",
        "A hall.",
    ]);
    assert!(bad.contains("yes or no"), "{bad}");

    // A dialogue of two descriptions is fused at the fitted temperature.
    let (one, _) = locate_json(&index, &scan, &["A bathroom."]);
    let (other, _) = locate_json(&index, &scan, &["There's a sink."]);
    let (both, _) = locate_json(&index, &scan, &["A bathroom.", "There's a sink."]);
    let (one, other, both) = (by_view(&one), by_view(&other), by_view(&both));
    let logits: Vec<(String, f64)> = one
        .keys()
        .map(|v| (v.clone(), (one[v].1.ln() + other[v].1.ln()) / t))
        .collect();
    let max = logits.iter().map(|l| l.1).fold(f64::MIN, f64::max);
    let z: f64 = logits.iter().map(|l| (l.1 - max).exp()).sum();
    for (v, l) in &logits {
        let want = (l - max).exp() / z;
        assert!(
            (both[v].1 - want).abs() < 1e-4,
            "view {v}: {} vs {want}",
            both[v].1
        );
    }
}

#[test]
fn a_stale_or_damaged_calibration_is_named_and_a_bare_no_is_no_evidence() {
    let dir = tempdir();
    let (data, index, model) = calibrated_setup(dir.path());
    let scan = scan_of(&data);
    let path = model.join("calibration.json");
    calibrate(&data, &index, &[]);
    let good = std::fs::read_to_string(&path).unwrap();

    // Fitted for another model: not used, and said so.
    let mut stale: Value = serde_json::from_str(&good).unwrap();
    stale["model_fingerprint"] = "0".repeat(64).into();
    std::fs::write(&path, stale.to_string()).unwrap();
    let (_, stderr) = locate_json(&index, &scan, &["A hall.", "No window here."]);
    assert!(
        stderr.contains("fitted for another model") && stderr.contains("a window"),
        "{stderr}"
    );

    // Damaged: an error naming the file.
    std::fs::write(&path, &good[..good.len() / 2]).unwrap();
    let err = locate_err(&index, &scan, "A hall.");
    assert!(err.contains("calibration.json"), "{err}");
    let mut hot: Value = serde_json::from_str(&good).unwrap();
    hot["turn_temperature"] = 1e9.into();
    std::fs::write(&path, hot.to_string()).unwrap();
    let err = locate_err(&index, &scan, "A hall.");
    assert!(
        err.contains("calibration.json") && err.contains("turn_temperature"),
        "{err}"
    );
    std::fs::write(&path, &good).unwrap();

    // A bare "no" answers a question nobody asked: no evidence, and a warning.
    let (alone, _) = locate_json(&index, &scan, &["A hall."]);
    let (with_no, stderr) = locate_json(&index, &scan, &["A hall.", "No."]);
    assert!(stderr.contains("not asked"), "{stderr}");
    assert_eq!(by_view(&alone), by_view(&with_no));
    let err = locate_err(&index, &scan, "No.");
    assert!(err.contains("names nothing to look for"), "{err}");
}

#[test]
fn eval_ranks_negation_queries_as_locate_does_and_runs_the_controls() {
    let dir = tempdir();
    let (data, index, _) = calibrated_setup(dir.path());
    calibrate(&data, &index, &[]);
    let queries = data.join("queries.jsonl");
    let negations: Vec<Value> = std::fs::read_to_string(&queries)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap())
        .filter(|q| q["kind"] == "negation")
        .take(3)
        .collect();
    assert!(!negations.is_empty(), "synth wrote negation queries");
    let subset = dir.path().join("negations.jsonl");
    let lines: Vec<String> = negations.iter().map(Value::to_string).collect();
    std::fs::write(&subset, lines.join("\n") + "\n").unwrap();
    let eval = |extra: &[&str]| -> Vec<Value> {
        let per_query = dir.path().join("per-query.jsonl");
        let mut args = vec![
            "eval",
            "--index",
            index.to_str().unwrap(),
            "--queries",
            subset.to_str().unwrap(),
            "--rerank",
            "none",
            "-q",
            "--per-query",
            per_query.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        run_ok(&args);
        std::fs::read_to_string(&per_query)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    let read = eval(&[]);
    for q in &negations {
        let text = q["text"].as_str().unwrap();
        let scan = q["scan"].as_str().unwrap();
        let (answer, _) = locate_json(&index, scan, &[text]);
        let rank = answer["results"]
            .as_array()
            .unwrap()
            .iter()
            .position(|h| h["view"] == q["view"])
            .unwrap()
            + 1;
        let record = read.iter().find(|r| r["id"] == q["id"]).unwrap();
        assert_eq!(record["rank"].as_u64(), Some(rank as u64), "{q}");
    }
    // The controls read the same queries differently.
    let dropped = eval(&["--negation", "drop"]);
    let literal = eval(&["--negation", "literal"]);
    assert_eq!(dropped.len(), read.len());
    assert_eq!(literal.len(), read.len());
    let first = eval(&["--first-turn-only"]);
    assert_eq!(first.len(), read.len());
    let err = run_err(&[
        "eval",
        "--index",
        index.to_str().unwrap(),
        "--queries",
        subset.to_str().unwrap(),
        "--negation",
        "ignore",
    ]);
    assert!(err.contains("read, drop or literal"), "{err}");
}

#[test]
fn calibrating_on_facts_of_other_buildings_or_a_missing_file_is_an_error_writing_nothing() {
    let dir = tempdir();
    let (data, index, model) = calibrated_setup(dir.path());
    let other = dir.path().join("other");
    run_ok(&[
        "synth",
        "--out",
        other.to_str().unwrap(),
        "--seed",
        "4",
        "--rooms",
        "2",
        "--width",
        "64",
    ]);
    let facts = other.join("facts.jsonl");
    let queries = data.join("queries.jsonl");
    let index = index.to_str().unwrap();
    let err = run_err(&[
        "calibrate",
        "--index",
        index,
        "--facts",
        facts.to_str().unwrap(),
        "--queries",
        queries.to_str().unwrap(),
    ]);
    assert!(
        err.contains("facts.jsonl") && err.contains("none of its views"),
        "{err}"
    );
    let missing = dir.path().join("nope.jsonl");
    let err = run_err(&[
        "calibrate",
        "--index",
        index,
        "--facts",
        missing.to_str().unwrap(),
        "--queries",
        queries.to_str().unwrap(),
    ]);
    assert!(err.contains("nope.jsonl"), "{err}");
    assert!(!model.join("calibration.json").exists(), "nothing written");
}

#[test]
fn with_the_buildings_objects_a_denied_thing_weighs_most_against_the_rooms_that_have_it() {
    let dir = tempdir();
    let (data, index, _) = calibrated_setup(dir.path());
    calibrate(&data, &index, &[]);
    let scan_id = scan_of(&data);
    let scan = vlloc::dataset::Dataset::open(&data)
        .unwrap()
        .load_scan(&scan_id)
        .unwrap();
    let object = scan
        .objects
        .iter()
        .find(|o| o.region.is_some() && o.name.is_some())
        .expect("synth annotates its objects");
    let name = object.name.clone().unwrap();
    let (plain, _) = locate_json(&index, &scan_id, &["A room."]);
    let denial = format!("There is no {name}.");
    let (negated, _) = locate_json(&index, &scan_id, &["A room.", &denial]);
    let (p, n) = (by_view(&plain), by_view(&negated));
    // Which rooms have one, by the annotation's rule (its own unit test pins the rule).
    let phrase = vlloc::conversation::evidence::phrase_of(&name);
    let rooms: Vec<bool> = vlloc::conversation::annotation::placements(&scan, &phrase)
        .unwrap()
        .iter()
        .map(|at| at.in_room)
        .collect();
    let (mut with, mut without) = (Vec::new(), Vec::new());
    for (v, view) in scan.views.iter().enumerate() {
        let ratio = n[&view.id].1 / p[&view.id].1;
        if rooms[v] {
            with.push(ratio)
        } else {
            without.push(ratio)
        }
    }
    assert!(!with.is_empty() && !without.is_empty(), "{name}");
    let max_with = with.iter().copied().fold(f64::MIN, f64::max);
    let min_without = without.iter().copied().fold(f64::MAX, f64::min);
    assert!(
        max_with < min_without,
        "every view of a room with a {name} loses more than any other: {with:?} vs {without:?}"
    );
}

#[test]
fn suggested_questions_are_about_the_building_ranked_by_gain_and_need_a_calibration() {
    let dir = tempdir();
    let (data, index, _) = calibrated_setup(dir.path());
    let scan = scan_of(&data);
    let i = index.to_str().unwrap();
    let args = [
        "locate",
        "--index",
        i,
        "--scan",
        &scan,
        "--suggest",
        "3",
        "--json",
    ];
    let mut uncalibrated = args.to_vec();
    uncalibrated.push("A room.");
    let out = crate::util::run(&uncalibrated);
    assert!(out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("calibration.json"),
        "said why there are no suggestions"
    );
    calibrate(&data, &index, &[]);
    let mut asked = args.to_vec();
    asked.push("A room with a sofa.");
    let answer: Value = serde_json::from_str(&run_ok(&asked)).unwrap();
    let suggestions = answer["suggestions"].as_array().unwrap();
    assert!(
        !suggestions.is_empty() && suggestions.len() <= 3,
        "{answer}"
    );
    let building = vlloc::dataset::Dataset::open(&data)
        .unwrap()
        .load_scan(&scan)
        .unwrap();
    let known: Vec<String> = building
        .objects
        .iter()
        .flat_map(|o| [o.name.clone(), o.mpcat40.clone()])
        .flatten()
        .map(|n| n.replace('_', " "))
        .chain(building.regions.iter().map(|r| r.name().to_string()))
        .collect();
    let mut last = f64::INFINITY;
    for s in suggestions {
        let category = s["category"].as_str().unwrap();
        assert!(
            known.iter().any(|k| k == category),
            "{category} is in the building"
        );
        assert_ne!(category, "sofa", "what the query names is not asked");
        let gain = s["gain_bits"].as_f64().unwrap();
        assert!(gain > 0.0 && gain <= last, "best first: {suggestions:?}");
        last = gain;
        let p_yes = s["p_yes"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&p_yes));
        let question = s["question"].as_str().unwrap();
        assert!(question.ends_with('?') && question.contains(s["phrase"].as_str().unwrap()));
    }
    let too_many = run_err(&[
        "locate",
        "--index",
        i,
        "--scan",
        &scan,
        "--suggest",
        "21",
        "A room.",
    ]);
    assert!(too_many.contains("at most 20"), "{too_many}");
}
