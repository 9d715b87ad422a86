//! `locate --approx` and the HNSW graph built at index time: approx against exact on the
//! small real scans with the tiny CLIP, recall@10 on a 10,000-view synthetic store, old
//! graphs removed, a missing graph falling back to exact search, a killed build.
use std::collections::HashSet;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Instant;

use vlloc::search::hnsw::{self, HnswIndex, HnswParams};
use vlloc::search::{Pooling, ScanHit, search_all_scans};
use vlloc::store::index_dir::IndexReader;
use vlloc::store::synthetic;
use vlloc::wire::LocateJson;

use crate::util::{
    SMALL_SCANS, image_dataset, index_args, run, run_err, run_ok, tempdir, tiny_model, vlloc,
};

fn index(data: &Path, idx: &Path, extra: &[&str]) {
    let m = tiny_model();
    run_ok(&index_args(data, idx, &m, extra));
}

/// `locate --json`, returning the answer and stderr.
fn locate(idx: &Path, args: &[&str]) -> (LocateJson, String) {
    let mut all = vec!["locate", "--index", idx.to_str().unwrap(), "--json"];
    all.extend_from_slice(args);
    let out = run(&all);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "vlloc {all:?}: {stderr}");
    (serde_json::from_slice(&out.stdout).unwrap(), stderr)
}

