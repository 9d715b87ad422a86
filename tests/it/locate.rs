//! `vlloc locate` against a brute-force reference computed from `vlloc embed` vectors, the
//! SVG map, cross-scan search and clear errors.
use std::path::Path;

use serde::Deserialize;
use vlloc::wire::LocateJson;

use crate::util::{SMALL_SCANS, image_dataset, index_tiny, run_err, run_ok, tempdir, tiny_model};

#[derive(Deserialize)]
struct EmbedLine {
    #[serde(default)]
    image: Option<String>,
    embedding: Vec<f32>,
}

fn build(dir: &Path) -> (String, String) {
    let data = image_dataset(&dir.join("data"), &SMALL_SCANS, 3);
    let idx = dir.join("index");
    index_tiny(data.to_str().unwrap(), idx.to_str().unwrap());
    (
        data.to_str().unwrap().to_string(),
        idx.to_str().unwrap().to_string(),
    )
}

fn locate(idx: &str, args: &[&str]) -> LocateJson {
    let mut all = vec!["locate", "--index", idx, "--json"];
    all.extend_from_slice(args);
    serde_json::from_str(&run_ok(&all)).unwrap()
}

#[test]
fn ranked_list_and_probabilities_equal_a_brute_force_reference() {
    let dir = tempdir();
    let (data, idx) = build(dir.path());
    let scan = SMALL_SCANS[2];
    let text = "a small kitchen with a red table, two chairs and a window";
    let got = locate(&idx, &["--scan", scan, "--top", "0", text]);
    assert_eq!(
        (got.scan.as_deref(), got.text.as_str(), got.rerank.as_str()),
        (Some(scan), text, "none")
    );

    // Reference: embed the text and every panorama of the scan, then cosine, softmax, sort.
    let dataset = vlloc::dataset::Dataset::open(Path::new(&data)).unwrap();
    let s = dataset.load_scan(scan).unwrap();
    let m = tiny_model();
    let mut args = vec![
        "embed".to_string(),
        "--model".into(),
        m.to_str().unwrap().into(),
        "--json".into(),
        "--text".into(),
        text.into(),
    ];
    let images: Vec<String> = s
        .views
        .iter()
        .map(|v| format!("{data}/{scan}/matterport_stitched_images/{}.jpg", v.id))
        .collect();
    for i in &images {
        args.push("--image".into());
        args.push(i.clone());
    }
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let lines: Vec<EmbedLine> = run_ok(&args)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let q = &lines[0].embedding;
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(m.join("config.json")).unwrap()).unwrap();
    let scale = config["logit_scale"].as_f64().unwrap();
    let scores: Vec<f64> = lines[1..]
        .iter()
        .map(|l| {
            assert!(l.image.is_some());
            l.embedding
                .iter()
                .zip(q)
                .map(|(a, b)| (*a as f64) * (*b as f64))
                .sum()
        })
        .collect();
    let max = scores.iter().cloned().fold(f64::MIN, f64::max);
    let z: f64 = scores.iter().map(|s| ((s - max) * scale).exp()).sum();
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    assert_eq!(got.results.len(), s.views.len());
    for (r, (hit, &v)) in got.results.iter().zip(&order).enumerate() {
        assert_eq!(hit.rank, r + 1);
        assert_eq!(hit.view, s.views[v].id, "rank {}", r + 1);
        assert!(
            (hit.score as f64 - scores[v]).abs() < 1e-5,
            "score {} vs {}",
            hit.score,
            scores[v]
        );
        let p = ((scores[v] - max) * scale).exp() / z;
        assert!(
            (hit.probability as f64 - p).abs() < 1e-5,
            "probability {} vs {p}",
            hit.probability
        );
        assert_eq!(hit.position, s.views[v].position);
        assert!(hit.region.is_none() && hit.scan.is_none());
    }
    let sum: f32 = got.results.iter().map(|h| h.probability).sum();
    assert!((sum - 1.0).abs() < 1e-4);
    // --top caps the list, default 5.
    assert_eq!(locate(&idx, &["--scan", scan, text]).results.len(), 5);
    assert_eq!(
        locate(&idx, &["--scan", scan, "--top", "3", text])
            .results
            .len(),
        3
    );
}

