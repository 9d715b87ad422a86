//! `vlloc eval` end to end with the tiny CLIP: every query accounted for, the random row
//! equal to its analytic value, deterministic choices:N, per-query records.
use std::io::Write;
use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::util::{SMALL_SCANS, image_dataset, index_tiny, run_err, run_ok, tempdir, tiny_model};

/// Builds an index of the small scans (one panorama broken) and a query file with one query
/// per view plus three that must be skipped. Returns (index, queries path, evaluable count).
fn setup(dir: &Path) -> (String, String, usize) {
    let data = image_dataset(&dir.join("data"), &SMALL_SCANS, 5);
    let dataset = vlloc::dataset::Dataset::open(&data).unwrap();
    let broken_scan = dataset.load_scan(SMALL_SCANS[0]).unwrap();
    let broken = &broken_scan.views[2].id;
    std::fs::write(
        data.join(SMALL_SCANS[0])
            .join("matterport_stitched_images")
            .join(format!("{broken}.jpg")),
        b"",
    )
    .unwrap();
    let idx = dir.join("index");
    let m = tiny_model();
    let out = crate::util::run(&crate::util::index_args(&data, &idx, &m, &[]));
    assert_eq!(out.status.code(), Some(1), "one view failed");
    let queries = dir.join("queries.jsonl");
    let mut f = std::fs::File::create(&queries).unwrap();
    let words = [
        "kitchen",
        "bedroom",
        "hallway",
        "bathroom with a mirror",
        "sofa and plant",
    ];
    let mut n = 0;
    for scan in SMALL_SCANS {
        for (i, v) in dataset.load_scan(scan).unwrap().views.iter().enumerate() {
            writeln!(
                f,
                r#"{{"id": "{scan}-{i}", "scan": "{scan}", "view": "{}", "text": "a {}"}}"#,
                v.id,
                words[i % words.len()]
            )
            .unwrap();
            n += 1;
        }
    }
    writeln!(
        f,
        r#"{{"id": "x1", "scan": "NOSUCHSCAN1", "view": "abc", "text": "a room"}}"#
    )
    .unwrap();
    writeln!(
        f,
        r#"{{"id": "x2", "scan": "{}", "view": "nosuchview", "text": "a room"}}"#,
        SMALL_SCANS[1]
    )
    .unwrap();
    (
        idx.to_str().unwrap().into(),
        queries.to_str().unwrap().into(),
        n - 1,
    )
}

fn eval(idx: &str, queries: &str, extra: &[&str]) -> Value {
    let mut args = vec!["eval", "--index", idx, "--queries", queries, "--json", "-q"];
    args.extend_from_slice(extra);
    serde_json::from_str(&run_ok(&args)).unwrap()
}

#[test]
fn every_query_is_accounted_for_and_the_random_row_is_analytic() {
    let dir = tempdir();
    let (idx, queries, evaluable) = setup(dir.path());
    let doc = eval(&idx, &queries, &[]);
    assert_eq!(doc["protocol"], "all");
    assert_eq!(doc["queries"], evaluable + 3);
    assert_eq!(doc["skipped"], 3);
    assert_eq!(doc["skipped_by_reason"]["unknown_scan"], 1);
    assert_eq!(doc["skipped_by_reason"]["unknown_view"], 1);
    assert_eq!(doc["skipped_by_reason"]["view_without_vector"], 1);
    for mode in ["none", "expected-distance", "within:3"] {
        let m = &doc["modes"][mode];
        assert_eq!(m["n"], evaluable, "{mode}");
        for key in ["success", "hits_at_1", "close", "mrr"] {
            let v = m[key].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&v), "{mode} {key} = {v}");
        }
        assert!(
            m["same_room"].is_null(),
            "no region data, so no same-room rate"
        );
    }
    // The random row, computed here from the distance matrices: candidates are the views
    // with a vector (all but one in the first scan).
    let data = dir.path().join("data");
    let (mut hits, mut mrr, mut close, mut error, mut queries_n) = (0.0, 0.0, 0.0, 0.0, 0usize);
    for (si, scan) in SMALL_SCANS.iter().enumerate() {
        let d: Value = serde_json::from_str(&run_ok(&[
            "info",
            "--data",
            data.to_str().unwrap(),
            "--scan",
            scan,
            "--distances",
        ]))
        .unwrap();
        let n_views = d["views"].as_array().unwrap().len();
        let candidates: Vec<usize> = (0..n_views).filter(|&v| !(si == 0 && v == 2)).collect();
        let n = candidates.len() as f64;
        for &t in &candidates {
            let row: Vec<f64> = candidates
                .iter()
                .map(|&c| d["distances"][t][c].as_f64().unwrap())
                .collect();
            hits += 1.0 / n;
            mrr += (1..=candidates.len()).map(|k| 1.0 / k as f64).sum::<f64>() / n;
            close += row.iter().filter(|&&x| x < 3.0).count() as f64 / n;
            error += row.iter().sum::<f64>() / n;
            queries_n += 1;
        }
    }
    assert_eq!(queries_n, evaluable);
    let q = queries_n as f64;
    let r = &doc["random"];
    assert_eq!(r["n"], evaluable);
    for (key, want) in [
        ("hits_at_1", hits / q),
        ("mrr", mrr / q),
        ("close", close / q),
        ("error_m", error / q),
    ] {
        let got = r[key].as_f64().unwrap();
        assert!(
            (got - want).abs() < 1e-4,
            "random {key}: {got} vs analytic {want}"
        );
    }
    // Per scan breakdown covers the three scans.
    assert_eq!(doc["per_scan"].as_object().unwrap().len(), 3);
}

