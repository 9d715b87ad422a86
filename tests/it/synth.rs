//! `vlloc synth`: its output reads back through the ordinary dataset readers, it is
//! byte-for-byte deterministic per seed, both panorama formats agree, `--graph-from` keeps a
//! real graph exactly, and bad input fails cleanly.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use vlloc::dataset::Dataset;
use vlloc::dataset::connectivity::read_connectivity;
use vlloc::dataset::house::read_house;
use vlloc::dataset::panorama::{Lookup, Panorama, find_panorama};
use vlloc::dataset::queries::read_queries;

use crate::util::{mp3d_dir, run_err, run_ok, tempdir};

fn synth(out: &Path, extra: &[&str]) -> String {
    let mut args = vec!["synth", "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    run_ok(&args)
}

/// Every file under `root`, relative path -> bytes.
fn tree(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(root, root, &mut out);
    out
}

#[test]
fn output_reads_back_through_the_dataset_readers() {
    let dir = tempdir();
    let out = dir.path().join("d");
    let printed = synth(
        &out,
        &[
            "--seed", "3", "--scans", "2", "--width", "128", "--rooms", "10", "--levels", "2",
        ],
    );
    assert!(printed.contains("wrote 2 scans"), "{printed}");
    let ds = Dataset::open(&out).unwrap();
    let ids = ds.scan_ids().unwrap();
    let listed: Vec<String> = std::fs::read_to_string(out.join("connectivity/scans.txt"))
        .unwrap()
        .lines()
        .map(String::from)
        .collect();
    let mut sorted = listed.clone();
    sorted.sort();
    assert_eq!(ids, sorted);
    let queries = read_queries(&out.join("queries.jsonl")).unwrap();
    for id in &ids {
        assert!(
            id.len() == 11 && id.chars().all(|c| c.is_ascii_alphanumeric()),
            "{id}"
        );
        let scan = ds.load_scan(id).unwrap();
        assert!(scan.views.len() >= 15, "{id}: {} views", scan.views.len());
        assert_eq!(
            vlloc::graph::components(scan.views.len(), &scan.edges),
            1,
            "{id}: graph not connected"
        );
        assert!(scan.regions.len() >= 8);
        assert!(
            scan.views.iter().all(|v| v.region.is_some()),
            "every view has a room"
        );
        assert!(scan.views.iter().all(|v| {
            v.id.len() == 32
                && v.id
                    .chars()
                    .all(|c| c.is_ascii_hexdigit() && !c.is_ascii_uppercase())
        }));
        for e in &scan.edges {
            assert!(
                e.length > 0.3 && e.length < 6.0,
                "{id}: edge of {} m",
                e.length
            );
        }
        // Two levels, joined by stairs.
        let house = read_house(
            &out.join(id)
                .join("house_segmentations")
                .join(format!("{id}.house")),
        )
        .unwrap();
        assert_eq!(house.levels.len(), 2);
        assert!(house.regions.iter().any(|r| r.code == 's'));
        // The raw records: poses as this generator writes them, heights near 1.5 m.
        let records = read_connectivity(&ds.connectivity_path(id)).unwrap();
        assert!(
            records.iter().any(|r| !r.included),
            "one excluded duplicate"
        );
        for r in &records {
            assert_eq!(&r.pose[12..], &[0.0, 0.0, 0.0, 1.0]);
            assert_eq!(
                [r.pose[2], r.pose[6], r.pose[10]],
                [0.0, 1.0, 0.0],
                "looks along +y"
            );
            let h = r.height.unwrap();
            assert!((1.4..1.6).contains(&h), "{h}");
            for (j, (&u, &v)) in r.unobstructed.iter().zip(&r.visible).enumerate() {
                assert!(!u || v, "visible is a superset of unobstructed ({j})");
            }
        }
        // Every record has its panorama, 2:1 at the requested width.
        let scan_dir = ds.scan_dir(id).unwrap();
        for r in &records {
            match find_panorama(&scan_dir, &r.image_id).unwrap() {
                Lookup::Found(Panorama::Equirect(p)) => {
                    let img = image::open(&p).unwrap();
                    assert_eq!((img.width(), img.height()), (128, 64));
                }
                other => panic!("{}: {other:?}", r.image_id),
            }
        }
        // One or more descriptions per included view, none for excluded ones.
        for v in &scan.views {
            let n = queries
                .iter()
                .filter(|q| q.scan == *id && q.view == v.id)
                .count();
            assert!(n >= 1, "view {} has no description", v.id);
        }
        for r in records.iter().filter(|r| !r.included) {
            assert!(!queries.iter().any(|q| q.view == r.image_id));
        }
    }
    assert!(
        queries
            .iter()
            .all(|q| !q.text().is_empty() && ids.contains(&q.scan))
    );
    // One facts line per described view, naming views of the dataset.
    let facts = vlloc::dataset::facts::read_facts(&out.join("facts.jsonl")).unwrap();
    let mut described: Vec<(&str, &str)> = queries
        .iter()
        .map(|q| (q.scan.as_str(), q.view.as_str()))
        .collect();
    described.dedup();
    assert_eq!(facts.len(), described.len());
    assert!(
        facts
            .iter()
            .all(|f| described.contains(&(&f.scan, &f.view)))
    );
    // The same data through `vlloc info`.
    let info = run_ok(&["info", "--data", out.to_str().unwrap()]);
    assert!(info.contains(&ids[0]), "{info}");
}

#[test]
fn same_seed_same_bytes_other_seed_other_bytes() {
    let dir = tempdir();
    let (a, b, c) = (
        dir.path().join("a"),
        dir.path().join("b"),
        dir.path().join("c"),
    );
    // Conversation queries and facts.jsonl are part of what must repeat.
    let args = [
        "--seed",
        "11",
        "--width",
        "64",
        "--rooms",
        "6",
        "--dialogues-per-view",
        "1",
        "--negations-per-view",
        "1",
    ];
    synth(&a, &args);
    synth(&b, &args);
    let (ta, tb) = (tree(&a), tree(&b));
    assert!(ta.len() > 10);
    assert!(ta.contains_key(Path::new("facts.jsonl")));
    let q = String::from_utf8(ta[Path::new("queries.jsonl")].clone()).unwrap();
    assert!(q.contains("\"kind\":\"dialogue\"") && q.contains("\"kind\":\"negation\""));
    assert_eq!(ta.keys().collect::<Vec<_>>(), tb.keys().collect::<Vec<_>>());
    for (k, v) in &ta {
        assert!(
            tb[k] == *v,
            "{} differs between two runs with the same seed",
            k.display()
        );
    }
    synth(&c, &["--seed", "12", "--width", "64", "--rooms", "6"]);
    assert_ne!(ta, tree(&c), "another seed gives another building");
    // Scan 0 of a seed does not depend on how many scans are asked for.
    let d = dir.path().join("d");
    synth(
        &d,
        &[
            "--seed", "11", "--width", "64", "--rooms", "6", "--scans", "2",
        ],
    );
    let first = std::fs::read_to_string(a.join("connectivity/scans.txt")).unwrap();
    let id = first.trim();
    let name = format!("connectivity/{id}_connectivity.json");
    assert_eq!(
        std::fs::read(a.join(&name)).unwrap(),
        std::fs::read(d.join(&name)).unwrap()
    );
}

/// Mean absolute difference (0..255) between two same-size RGB images.
fn mean_diff(a: &image::RgbImage, b: &image::RgbImage) -> f64 {
    let s: u64 = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(&x, &y)| (x as i64 - y as i64).unsigned_abs())
        .sum();
    s as f64 / a.as_raw().len() as f64
}