#[test]
fn rerank_modes_and_cross_scan_search() {
    let dir = tempdir();
    let (_data, idx) = build(dir.path());
    let scan = SMALL_SCANS[1];
    let text = "a hallway with a plant";
    let plain = locate(&idx, &["--scan", scan, "--top", "0", text]);
    for mode in ["expected-distance", "within:3", "smooth:2"] {
        let r = locate(
            &idx,
            &["--scan", scan, "--top", "0", "--rerank", mode, text],
        );
        assert_eq!(r.rerank, mode);
        assert_eq!(r.results.len(), plain.results.len());
        let mut a: Vec<_> = r.results.iter().map(|h| h.view.clone()).collect();
        let mut b: Vec<_> = plain.results.iter().map(|h| h.view.clone()).collect();
        a.sort();
        b.sort();
        assert_eq!(a, b, "{mode} ranks the same views");
    }
    let all = locate(&idx, &["--top", "0", text]);
    assert_eq!(all.scan, None);
    assert_eq!(all.results.len(), 31);
    assert!(all.results.iter().all(|h| h.scan.is_some()));
    assert!(all.results.windows(2).all(|w| w[0].score >= w[1].score));
    let sum: f32 = all.results.iter().map(|h| h.probability).sum();
    assert!(
        (sum - 1.0).abs() < 1e-4,
        "cross-scan probabilities sum to {sum}"
    );
    // More results than views is every view, not a buffer of that size (it used to abort).
    for scan_args in [&[][..], &["--scan", scan][..]] {
        let mut args = scan_args.to_vec();
        args.extend(["--top", "100000000000", text]);
        let huge = locate(&idx, &args);
        let every = if scan_args.is_empty() {
            31
        } else {
            plain.results.len()
        };
        assert_eq!(huge.results.len(), every, "{args:?}");
    }
    // At a low temperature most probabilities underflow to the same 0: the ranking is still
    // the scores' (it used to fall back to view order), and temperatures where the softmax
    // stops meaning anything are refused.
    let cold = locate(
        &idx,
        &["--scan", scan, "--top", "0", "--temperature", "0.001", text],
    );
    assert!(cold.results.iter().filter(|h| h.probability == 0.0).count() > 1);
    assert!(cold.results.windows(2).all(|w| w[0].score >= w[1].score));
    for t in ["1e-9", "1e10", "0", "-1", "NaN"] {
        let t = format!("--temperature={t}");
        let e = run_err(&["locate", "--index", &idx, "--scan", scan, &t, text]);
        assert!(e.contains("temperature must be from"), "{t}: {e}");
    }
    for empty in ["", "  \t "] {
        let e = run_err(&["locate", "--index", &idx, "--scan", scan, empty]);
        assert!(e.contains("the description is empty"), "{e}");
    }
    let e = run_err(&["locate", "--index", &idx, "--rerank", "within:3", text]);
    assert!(e.contains("needs --scan"), "{e}");
    let e = run_err(&["locate", "--index", &idx, "--scan", "NOPE", text]);
    assert!(e.contains("scan NOPE is not in the index"), "{e}");
    let e = run_err(&[
        "locate",
        "--index",
        &idx,
        "--scan",
        scan,
        "--rerank",
        "within:-1",
        text,
    ]);
    assert!(e.contains("within"), "{e}");
    let e = run_err(&[
        "locate",
        "--index",
        dir.path().join("nothing").to_str().unwrap(),
        text,
    ]);
    assert!(e.contains("not a vlloc index"), "{e}");
    // A damaged vector file is an error naming it, never a silently different ranking: flip
    // the sign bits of one row of the scan's segment (the header and its CRC untouched).
    let vec = std::fs::read_dir(Path::new(&idx).join("vectors"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.file_name().unwrap().to_string_lossy().starts_with(scan))
        .expect("the scan's segment");
    let mut bytes = std::fs::read(&vec).unwrap();
    let dim = 48;
    for value in bytes[128 + 2 * dim * 4..128 + 3 * dim * 4].chunks_mut(4) {
        value[3] ^= 0x80;
    }
    std::fs::write(&vec, &bytes).unwrap();
    for args in [&["--scan", scan][..], &[][..]] {
        let mut all = vec!["locate", "--index", &idx];
        all.extend(args);
        all.push(text);
        let e = run_err(&all);
        let name = vec.file_name().unwrap().to_string_lossy().into_owned();
        assert!(e.contains(&name) && e.contains("checksum"), "{args:?}: {e}");
    }
}

#[test]
fn the_map_is_valid_svg_with_one_circle_per_view() {
    let dir = tempdir();
    let (_data, idx) = build(dir.path());
    let scan = SMALL_SCANS[0];
    let map = dir.path().join("map.svg");
    let target = "80929af5cf234ae38ac3a2a4e60e4342";
    let out = run_ok(&[
        "locate",
        "--index",
        &idx,
        "--scan",
        scan,
        "--map",
        map.to_str().unwrap(),
        "--target",
        target,
        "a bedroom & a <lamp>",
    ]);
    assert!(out.contains(&format!("target {target}: rank")), "{out}");
    let svg = std::fs::read_to_string(&map).unwrap();
    let doc = roxmltree::Document::parse(&svg).expect("well-formed SVG");
    let root = doc.root_element();
    assert_eq!(root.tag_name().name(), "svg");
    let circles = doc
        .descendants()
        .filter(|n| n.has_tag_name("circle"))
        .count();
    assert_eq!(circles, 8, "one circle per view");
    let stars = doc
        .descendants()
        .filter(|n| n.has_tag_name("polygon"))
        .count();
    assert_eq!(stars, 1, "the target is starred");
    let lines = doc.descendants().filter(|n| n.has_tag_name("line")).count();
    assert!(lines >= 14, "14 edges plus the scale bar, got {lines}");
    assert!(svg.contains("a bedroom &amp; a &lt;lamp&gt;"));
}

/// Cosines of each text with every view of `scan`, from `vlloc embed` (text k, view v), and
/// the model's logit scale.
fn reference_scores(data: &str, scan: &str, texts: &[&str]) -> (Vec<Vec<f64>>, f64) {
    let dataset = vlloc::dataset::Dataset::open(Path::new(data)).unwrap();
    let s = dataset.load_scan(scan).unwrap();
    let m = tiny_model();
    let mut args: Vec<String> = vec!["embed".into(), "--model".into(), m.to_str().unwrap().into()];
    args.push("--json".into());
    for t in texts {
        args.extend(["--text".to_string(), t.to_string()]);
    }
    for v in &s.views {
        args.push("--image".into());
        args.push(format!(
            "{data}/{scan}/matterport_stitched_images/{}.jpg",
            v.id
        ));
    }
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let lines: Vec<EmbedLine> = run_ok(&args)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let (text_lines, image_lines) = lines.split_at(texts.len());
    let scores = text_lines
        .iter()
        .map(|t| {
            image_lines
                .iter()
                .map(|i| {
                    assert!(i.image.is_some());
                    i.embedding
                        .iter()
                        .zip(&t.embedding)
                        .map(|(a, b)| (*a as f64) * (*b as f64))
                        .sum()
                })
                .collect()
        })
        .collect();
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(m.join("config.json")).unwrap()).unwrap();
    (scores, config["logit_scale"].as_f64().unwrap())
}

