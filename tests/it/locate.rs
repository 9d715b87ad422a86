//! `vlloc locate` against a brute-force reference computed from `vlloc embed` vectors, the
//! SVG map, cross-scan search and clear errors.
use std::path::Path;

use serde::Deserialize;
use vlloc::wire::LocateJson;

use crate::util::{SMALL_SCANS, image_dataset, run_err, run_ok, tempdir, tiny_model};

#[derive(Deserialize)]
struct EmbedLine {
    #[serde(default)]
    image: Option<String>,
    embedding: Vec<f32>,
}

fn build(dir: &Path) -> (String, String) {
    let data = image_dataset(&dir.join("data"), &SMALL_SCANS, 3);
    let idx = dir.join("index");
    let m = tiny_model();
    run_ok(&[
        "index",
        "--data",
        data.to_str().unwrap(),
        "--all",
        "--model",
        m.to_str().unwrap(),
        "--index",
        idx.to_str().unwrap(),
        "-q",
    ]);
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