#[test]
fn choices_protocol_is_deterministic_and_per_query_records_are_complete() {
    let dir = tempdir();
    let (idx, queries, evaluable) = setup(dir.path());
    let a = eval(&idx, &queries, &["--protocol", "choices:5", "--seed", "7"]);
    let b = eval(&idx, &queries, &["--protocol", "choices:5", "--seed", "7"]);
    assert_eq!(a, b, "same seed, same result");
    assert_eq!(a["protocol"], "choices:5");
    assert!(
        (a["random"]["hits_at_1"].as_f64().unwrap() - 0.2).abs() < 1e-9,
        "5 candidates everywhere"
    );
    let c = eval(&idx, &queries, &["--protocol", "choices:5", "--seed", "8"]);
    assert_ne!(
        a["random"], c["random"],
        "another seed draws other candidates"
    );

    let per_query = dir.path().join("pq.jsonl");
    eval(
        &idx,
        &queries,
        &[
            "--rerank",
            "none",
            "--rerank",
            "smooth:2",
            "--per-query",
            per_query.to_str().unwrap(),
        ],
    );
    let lines: Vec<Value> = std::fs::read_to_string(&per_query)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2 * evaluable);
    for l in &lines {
        let rank = l["rank"].as_u64().unwrap();
        assert!(rank >= 1);
        assert_eq!(rank == 1, l["guess"] == l["target"]);
        assert!(l["top"].as_array().unwrap().len() <= 5);
        assert!(l["same_room"].is_null());
        if l["guess"] == l["target"] {
            assert_eq!(l["distance"].as_f64(), Some(0.0));
        }
        for key in [
            "id",
            "scan",
            "target",
            "mode",
            "guess",
            "rank",
            "distance",
            "same_room",
            "top",
        ] {
            assert!(l.get(key).is_some(), "{key}");
        }
    }
    let table = run_ok(&[
        "eval",
        "--index",
        &idx,
        "--queries",
        &queries,
        "--markdown",
        "-q",
    ]);
    assert!(
        table.contains("| random |") && table.contains("| expected-distance |"),
        "{table}"
    );
}