/// The entries of `DIR/hnsw/`, sorted.
fn graphs(idx: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(idx.join(hnsw::HNSW_DIR))
        .map(|rd| {
            rd.map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    names.sort();
    names
}

fn assert_same(exact: &LocateJson, approx: &LocateJson) {
    assert_eq!(exact.results.len(), approx.results.len());
    for (e, a) in exact.results.iter().zip(&approx.results) {
        assert_eq!(
            (e.rank, &e.scan, &e.view, &e.region, e.position),
            (a.rank, &a.scan, &a.view, &a.region, a.position)
        );
        assert_eq!(e.score, a.score, "scores are exact under --approx");
        assert!(
            (e.probability - a.probability).abs() < 1e-5,
            "{} vs {}",
            e.probability,
            a.probability
        );
    }
}

const TEXT: &str = "a bathroom with a mirror and a towel";

#[test]
fn approx_equals_exact_on_the_small_scans_and_with_crops() {
    let dir = tempdir();
    let data = image_dataset(&dir.path().join("data"), &SMALL_SCANS, 5);
    for (name, extra) in [
        ("pano", &[][..]),
        ("crops", &["--view-mode", "crops:4"][..]),
    ] {
        let idx = dir.path().join(name);
        index(&data, &idx, extra);
        assert_eq!(graphs(&idx), vec!["g1"], "{name}");
        let g1 = hnsw::generation_dir(&idx, 1);
        assert!(g1.join(hnsw::MANIFEST_FILE).is_file());
        // 31 views (124 rows with crops) are fewer than ef_search's reach: the graph
        // returns every view, and approx must equal exact to the bit.
        let (exact, _) = locate(&idx, &["--top", "5", TEXT]);
        let (approx, stderr) = locate(&idx, &["--top", "5", "--approx", TEXT]);
        assert!(!stderr.contains("warning"), "{name}: {stderr}");
        assert_eq!(approx.scan, None);
        assert_same(&exact, &approx);
        // --top 0 asks for every view: exact, probabilities sum to 1.
        let (all, _) = locate(&idx, &["--top", "0", "--approx", TEXT]);
        assert_eq!(all.results.len(), 31);
        let sum: f32 = all.results.iter().map(|h| h.probability).sum();
        assert!((sum - 1.0).abs() < 1e-4, "{sum}");
        // A narrow search through the library: scores still exact, views a subset.
        let snap = IndexReader::open(&idx).unwrap().snapshot(None).unwrap();
        let graph = hnsw::open_for(&idx, &snap).unwrap();
        assert_eq!(
            (graph.generation(), graph.rows()),
            (1, if name == "crops" { 124 } else { 31 })
        );
        let q = snap.scans[SMALL_SCANS[0]].vectors.row(0);
        let (exact, _) = search_all_scans(&snap, &q, 31, Pooling::Max, 100.0);
        let (narrow, _) =
            hnsw::search_all_scans_approx_ef(&snap, &graph, &q, 3, Pooling::Max, 100.0, 4).unwrap();
        assert_eq!(narrow.len(), 3);
        for hit in &narrow {
            let reference = exact
                .iter()
                .find(|e| (&e.scan, e.view) == (&hit.scan, hit.view))
                .unwrap();
            assert_eq!(reference.score, hit.score);
        }
        assert_eq!(narrow[0], exact[0], "{name}: a stored row finds itself");
        let plain = graph.search(&q, 5);
        assert_eq!(
            (plain[0].scan.as_str(), plain[0].view),
            (exact[0].scan.as_str(), exact[0].view)
        );
    }
    let e = run_err(&[
        "locate",
        "--index",
        dir.path().join("pano").to_str().unwrap(),
        "--scan",
        SMALL_SCANS[0],
        "--approx",
        TEXT,
    ]);
    assert!(e.contains("--approx") && e.contains("--scan"), "{e}");
}

#[test]
fn only_the_live_graph_is_kept_an_unchanged_rerun_links_it_and_a_missing_one_falls_back() {
    let dir = tempdir();
    let v1 = image_dataset(&dir.path().join("v1"), &SMALL_SCANS, 1);
    let v2 = image_dataset(&dir.path().join("v2"), &SMALL_SCANS, 2);
    let idx = dir.path().join("index");
    index(&v1, &idx, &[]);
    assert_eq!(graphs(&idx), vec!["g1"]);
    index(&v2, &idx, &[]);
    assert_eq!(
        graphs(&idx),
        vec!["g2"],
        "the old generation's graph is removed"
    );
    let data_file = |g: i64| hnsw::generation_dir(&idx, g).join("graph.hnsw.data");
    let before = std::fs::read(data_file(2)).unwrap();
    // Nothing changed: the new generation's graph is the previous one's files.
    index(&v2, &idx, &[]);
    assert_eq!(graphs(&idx), vec!["g3"]);
    assert_eq!(std::fs::read(data_file(3)).unwrap(), before);
    let (exact, _) = locate(&idx, &["--top", "5", TEXT]);
    // The graph disappears (a crash before it was written, or by hand): exact, one warning.
    std::fs::remove_dir_all(hnsw::generation_dir(&idx, 3)).unwrap();
    let (approx, stderr) = locate(&idx, &["--top", "5", "--approx", TEXT]);
    assert_same(&exact, &approx);
    let warnings: Vec<&str> = stderr.lines().filter(|l| l.contains("warning")).collect();
    assert_eq!(warnings.len(), 1, "{stderr}");
    assert!(
        warnings[0].contains("no HNSW graph for generation 3") && warnings[0].contains("exactly"),
        "{stderr}"
    );
    // A damaged graph is refused the same way, naming the file.
    index(&v2, &idx, &[]);
    assert_eq!(graphs(&idx), vec!["g4"], "the next run builds it");
    let data = data_file(4);
    let mut bytes = std::fs::read(&data).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&data, &bytes).unwrap();
    let (approx, stderr) = locate(&idx, &["--top", "5", "--approx", TEXT]);
    assert_same(&exact, &approx);
    assert!(
        stderr.contains("graph.hnsw.data") && stderr.contains("corrupt HNSW graph"),
        "{stderr}"
    );
    // The next run notices and rebuilds it instead of keeping the damaged one.
    index(&v2, &idx, &[]);
    let snap = IndexReader::open(&idx).unwrap().snapshot(None).unwrap();
    assert_eq!(snap.generation, 5);
    hnsw::open_for(&idx, &snap).unwrap();
    assert_eq!(graphs(&idx), vec!["g5"]);
}

/// Runs the indexer until it reaches `failpoint`, then SIGKILLs it.
fn index_killed_at(data: &Path, idx: &Path, failpoint: &str) {
    let m: PathBuf = tiny_model();
    let mut child = vlloc()
        .args(index_args(data, idx, &m, &[]))
        .env("VLLOC_FAILPOINT", failpoint)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let reached = BufReader::new(stderr)
        .lines()
        .any(|l| l.is_ok_and(|l| l.contains("failpoint") && l.contains("reached")));
    assert!(reached, "the indexer never reached failpoint {failpoint}");
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
}

#[test]
fn a_build_killed_before_the_rename_leaves_a_usable_index_and_the_next_run_builds_it() {
    let dir = tempdir();
    let data = image_dataset(&dir.path().join("data"), &SMALL_SCANS, 1);
    let idx = dir.path().join("index");
    index_killed_at(&data, &idx, "hnsw-written");
    let left = graphs(&idx);
    assert!(
        left.len() == 1 && left[0].starts_with(".g1.tmp-"),
        "only the unfinished graph: {left:?}"
    );
    let (exact, _) = locate(&idx, &["--top", "3", TEXT]);
    let (approx, stderr) = locate(&idx, &["--top", "3", "--approx", TEXT]);
    assert_same(&exact, &approx);
    assert!(
        stderr.contains("no HNSW graph for generation 1"),
        "{stderr}"
    );
    // Killed after the commit, before even starting the graph: same story.
    index_killed_at(&data, &idx, "after-commit");
    let (_, stderr) = locate(&idx, &["--top", "3", "--approx", TEXT]);
    assert!(
        stderr.contains("no HNSW graph for generation 2"),
        "{stderr}"
    );
    index(&data, &idx, &[]);
    assert_eq!(graphs(&idx), vec!["g3"], "leftovers removed, graph built");
    let (approx, stderr) = locate(&idx, &["--top", "3", "--approx", TEXT]);
    assert!(!stderr.contains("warning"), "{stderr}");
    assert_same(&exact, &approx);
}

#[test]
fn recall_at_10_on_a_10000_view_synthetic_store() {
    let dir = tempdir();
    let spec = synthetic::Spec {
        dim: 32,
        ..synthetic::Spec::default()
    };
    let t = Instant::now();
    synthetic::write_store(dir.path(), &spec).unwrap();
    eprintln!("store written in {:.1} s", t.elapsed().as_secs_f64());
    // The default ef_construction (200) takes minutes in a debug build; the defaults are
    // measured in release by `measure` below. The rest is as `vlloc index` builds it.
    let params = HnswParams {
        ef_construction: 64,
        ..HnswParams::default()
    };
    let report = hnsw::build_for_live(dir.path(), &params).unwrap();
    eprintln!("graph built in {:.1} s", report.seconds);
    assert_eq!((report.rows, report.action), (10_000, "built"));
    let snap = IndexReader::open(dir.path())
        .unwrap()
        .snapshot(None)
        .unwrap();
    let graph = hnsw::open_for(dir.path(), &snap).unwrap();
    let queries = synthetic::queries(&snap, 100, 1.0, 3);
    let recalls: Vec<f64> = queries
        .iter()
        .map(|q| {
            let (exact, _) = search_all_scans(&snap, q, 10, Pooling::Max, 100.0);
            let (approx, log_norm) =
                hnsw::search_all_scans_approx(&snap, &graph, q, 10, Pooling::Max, 100.0).unwrap();
            let (_, exact_norm) = search_all_scans(&snap, q, 0, Pooling::Max, 100.0);
            assert!(
                log_norm <= exact_norm + 1e-3,
                "the candidates' normaliser is a lower bound"
            );
            recall(&exact, &approx)
        })
        .collect();
    let mean = recalls.iter().sum::<f64>() / recalls.len() as f64;
    eprintln!("recall@10 over {} queries: {mean:.4}", recalls.len());
    assert!(mean >= 0.95, "recall@10 {mean}");
}

/// recall@10 of `approx` against `exact`: the share of exact top-10 views found.
fn recall(exact: &[ScanHit], approx: &[ScanHit]) -> f64 {
    let truth: HashSet<(&str, usize)> = exact.iter().map(|h| (h.scan.as_str(), h.view)).collect();
    let found = approx
        .iter()
        .filter(|h| truth.contains(&(h.scan.as_str(), h.view)))
        .count();
    found as f64 / truth.len().max(1) as f64
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// User + system CPU seconds of this process so far (Linux; 0 elsewhere).
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields 14 and 15 of proc_pid_stat(5) (utime, stime), in clock ticks of 1/100 s;
    // counted after the parenthesised command name, they are the 12th and 13th.
    let fields: Vec<&str> = stat
        .rsplit_once(')')
        .map_or(vec![], |(_, rest)| rest.split_whitespace().collect());
    let ticks: f64 = [11, 12]
        .iter()
        .filter_map(|&i| fields.get(i).and_then(|f| f.parse::<f64>().ok()))
        .sum();
    ticks / 100.0
}

/// The figures of issue 5: recall@10 and median query time, approx vs exact, and the
/// build time, on a 10,000-view synthetic store. Run with
/// `cargo test --release --test it hnsw::measure -- --ignored --nocapture`;
/// `HNSW_CONFIGS=M:EFC,..`, `HNSW_EF`, `HNSW_UNIFORM=1`, `HNSW_VIEWS`, `HNSW_ROOMS`,
/// `HNSW_QNOISE`, `HNSW_DIM` vary it. Query times: each query runs 3 times and keeps its
/// fastest (the machine is shared), then the median over 200 queries.
#[test]
#[ignore = "measurement: run in release with --ignored --nocapture"]
fn measure() {
    let dir = crate::util::tempdir();
    let defaults = synthetic::Spec::default();
    let spec = synthetic::Spec {
        uniform: std::env::var("HNSW_UNIFORM").is_ok_and(|v| v == "1"),
        scans: env_usize("HNSW_VIEWS", 10_000) / defaults.views_per_scan,
        rooms_per_scan: env_usize("HNSW_ROOMS", defaults.rooms_per_scan),
        dim: env_usize("HNSW_DIM", defaults.dim),
        ..defaults
    };
    let t = Instant::now();
    synthetic::write_store(dir.path(), &spec).unwrap();
    eprintln!("store written in {:.1} s", t.elapsed().as_secs_f64());
    let snap = IndexReader::open(dir.path())
        .unwrap()
        .snapshot(None)
        .unwrap();
    let noise = std::env::var("HNSW_QNOISE")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1.0f32);
    let queries = synthetic::queries(&snap, 200, noise, 11);
    let defaults = HnswParams::default();
    let configs = std::env::var("HNSW_CONFIGS").unwrap_or_else(|_| {
        format!(
            "{}:{}",
            defaults.max_nb_connection, defaults.ef_construction
        )
    });
    for config in configs.split(',') {
        let (m, efc) = config.split_once(':').unwrap();
        let params = HnswParams {
            max_nb_connection: m.parse().unwrap(),
            ef_construction: efc.parse().unwrap(),
            ef_search: env_usize("HNSW_EF", defaults.ef_search),
        };
        let (t, cpu) = (Instant::now(), cpu_seconds());
        let index = HnswIndex::build(&snap, &params).unwrap();
        let build_s = t.elapsed().as_secs_f64();
        let build_cpu = cpu_seconds() - cpu;
        let gdir = dir.path().join(format!("g-{m}-{efc}"));
        let t = Instant::now();
        index.save(&gdir).unwrap();
        let save_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let index = HnswIndex::load(&gdir).unwrap();
        let load_s = t.elapsed().as_secs_f64();
        println!(
            "rows {} dim {} uniform {} rooms/scan {} query noise {noise}: M {m} ef_c {efc}: build {build_s:.2} s ({build_cpu:.1} s CPU), save {save_s:.2} s, load {load_s:.3} s",
            index.rows(),
            spec.dim,
            spec.uniform,
            spec.rooms_per_scan,
        );
        let mut efs = vec![16, 32, 64, 128, 256, params.ef_search];
        efs.sort_unstable();
        efs.dedup();
        for ef in efs {
            let (mut recalls, mut t_exact, mut t_approx) = (Vec::new(), Vec::new(), Vec::new());
            for q in &queries {
                let (mut best_exact, mut best_approx) = (f64::INFINITY, f64::INFINITY);
                let mut found = (Vec::new(), Vec::new());
                for _ in 0..3 {
                    let t = Instant::now();
                    let (exact, _) = search_all_scans(&snap, q, 10, Pooling::Max, 100.0);
                    best_exact = best_exact.min(t.elapsed().as_secs_f64() * 1e3);
                    let t = Instant::now();
                    let (approx, _) = hnsw::search_all_scans_approx_ef(
                        &snap,
                        &index,
                        q,
                        10,
                        Pooling::Max,
                        100.0,
                        ef,
                    )
                    .unwrap();
                    best_approx = best_approx.min(t.elapsed().as_secs_f64() * 1e3);
                    found = (exact, approx);
                }
                t_exact.push(best_exact);
                t_approx.push(best_approx);
                recalls.push(recall(&found.0, &found.1));
            }
            let mean_recall = recalls.iter().sum::<f64>() / recalls.len() as f64;
            let below = recalls.iter().filter(|&&r| r < 0.5).count();
            println!(
                "  ef {ef:>3}: recall@10 {mean_recall:.4} ({below} of {} queries under 0.5); median query exact {:.3} ms, approx {:.3} ms",
                recalls.len(),
                median(t_exact),
                median(t_approx),
            );
        }
    }
}