fn softmax(scores: &[f64], scale: f64) -> Vec<f64> {
    let max = scores.iter().cloned().fold(f64::MIN, f64::max);
    let e: Vec<f64> = scores.iter().map(|s| ((s - max) * scale).exp()).collect();
    let z: f64 = e.iter().sum();
    e.iter().map(|x| x / z).collect()
}

fn probability_of(doc: &LocateJson, view: &str) -> f64 {
    doc.results
        .iter()
        .find(|h| h.view == view)
        .map(|h| h.probability as f64)
        .unwrap()
}

#[test]
fn turns_fuse_into_the_product_of_per_turn_softmaxes() {
    let dir = tempdir();
    let (data, idx) = build(dir.path());
    let scan = SMALL_SCANS[2];
    let turns = [
        "I'm in a kitchen",
        "there is a red table on my left",
        "and a window",
    ];
    let mut args = vec!["--scan", scan, "--top", "0"];
    args.extend(turns);
    let got = locate(&idx, &args);

    let (scores, scale) = reference_scores(&data, scan, &turns);
    let per_turn: Vec<Vec<f64>> = scores.iter().map(|s| softmax(s, scale)).collect();
    let product: Vec<f64> = (0..scores[0].len())
        .map(|v| per_turn.iter().map(|p| p[v]).product())
        .collect();
    let z: f64 = product.iter().sum();
    let fused: Vec<f64> = product.iter().map(|p| p / z).collect();
    let dataset = vlloc::dataset::Dataset::open(Path::new(&data)).unwrap();
    let s = dataset.load_scan(scan).unwrap();
    let mut order: Vec<usize> = (0..fused.len()).collect();
    order.sort_by(|&a, &b| fused[b].total_cmp(&fused[a]).then(a.cmp(&b)));
    assert_eq!(got.text, turns.join("\n"));
    assert_eq!(got.results.len(), s.views.len());
    for (hit, &v) in got.results.iter().zip(&order) {
        assert_eq!(hit.view, s.views[v].id);
        assert!(
            (hit.probability as f64 - fused[v]).abs() < 1e-5,
            "{}: {} vs {}",
            hit.view,
            hit.probability,
            fused[v]
        );
        let mean = scores.iter().map(|t| t[v]).sum::<f64>() / 3.0;
        assert!((hit.score as f64 - mean).abs() < 1e-5);
    }
    // Each turn is reported with its own top view and token count.
    assert_eq!(got.turns.len(), 3);
    for (k, t) in got.turns.iter().enumerate() {
        let best = (0..scores[k].len())
            .max_by(|&a, &b| scores[k][a].total_cmp(&scores[k][b]).then(b.cmp(&a)))
            .unwrap();
        assert_eq!(t.text, turns[k]);
        assert_eq!(
            (t.part_of, t.split.as_str(), t.truncated),
            (k, "whole", false)
        );
        assert!(t.tokens > 2 && t.tokens < 20, "{}", t.tokens);
        assert_eq!(t.top_view.as_deref(), Some(s.views[best].id.as_str()));
    }

    // One turn is exactly the single-description answer, and a turns file is the same
    // query as the arguments (empty lines skipped, CRLF accepted).
    let single = locate(&idx, &["--scan", scan, "--top", "0", turns[0]]);
    let file = dir.path().join("one.txt");
    std::fs::write(&file, format!("\n{}\r\n\n", turns[0])).unwrap();
    let from_file = locate(
        &idx,
        &[
            "--scan",
            scan,
            "--top",
            "0",
            "--turns",
            file.to_str().unwrap(),
        ],
    );
    assert_eq!(single, from_file);
    let reference = softmax(&scores[0], scale);
    for h in &single.results {
        let v = s.view_index(&h.view).unwrap();
        assert!((h.probability as f64 - reference[v]).abs() < 1e-5);
    }
    let file3 = dir.path().join("three.txt");
    std::fs::write(&file3, turns.join("\n\n")).unwrap();
    let mut args = vec![
        "--scan",
        scan,
        "--top",
        "0",
        "--turns",
        file3.to_str().unwrap(),
    ];
    assert_eq!(locate(&idx, &args), got);

    // Every rerank mode ranks the fused posterior: its order is the library's rerank of the
    // fused probabilities over the scan's graph distances.
    let distances = vlloc::graph::DistMatrix::shortest_paths(s.views.len(), &s.edges);
    let fused_f32: Vec<f32> = (0..s.views.len())
        .map(|v| probability_of(&got, &s.views[v].id) as f32)
        .collect();
    for mode in ["expected-distance", "within:3", "smooth:2"] {
        args = vec!["--scan", scan, "--top", "0", "--rerank", mode];
        args.extend(turns);
        let r = locate(&idx, &args);
        let want = vlloc::rerank::rerank(&fused_f32, &distances, &mode.parse().unwrap()).unwrap();
        let got_order: Vec<&str> = r.results.iter().map(|h| h.view.as_str()).collect();
        let want_order: Vec<&str> = want.order.iter().map(|&v| s.views[v].id.as_str()).collect();
        assert_eq!(got_order, want_order, "{mode}");
        for h in &r.results {
            assert!((h.probability as f64 - probability_of(&got, &h.view)).abs() < 1e-7);
        }
        // Without regions every view is its own room: the top room is the fused top view.
        assert_eq!(r.rooms[0].best_view, got.results[0].view, "{mode}");
    }

    // Across scans the turns are fused over every view of the index: restricted to one scan
    // and renormalised, it is that scan's fused posterior.
    let mut args = vec!["--top", "0"];
    args.extend(turns);
    let all = locate(&idx, &args);
    assert_eq!(all.results.len(), 31);
    let sum: f64 = all.results.iter().map(|h| h.probability as f64).sum();
    assert!((sum - 1.0).abs() < 1e-4, "{sum}");
    let in_scan: Vec<_> = all
        .results
        .iter()
        .filter(|h| h.scan.as_deref() == Some(scan))
        .collect();
    let mass: f64 = in_scan.iter().map(|h| h.probability as f64).sum();
    for h in &in_scan {
        let v = s.view_index(&h.view).unwrap();
        assert!((h.probability as f64 / mass - fused[v]).abs() < 1e-5);
    }
    assert!(
        all.turns
            .iter()
            .all(|t| t.top_scan.is_some() && t.top_view.is_some())
    );
    assert_eq!(all.turns[0].top_scan, single_top_scan(&idx, turns[0]));
    let e = run_err(&["locate", "--index", &idx, "--scan", scan, turns[0], " "]);
    assert!(e.contains("turn 2 of 2 is empty"), "{e}");
}