#[test]
fn synthetic_queries_with_the_tiny_model_random_row_including_same_room() {
    let dir = tempdir();
    let (data, idx) = one_synthetic_scan_indexed(dir.path());
    let queries = data.join("queries.jsonl");
    let lines = std::fs::read_to_string(&queries)
        .unwrap()
        .lines()
        .filter(|l| !l.trim().is_empty())
        .count();
    let doc = eval(idx.to_str().unwrap(), queries.to_str().unwrap(), &[]);
    assert_eq!(doc["queries"], lines);
    assert_eq!(doc["skipped"], 0);
    assert_eq!(doc["modes"]["none"]["n"], lines, "every query evaluated");
    // Analytic random row from the dataset itself: regions from the .house file.
    let dataset = vlloc::dataset::Dataset::open(&data).unwrap();
    let qs = vlloc::dataset::queries::read_queries(&queries).unwrap();
    let (mut hits, mut same, mut same_n, mut mrr) = (0.0, 0.0, 0usize, 0.0);
    for q in &qs {
        let scan = dataset.load_scan(&q.scan).unwrap();
        let t = scan.view_index(&q.view).unwrap();
        let n = scan.views.len() as f64;
        hits += 1.0 / n;
        mrr += (1..=scan.views.len()).map(|k| 1.0 / k as f64).sum::<f64>() / n;
        if let Some(r) = scan.views[t].region {
            same += scan.views.iter().filter(|v| v.region == Some(r)).count() as f64 / n;
            same_n += 1;
        }
    }
    let r = &doc["random"];
    let q = qs.len() as f64;
    assert!((r["hits_at_1"].as_f64().unwrap() - hits / q).abs() < 1e-9);
    assert!((r["mrr"].as_f64().unwrap() - mrr / q).abs() < 1e-9);
    assert!(same_n > 0, "synthetic buildings have rooms");
    assert_eq!(r["same_room_n"], same_n);
    assert!((r["same_room"].as_f64().unwrap() - same / same_n as f64).abs() < 1e-9);
}