#[test]
fn skybox_and_equirect_show_the_same_scene() {
    let dir = tempdir();
    let (e, s) = (dir.path().join("e"), dir.path().join("s"));
    synth(&e, &["--seed", "4", "--rooms", "3", "--width", "256"]);
    synth(
        &s,
        &[
            "--seed",
            "4",
            "--rooms",
            "3",
            "--format",
            "skybox",
            "--face-size",
            "96",
        ],
    );
    let ds = Dataset::open(&s).unwrap();
    let id = ds.scan_ids().unwrap().remove(0);
    let scan = ds.load_scan(&id).unwrap();
    let equirect = |id_: &str, view: &str| {
        image::open(
            e.join(id_)
                .join("matterport_stitched_images")
                .join(format!("{view}.jpg")),
        )
        .unwrap()
        .to_rgb8()
    };
    let (mut own, mut other) = (0.0, 0.0);
    let n = scan.views.len();
    for (i, v) in scan.views.iter().enumerate() {
        let Lookup::Found(Panorama::Skybox(faces)) =
            find_panorama(&ds.scan_dir(&id).unwrap(), &v.id).unwrap()
        else {
            panic!("{}: no skybox", v.id)
        };
        let faces: [image::RgbImage; 6] = std::array::from_fn(|k| {
            let f = image::open(&faces[k]).unwrap().to_rgb8();
            assert_eq!(f.dimensions(), (96, 96));
            f
        });
        let stitched = vlloc::projection::equirect_from_skybox(&faces, 128);
        let d = mean_diff(&stitched, &equirect(&id, &v.id));
        assert!(
            d < 12.0,
            "{}: stitched skybox differs from the equirect by {d:.1}",
            v.id
        );
        own += d;
        other += mean_diff(&stitched, &equirect(&id, &scan.views[(i + 1) % n].id));
    }
    // The comparison can tell views apart: another view's panorama is much further off.
    assert!(other > 2.0 * own, "own {own:.1} vs other {other:.1}");
}