fn serve(idx: &Path) -> crate::util::Served {
    crate::util::serve(&["--index", idx.to_str().unwrap()])
}

#[test]
fn serve_and_locate_server_accept_approx() {
    let dir = tempdir();
    let data = image_dataset(&dir.path().join("data"), &SMALL_SCANS, 6);
    let idx = dir.path().join("index");
    index(&data, &idx, &[]);
    let (exact, _) = locate(&idx, &["--top", "4", TEXT]);
    let server = serve(&idx);
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(std::time::Duration::from_secs(60)))
        .build()
        .into();
    let body = serde_json::json!({ "text": TEXT, "top": 4, "approx": true }).to_string();
    let mut r = agent
        .post(&format!("{}/locate", server.url))
        .header("Content-Type", "application/json")
        .send(&body)
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let answer: serde_json::Value =
        serde_json::from_str(&r.body_mut().read_to_string().unwrap()).unwrap();
    let served: LocateJson = serde_json::from_value(serde_json::json!({
        "scan": answer["scan"],
        "text": answer["text"],
        "rerank": answer["rerank"],
        "results": answer["results"],
        "turns": answer["turns"],
        "rooms": answer["rooms"],
        "ambiguous": answer["ambiguous"],
    }))
    .unwrap();
    assert_same(&exact, &served);
    let out = run_ok(&[
        "locate",
        "--index",
        idx.to_str().unwrap(),
        "--server",
        &server.url,
        "--approx",
        "--top",
        "4",
        "--json",
        TEXT,
    ]);
    let remote: LocateJson = serde_json::from_str(&out).unwrap();
    assert_same(&exact, &remote);
}