fn single_top_scan(idx: &str, text: &str) -> Option<String> {
    locate(idx, &["--top", "1", text]).results[0].scan.clone()
}

#[test]
fn a_long_description_is_split_into_parts_not_cut() {
    let dir = tempdir();
    let (_data, idx) = build(dir.path());
    let scan = SMALL_SCANS[0];
    let sentence = "I am standing in a long bright hallway with white walls and a wooden floor";
    let text = [sentence; 8].join(". ");
    let out = crate::util::run(&["locate", "--index", &idx, "--json", "--scan", scan, &text]);
    assert!(out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("warning"), "{stderr}");
    let doc: LocateJson = serde_json::from_slice(&out.stdout).unwrap();
    assert!(doc.turns.len() >= 2, "{:?}", doc.turns);
    assert!(
        doc.turns
            .iter()
            .all(|t| t.part_of == 0 && t.split == "sentences")
    );
    assert!(doc.turns.iter().all(|t| t.tokens <= 77 && !t.truncated));
    let words: Vec<&str> = doc
        .turns
        .iter()
        .flat_map(|t| t.text.split_whitespace())
        .collect();
    assert_eq!(
        words,
        text.split_whitespace().collect::<Vec<_>>(),
        "every word, in order"
    );
    // The parts are fused as turns of their own: the same answer as passing them as turns.
    let mut args = vec!["--scan", scan];
    args.extend(doc.turns.iter().map(|t| t.text.as_str()));
    assert_eq!(locate(&idx, &args).results, doc.results);
    // One clause longer than the context is still cut, and only that is warned about.
    let clause = ["wall"; 90].join(" ");
    let out = crate::util::run(&["locate", "--index", &idx, "--json", "--scan", scan, &clause]);
    assert!(out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    let doc: LocateJson = serde_json::from_slice(&out.stdout).unwrap();
    assert!(doc.turns.iter().all(|t| t.split == "words"));
    assert!(
        stderr.contains("warning") || doc.turns.iter().all(|t| !t.truncated),
        "{stderr}"
    );
}

#[test]
fn turns_files_with_bad_lines_are_clear_errors() {
    let dir = tempdir();
    let (_data, idx) = build(dir.path());
    let file = dir.path().join("turns.txt");
    let f = file.to_str().unwrap();
    std::fs::write(&file, b"a kitchen\n\xff\xfe a bed\n").unwrap();
    let e = run_err(&["locate", "--index", &idx, "--turns", f]);
    assert!(
        e.contains("turns.txt") && e.contains("line 2") && e.contains("UTF-8"),
        "{e}"
    );
    std::fs::write(&file, "a kitchen\n   \na bed\n").unwrap();
    let e = run_err(&["locate", "--index", &idx, "--turns", f]);
    assert!(e.contains("line 2") && e.contains("whitespace"), "{e}");
    std::fs::write(&file, "\n\n").unwrap();
    let e = run_err(&["locate", "--index", &idx, "--turns", f]);
    assert!(e.contains("no turns"), "{e}");
    std::fs::write(&file, "a bed\n".repeat(33)).unwrap();
    let e = run_err(&["locate", "--index", &idx, "--turns", f]);
    assert!(e.contains("more than 32 turns"), "{e}");
    let missing = dir.path().join("missing.txt");
    let e = run_err(&[
        "locate",
        "--index",
        &idx,
        "--turns",
        missing.to_str().unwrap(),
    ]);
    assert!(
        e.contains("missing.txt") && e.contains("cannot open"),
        "{e}"
    );
    let e = run_err(&["locate", "--index", &idx]);
    assert!(e.contains("TURN") || e.contains("required"), "{e}");
}

/// The scan of [`build`]'s first scan with a `.house` file: views 0-3 a bathroom on level 0,
/// 4-6 a bathroom on level 1, view 7 without a region.
fn build_with_rooms(dir: &Path) -> (String, String) {
    let data = image_dataset(&dir.join("data"), &SMALL_SCANS[..1], 3);
    let scan = SMALL_SCANS[0];
    let conn = vlloc::dataset::connectivity::read_connectivity(
        &data.join(format!("connectivity/{scan}_connectivity.json")),
    )
    .unwrap();
    let mut house = String::from(
        "ASCII 1.1\nH - - 0 8 0 0 0 0 0 2 0 2 0 0 0 0 0 -9 -9 -1 9 9 6 0 0 0 0 0\n\
         L 0 1 - 0 0 0 -9 -9 -1 9 9 3 0 0 0 0 0\nL 1 1 - 0 0 3 -9 -9 2 9 9 6 0 0 0 0 0\n\
         R 0 0 0 0 a 0 0 0.01 -9 -9 0.01 0 9 2.6 2.59 0 0 0 0\n\
         R 1 1 0 0 a 0 0 3.01 0 -9 3.01 9 9 5.6 2.59 0 0 0 0\n",
    );
    for (i, record) in conn.iter().enumerate() {
        let region = match i {
            0..=3 => 0,
            4..=6 => 1,
            _ => -1,
        };
        house.push_str(&format!(
            "P {} {i} {region} 0 0 0 1.5 0 0 0 0 0\n",
            record.image_id
        ));
    }
    let seg = data.join(scan).join("house_segmentations");
    std::fs::create_dir_all(&seg).unwrap();
    std::fs::write(seg.join(format!("{scan}.house")), house).unwrap();
    let idx = dir.join("index");
    index_tiny(data.to_str().unwrap(), idx.to_str().unwrap());
    (
        data.to_str().unwrap().to_string(),
        idx.to_str().unwrap().to_string(),
    )
}

#[test]
fn rooms_sum_their_views_and_name_their_ambiguity() {
    let dir = tempdir();
    let (_data, idx) = build_with_rooms(dir.path());
    let scan = SMALL_SCANS[0];
    let turns = ["a small bathroom", "with a sink and a mirror"];
    for temperature in ["1", "1e6", "0.001"] {
        let mut args = vec!["--scan", scan, "--top", "0", "--temperature", temperature];
        args.extend(turns);
        let doc = locate(&idx, &args);
        assert_eq!(doc.rooms.len(), 3, "two regions and a view of its own");
        let mut total = 0.0;
        for room in &doc.rooms {
            let views: Vec<_> = doc
                .results
                .iter()
                .filter(|h| {
                    let i = view_position(&h.view);
                    match room.level {
                        Some(0) => i < 4,
                        Some(1) => (4..7).contains(&i),
                        _ => h.view == room.best_view,
                    }
                })
                .collect();
            let sum: f64 = views.iter().map(|h| h.probability as f64).sum();
            assert!((room.probability - sum).abs() < 1e-6, "{room:?}: {sum}");
            assert_eq!(
                views[0].view, room.best_view,
                "the best-ranked view of the room"
            );
            total += room.probability;
        }
        assert!((total - 1.0).abs() < 1e-4);
        assert!(
            doc.rooms
                .windows(2)
                .all(|w| w[0].probability >= w[1].probability)
        );
        let named: Vec<_> = doc
            .rooms
            .iter()
            .map(|r| (r.room_type.as_deref(), r.level))
            .collect();
        assert!(named.contains(&(Some("bathroom"), Some(0))));
        assert!(named.contains(&(Some("bathroom"), Some(1))));
        assert!(named.contains(&(None, None)));
        assert_eq!(
            doc.ambiguous,
            doc.rooms[1].probability >= 0.5 * doc.rooms[0].probability
        );
        let mut table = vec![
            "locate",
            "--index",
            &idx,
            "--scan",
            scan,
            "--temperature",
            temperature,
        ];
        table.extend(turns);
        let out = run_ok(&table);
        if doc.ambiguous {
            assert!(out.contains("bathrooms match: level"), "{out}");
        } else {
            assert!(out.contains("room: "), "{out}");
        }
        if temperature == "1e6" {
            // Uniform: mass follows the view counts, 4/8 and 3/8, an ambiguous answer.
            assert!(doc.ambiguous);
            assert!((doc.rooms[0].probability - 0.5).abs() < 1e-3);
            assert!(
                out.contains("2 bathrooms match: level 0 bathroom 0.50, level 1 bathroom 0.3"),
                "{out}"
            );
        }
    }
    // The map shades the two regions by mass.
    let map = dir.path().join("map.svg");
    let mut args = vec![
        "locate",
        "--index",
        &idx,
        "--scan",
        scan,
        "--map",
        map.to_str().unwrap(),
    ];
    args.extend(turns);
    run_ok(&args);
    let svg = std::fs::read_to_string(&map).unwrap();
    roxmltree::Document::parse(&svg).expect("well-formed SVG");
    assert_eq!(svg.matches("room probability").count(), 2, "{svg}");
}

/// A view's position in [`build_with_rooms`]'s connectivity file (what its room follows).
fn view_position(view: &str) -> usize {
    let conn = vlloc::dataset::connectivity::read_connectivity(
        &crate::util::mp3d_dir()
            .join("connectivity")
            .join(format!("{}_connectivity.json", SMALL_SCANS[0])),
    )
    .unwrap();
    conn.iter().position(|r| r.image_id == view).unwrap()
}

/// A locator keeping a text cache (serve's, the warm process's) answers exactly as one that
/// encodes every time, and a turn it has seen costs no encode.
#[test]
fn a_text_cache_changes_no_answer_and_encodes_each_text_once() {
    use std::sync::Arc;
    use vlloc::locate::{LocateRequest, Locator};
    use vlloc::model::text_cache::TextCache;

    let dir = tempdir();
    let (_, idx) = build(dir.path());
    let scan = SMALL_SCANS[0].to_string();
    let plain = Locator::open(Path::new(&idx), None, Some(&tiny_model()), 1).unwrap();
    let cached = plain.with_text_cache(Arc::new(TextCache::new(16)));
    let ask = |locator: &Locator, turns: &[&str]| {
        let mut request = LocateRequest::new(turns[0]);
        request.turns = turns.iter().map(|t| t.to_string()).collect();
        request.scan = Some(scan.clone());
        request.top = 0;
        locator.locate(&request).unwrap().probabilities
    };
    let first = [
        "a kitchen with a red kettle",
        "there is a window on my left",
    ];
    let later = ["a kitchen with a red kettle", "a wooden table by the wall"];
    let expected = [ask(&plain, &first), ask(&plain, &later)];
    assert_eq!(ask(&cached, &first), expected[0]);
    assert_eq!(ask(&cached, &first), expected[0]);
    assert_eq!(ask(&cached, &later), expected[1]);
    let stats = cached.text_cache_stats().unwrap();
    // Three distinct texts encoded once each; the repeated query and the shared turn hit.
    assert_eq!((stats.entries, stats.misses, stats.hits), (3, 3, 3));
    assert!(plain.text_cache_stats().is_none());
}