#[test]
fn graph_from_keeps_the_real_graph() {
    let dir = tempdir();
    let out = dir.path().join("g");
    let real = mp3d_dir().join("connectivity/gZ6f7yhEvPG_connectivity.json");
    synth(
        &out,
        &[
            "--graph-from",
            real.to_str().unwrap(),
            "--width",
            "64",
            "--seed",
            "2",
        ],
    );
    let ds = Dataset::open(&out).unwrap();
    assert_eq!(ds.scan_ids().unwrap(), vec!["gZ6f7yhEvPG".to_string()]);
    let ours = read_connectivity(&ds.connectivity_path("gZ6f7yhEvPG")).unwrap();
    let theirs = read_connectivity(&real).unwrap();
    assert_eq!(ours, theirs, "records written back unchanged");
    assert!(
        std::fs::read(ds.connectivity_path("gZ6f7yhEvPG")).unwrap()
            == std::fs::read(&real).unwrap(),
        "byte for byte, even"
    );
    let scan = ds.load_scan("gZ6f7yhEvPG").unwrap();
    assert_eq!(scan.edges.len(), 14);
    assert!(scan.views.iter().all(|v| v.region.is_some()));
    for r in &theirs {
        assert!(matches!(
            find_panorama(&ds.scan_dir("gZ6f7yhEvPG").unwrap(), &r.image_id).unwrap(),
            Lookup::Found(_)
        ));
    }
    let queries = read_queries(&out.join("queries.jsonl")).unwrap();
    assert_eq!(queries.len(), 2 * 8);
    // A bigger real building, with excluded views and several levels.
    let big = dir.path().join("b");
    let real = mp3d_dir().join("connectivity/17DRP5sb8fy_connectivity.json");
    synth(
        &big,
        &["--graph-from", real.to_str().unwrap(), "--width", "32"],
    );
    let scan = Dataset::open(&big)
        .unwrap()
        .load_scan("17DRP5sb8fy")
        .unwrap();
    assert_eq!(
        read_connectivity(
            &Dataset::open(&big)
                .unwrap()
                .connectivity_path("17DRP5sb8fy")
        )
        .unwrap(),
        read_connectivity(&real).unwrap()
    );
    assert!(scan.regions.len() >= 4);
}

#[test]
fn bad_input_fails_cleanly() {
    let dir = tempdir();
    let out = dir.path().join("o");
    let o = out.to_str().unwrap();
    let err = run_err(&[
        "synth",
        "--out",
        o,
        "--graph-from",
        "/nonexistent/x_connectivity.json",
    ]);
    assert!(err.contains("/nonexistent/x_connectivity.json"), "{err}");
    assert!(!out.exists(), "nothing written for a bad input");
    let bad = dir.path().join("bad_connectivity.json");
    std::fs::write(&bad, "[{\"image_id\": 3}]").unwrap();
    let err = run_err(&["synth", "--out", o, "--graph-from", bad.to_str().unwrap()]);
    assert!(err.contains("bad_connectivity.json"), "{err}");
    let file = dir.path().join("file");
    std::fs::write(&file, "x").unwrap();
    let err = run_err(&["synth", "--out", file.to_str().unwrap()]);
    assert!(err.contains("not a directory"), "{err}");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("keep"), "x").unwrap();
    let err = run_err(&["synth", "--out", o, "--width", "32", "--rooms", "2"]);
    assert!(err.contains("--force"), "{err}");
    run_ok(&[
        "synth", "--out", o, "--width", "32", "--rooms", "2", "--force",
    ]);
    assert!(out.join("keep").exists());
    let err = run_err(&["synth", "--out", o, "--width", "7", "--force"]);
    assert!(err.contains("--width"), "{err}");
    let err = run_err(&["synth", "--out", o, "--levels", "3", "--force"]);
    assert!(err.contains("--levels"), "{err}");
}

/// The indexer reads panoramas with `crate::projection`; every pixel must look the way
/// that module says it does.
#[test]
fn pixel_directions_match_the_projection_module() {
    use vlloc_synth::{V3, equirect_dir, skybox_dir};
    let close = |a: V3, b: [f64; 3]| {
        let n = (b[0] * b[0] + b[1] * b[1] + b[2] * b[2]).sqrt();
        (a.x as f64 - b[0] / n).abs() < 1e-5
            && (a.y as f64 - b[1] / n).abs() < 1e-5
            && (a.z as f64 - b[2] / n).abs() < 1e-5
    };
    let (w, h) = (64, 32);
    for v in 0..h {
        for u in 0..w {
            let p = vlloc::projection::equirect_dir(u as f64, v as f64, w as u32, h as u32);
            assert!(close(equirect_dir(u, v, w, h), p), "equirect pixel {u},{v}");
        }
    }
    let n = 16;
    for face in 0..6 {
        for j in 0..n {
            for i in 0..n {
                let p = vlloc::projection::face_pixel_dir(face, i as u32, j as u32, n as u32);
                assert!(
                    close(skybox_dir(face, i, j, n), p),
                    "face {face} pixel {i},{j}"
                );
            }
        }
    }
}