/// End to end: `vlloc locate` with and without `--approx` on a 10,000-view store recorded
/// with the tiny model's fingerprint (so the real CLI runs against it). Run with
/// `cargo test --release --test it hnsw::measure_cli -- --ignored --nocapture`.
#[test]
#[ignore = "measurement: run in release with --ignored --nocapture"]
fn measure_cli() {
    let dir = tempdir();
    let model = vlloc::model::ModelDir::open(tiny_model()).unwrap();
    let info = vlloc::store::index_dir::ModelInfo {
        name: model.name(),
        fingerprint: model.fingerprint().unwrap().to_string(),
        dim: model.dim(),
        logit_scale: model.logit_scale(),
    };
    let spec = synthetic::Spec {
        dim: info.dim,
        model: Some(info),
        ..synthetic::Spec::default()
    };
    synthetic::write_store(dir.path(), &spec).unwrap();
    let report = hnsw::build_for_live(dir.path(), &HnswParams::default()).unwrap();
    println!(
        "graph of {} rows built in {:.2} s",
        report.rows, report.seconds
    );
    let m = tiny_model();
    let idx = dir.path().to_str().unwrap();
    let texts = [
        "a kitchen with a fridge",
        "a bedroom with a lamp",
        "the stairs",
    ];
    let mut runs: Vec<(bool, f64, Vec<String>)> = Vec::new();
    for round in 0..5 {
        for approx in [false, true] {
            for text in texts {
                let mut args = vec![
                    "locate",
                    "--index",
                    idx,
                    "--model",
                    m.to_str().unwrap(),
                    "--top",
                    "10",
                    "--json",
                ];
                if approx {
                    args.push("--approx");
                }
                args.push(text);
                let t = Instant::now();
                let out = run_ok(&args);
                let wall = t.elapsed().as_secs_f64() * 1e3;
                let json: LocateJson = serde_json::from_str(&out).unwrap();
                let views = json.results.iter().map(|h| h.view.clone()).collect();
                if round > 0 {
                    runs.push((approx, wall, views));
                }
            }
        }
    }
    for approx in [false, true] {
        let walls: Vec<f64> = runs.iter().filter(|r| r.0 == approx).map(|r| r.1).collect();
        println!(
            "locate {} --top 10: median wall {:.1} ms over {} runs",
            if approx { "--approx" } else { "(exact)" },
            median(walls.clone()),
            walls.len()
        );
    }
    let exact: Vec<&Vec<String>> = runs.iter().filter(|r| !r.0).map(|r| &r.2).collect();
    let approx: Vec<&Vec<String>> = runs.iter().filter(|r| r.0).map(|r| &r.2).collect();
    let same = exact.iter().zip(&approx).filter(|(a, b)| a == b).count();
    println!("identical top-10 lists: {same} of {}", exact.len());
}