/// Issue 15: a dialogue query is evaluated on the fused posterior of its turns, and a long
/// description is split, not cut, the way `vlloc locate` reads them: each target's rank in
/// eval equals its rank in `locate --top 0 --json` with the same turns.
#[test]
fn dialogues_and_long_descriptions_are_ranked_as_locate_ranks_them() {
    let dir = tempdir();
    let data = image_dataset(&dir.path().join("data"), &SMALL_SCANS[..1], 6);
    let idx = dir.path().join("index");
    let (d, i) = (data.to_str().unwrap(), idx.to_str().unwrap());
    index_tiny(d, i);
    let scan = SMALL_SCANS[0];
    let dataset = vlloc::dataset::Dataset::open(&data).unwrap();
    let views = dataset.load_scan(scan).unwrap().views;
    let long = "A long hallway with a grey carpet and white walls. ".repeat(12);
    let cases: Vec<(String, Vec<String>)> = vec![
        (
            views[1].id.clone(),
            vec!["a kitchen".into(), "there is a table".into()],
        ),
        (
            views[3].id.clone(),
            vec![
                "a bedroom".into(),
                "a lamp on the left".into(),
                "a window".into(),
            ],
        ),
        (views[5].id.clone(), vec![long.trim().to_string()]),
    ];
    let queries = dir.path().join("queries.jsonl");
    let mut text = String::new();
    for (n, (view, turns)) in cases.iter().enumerate() {
        let line = if turns.len() == 1 {
            serde_json::json!({"id": format!("q{n}"), "scan": scan, "view": view, "text": turns[0]})
        } else {
            serde_json::json!({"id": format!("q{n}"), "scan": scan, "view": view, "turns": turns, "kind": "dialogue"})
        };
        text.push_str(&format!("{line}\n"));
    }
    std::fs::write(&queries, text).unwrap();
    let per_query = dir.path().join("per-query.jsonl");
    let out = crate::util::run(&[
        "eval",
        "--index",
        i,
        "--queries",
        queries.to_str().unwrap(),
        "--json",
        "-q",
        "--rerank",
        "none",
        "--per-query",
        per_query.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        !String::from_utf8_lossy(&out.stderr).contains("were cut"),
        "the long description was split, not cut"
    );
    let records: Vec<Value> = std::fs::read_to_string(&per_query)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(records.len(), cases.len());
    for (n, (view, turns)) in cases.iter().enumerate() {
        let mut args = vec![
            "locate", "--index", i, "--scan", scan, "--top", "0", "--json",
        ];
        args.extend(turns.iter().map(String::as_str));
        let answer: Value = serde_json::from_str(&run_ok(&args)).unwrap();
        let rank = answer["results"]
            .as_array()
            .unwrap()
            .iter()
            .position(|h| h["view"] == view.as_str())
            .unwrap()
            + 1;
        let record = records.iter().find(|r| r["id"] == format!("q{n}")).unwrap();
        assert_eq!(record["rank"].as_u64(), Some(rank as u64), "query q{n}");
    }
    let answer: Value = serde_json::from_str(&run_ok(&[
        "locate",
        "--index",
        i,
        "--scan",
        scan,
        "--json",
        long.trim(),
    ]))
    .unwrap();
    assert!(
        answer["turns"].as_array().unwrap().len() > 1,
        "the long text has parts"
    );
}

/// A WAY/LED episode: the Locator speaks first, so `observer` lands at entries 1, 3, 5, ...
fn way_episode(id: Value, scan: &str, view: &str, observer: &[&str]) -> Value {
    let mut dialog = Vec::new();
    for (n, said) in observer.iter().enumerate() {
        dialog.push(Value::from(if n == 0 {
            "Hi! Where are you? What do you see?".to_string()
        } else {
            format!("ok, and what else? ({n})")
        }));
        dialog.push(Value::from(*said));
    }
    dialog.push("Got it, I think I know where you are.".into());
    serde_json::json!({
        "episodeId": id,
        "socketId": "f00d",
        "scanName": scan,
        "dialogArray": dialog,
        "finalLocation": {"viewPoint": view, "floor": 0, "pixel_coord": [10, 20]},
        "navPath": [view],
        "detailedNavPath": [[view]],
    })
}

/// Issue 15: `vlloc eval --format way` reads a hand-made `{split}_data.json` in the LED
/// format into dialogue queries of the Observer's messages, skips what the index lacks,
/// and reports the LED metrics consistent with its own per-query distances; room accuracy
/// beside same room; each kind apart when a query file mixes them.
#[test]
fn way_data_files_are_evaluated_as_dialogues_with_the_led_metrics() {
    let dir = tempdir();
    let (data, idx) = one_synthetic_scan_indexed(dir.path());
    let i = idx.to_str().unwrap();
    let dataset = vlloc::dataset::Dataset::open(&data).unwrap();
    let scan_id = dataset.scan_ids().unwrap()[0].clone();
    let scan = dataset.load_scan(&scan_id).unwrap();
    let turns: [&[&str]; 5] = [
        &["I'm in a kitchen", "there is a table on my left"],
        &["a bedroom with a bed", "   ", "a lamp and a window"],
        &["a hallway"],
        &[
            "a bathroom with a mirror",
            "a towel",
            "a plant in the corner",
        ],
        &["a living room with a sofa", "a television in front of me"],
    ];
    let mut episodes: Vec<Value> = turns
        .iter()
        .enumerate()
        .map(|(n, said)| {
            let view = &scan.views[(3 * n) % scan.views.len()].id;
            let id = if n == 2 {
                Value::from(4217)
            } else {
                Value::from(format!("ep-{n}"))
            };
            way_episode(id, &scan_id, view, said)
        })
        .collect();
    // A scan the index does not have: skipped, not an error.
    episodes.push(way_episode(
        "ep-elsewhere".into(),
        "zsNo4HB9uLZ",
        "1a2b3c4d5e6f708192a3b4c5d6e7f809",
        &["a garage"],
    ));
    let way_file = dir.path().join("valUnseen_data.json");
    std::fs::write(&way_file, serde_json::to_string_pretty(&episodes).unwrap()).unwrap();
    let per_query = dir.path().join("per-query.jsonl");
    let doc: Value = serde_json::from_str(&run_ok(&[
        "eval",
        "--index",
        i,
        "--queries",
        way_file.to_str().unwrap(),
        "--format",
        "way",
        "--json",
        "-q",
        "--rerank",
        "none",
        "--rerank",
        "expected-distance",
        "--per-query",
        per_query.to_str().unwrap(),
    ]))
    .unwrap();
    assert_eq!(doc["format"], "way");
    assert_eq!(doc["queries"], 6);
    assert_eq!(doc["skipped"], 1);
    assert_eq!(doc["skipped_by_reason"]["unknown_scan"], 1);
    assert_eq!(doc["empty_turns_dropped"], 1, "the blank Observer message");
    assert_eq!(doc["within_m"], serde_json::json!([0.0, 3.0, 5.0, 10.0]));
    let kinds = doc["per_kind"].as_object().unwrap();
    assert_eq!(kinds.keys().collect::<Vec<_>>(), ["dialogue"]);
    assert_eq!(kinds["dialogue"]["none"]["n"], 5);
    assert_eq!(kinds["dialogue"]["none"], doc["modes"]["none"]);
    let records: Vec<Value> = std::fs::read_to_string(&per_query)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(records.len(), 2 * 5);
    for mode in ["none", "expected-distance"] {
        let m = &doc["modes"][mode];
        assert_eq!(m["n"], 5, "{mode}");
        let mine: Vec<&Value> = records.iter().filter(|r| r["mode"] == mode).collect();
        assert_eq!(mine.len(), 5);
        let distances: Vec<Option<f64>> = mine.iter().map(|r| r["distance"].as_f64()).collect();
        for (key, k) in [
            ("within_0m", 0.0),
            ("within_3m", 3.0),
            ("within_5m", 5.0),
            ("within_10m", 10.0),
        ] {
            let within = distances
                .iter()
                .filter(|d| d.is_some_and(|d| d <= k))
                .count() as f64
                / 5.0;
            let got = m[key].as_f64().unwrap();
            assert!(
                (got - within).abs() < 1e-9,
                "{mode} {key}: {got} vs {within}"
            );
        }
        let hits = mine.iter().filter(|r| r["guess"] == r["target"]).count() as f64 / 5.0;
        assert!((m["within_0m"].as_f64().unwrap() - hits).abs() < 1e-9);
        let mut finite: Vec<f64> = distances.iter().flatten().copied().collect();
        finite.sort_by(f64::total_cmp);
        let mean = finite.iter().sum::<f64>() / finite.len() as f64;
        let median = if finite.len() % 2 == 1 {
            finite[finite.len() / 2]
        } else {
            (finite[finite.len() / 2 - 1] + finite[finite.len() / 2]) / 2.0
        };
        assert!(
            (m["error_m"].as_f64().unwrap() - mean).abs() < 1e-4,
            "{mode}"
        );
        assert!(
            (m["median_error_m"].as_f64().unwrap() - median).abs() < 1e-4,
            "{mode}"
        );
        // Room accuracy from the records' room hits, over targets with a region.
        let rooms: Vec<bool> = mine
            .iter()
            .filter_map(|r| r["room_hit"].as_bool())
            .collect();
        assert_eq!(m["room_n"], rooms.len());
        assert_eq!(m["room_n"], m["same_room_n"]);
        if !rooms.is_empty() {
            let acc = rooms.iter().filter(|&&h| h).count() as f64 / rooms.len() as f64;
            assert!((m["room_accuracy"].as_f64().unwrap() - acc).abs() < 1e-9);
        }
        assert!(mine.iter().all(|r| r["kind"] == "dialogue"));
    }
    // Room accuracy comes from the probabilities: the same under every rerank mode.
    assert_eq!(
        doc["modes"]["none"]["room_accuracy"],
        doc["modes"]["expected-distance"]["room_accuracy"]
    );
    assert!(
        doc["random"]["room_n"].as_u64().unwrap() > 0,
        "synthetic rooms"
    );
    assert_eq!(doc["random"]["room_accuracy"], doc["random"]["same_room"]);
    // The turns are the Observer's messages (the blank one left out): the episode's rank is
    // the rank `locate` gives those turns.
    let record = records
        .iter()
        .find(|r| r["id"] == "ep-1" && r["mode"] == "none")
        .unwrap();
    let answer: Value = serde_json::from_str(&run_ok(&[
        "locate",
        "--index",
        i,
        "--scan",
        &scan_id,
        "--top",
        "0",
        "--json",
        "a bedroom with a bed",
        "a lamp and a window",
    ]))
    .unwrap();
    let rank = answer["results"]
        .as_array()
        .unwrap()
        .iter()
        .position(|h| h["view"] == record["target"])
        .unwrap()
        + 1;
    assert_eq!(record["rank"].as_u64(), Some(rank as u64));
    // The numeric episodeId is its decimal text.
    assert!(records.iter().any(|r| r["id"] == "4217"));

    // The tables: the WAY/LED block in text, its columns in Markdown.
    let table = run_ok(&[
        "eval",
        "--index",
        i,
        "--queries",
        way_file.to_str().unwrap(),
        "--format",
        "way",
        "-q",
    ]);
    assert!(
        table.contains("WAY/LED") && table.contains("acc@3m %"),
        "{table}"
    );
    assert!(table.contains("room@1 %"), "{table}");
    assert!(table.contains("1 empty Observer message"), "{table}");
    assert!(
        !table.contains("dialogue queries"),
        "one kind: no per-kind tables"
    );
    // A query file mixing kinds: each kind apart, in the table and the JSON.
    let mixed = dir.path().join("mixed.jsonl");
    let v = |n: usize| scan.views[n % scan.views.len()].id.clone();
    std::fs::write(
        &mixed,
        [
            serde_json::json!({"id": "s1", "scan": scan_id, "view": v(0), "text": "a kitchen"}),
            serde_json::json!({"id": "s2", "scan": scan_id, "view": v(1), "text": "a bedroom"}),
            serde_json::json!({"id": "d1", "scan": scan_id, "view": v(2), "turns": ["a hallway", "a door"]}),
            serde_json::json!({"id": "n1", "scan": scan_id, "view": v(3), "kind": "negation", "text": "a bathroom, there is no bed"}),
        ]
        .iter()
        .map(|l| format!("{l}\n"))
        .collect::<String>(),
    )
    .unwrap();
    let doc = eval(i, mixed.to_str().unwrap(), &["--rerank", "none"]);
    assert_eq!(doc["format"], "jsonl");
    let kinds = doc["per_kind"].as_object().unwrap();
    assert_eq!(kinds["single"]["none"]["n"], 2);
    assert_eq!(kinds["dialogue"]["none"]["n"], 1);
    assert_eq!(kinds["negation"]["none"]["n"], 1);
    assert_eq!(kinds["negation"]["random"]["n"], 1);
    let table = run_ok(&[
        "eval",
        "--index",
        i,
        "--queries",
        mixed.to_str().unwrap(),
        "--markdown",
        "-q",
    ]);
    for heading in [
        "### single queries",
        "### dialogue queries",
        "### negation queries",
    ] {
        assert!(table.contains(heading), "{heading}:\n{table}");
    }
    assert!(table.contains("| acc@10m % |"), "{table}");
}

/// A damaged WAY/LED file is an error (exit 2) naming the file and the problem, before any
/// index or model is opened; so is a query file given the wrong `--format`.
#[test]
fn way_damaged_files_are_errors_naming_the_file() {
    let dir = tempdir();
    let idx = dir.path().join("no-index");
    let i = idx.to_str().unwrap();
    let good = way_episode("e1".into(), "gZ6f7yhEvPG", "abc", &["a kitchen"]);
    let cases: Vec<(&str, String, &str)> = vec![
        ("cut_data.json", "[{\"episodeId\": \"e1\", \"scanN".into(), "JSON"),
        (
            "test_data.json",
            serde_json::json!([{"episodeId": "t", "scanName": "gZ6f7yhEvPG", "dialogArray": ["hi", "a room"]}]).to_string(),
            "finalLocation",
        ),
        (
            "dup_data.json",
            serde_json::to_string(&[good.clone(), good.clone()]).unwrap(),
            "duplicate episodeId",
        ),
        (
            "queries.jsonl",
            r#"{"id": "q", "scan": "gZ6f7yhEvPG", "view": "abc", "text": "a room"}"#.into(),
            "",
        ),
        (
            "long_data.json",
            serde_json::to_string(&[way_episode(
                "e2".into(),
                "gZ6f7yhEvPG",
                "abc",
                &(0..33).map(|_| "a room").collect::<Vec<_>>(),
            )])
            .unwrap(),
            "over the limit",
        ),
    ];
    for (name, text, problem) in cases {
        let path = dir.path().join(name);
        std::fs::write(&path, text).unwrap();
        let stderr = run_err(&[
            "eval",
            "--index",
            i,
            "--queries",
            path.to_str().unwrap(),
            "--format",
            "way",
            "-q",
        ]);
        assert!(stderr.contains(path.to_str().unwrap()), "{name}: {stderr}");
        assert!(stderr.contains(problem), "{name}: {stderr}");
    }
    let stderr = run_err(&[
        "eval",
        "--index",
        i,
        "--queries",
        "x.json",
        "--format",
        "csv",
    ]);
    assert!(
        stderr.contains("jsonl") && stderr.contains("way"),
        "{stderr}"
    );
}

/// One synthetic building (seed 3, 256 px wide) under `dir/synth`, indexed with the tiny
/// model under `dir/index`: (data, index).
fn one_synthetic_scan_indexed(dir: &Path) -> (PathBuf, PathBuf) {
    let data = dir.join("synth");
    run_ok(&[
        "synth",
        "--out",
        data.to_str().unwrap(),
        "--scans",
        "1",
        "--seed",
        "3",
        "--width",
        "256",
    ]);
    let idx = dir.join("index");
    index_tiny(data.to_str().unwrap(), idx.to_str().unwrap());
    (data, idx)
}
