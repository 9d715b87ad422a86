//! The `.ort` session cache (src/model/ort_cache.rs): written once, mapped after, never trusted
//! when stale or damaged, never failing a load, and bit for bit the same embeddings and
//! `locate --json` answers as without it. On copies of `tests/fixtures/tiny-clip`.
use std::path::{Path, PathBuf};

use vlloc::model::{CacheStatus, EncoderOptions, ModelDir, SessionCache};

use crate::util::{SMALL_SCANS, copy_of_tiny_model, image_dataset, tempdir, tiny_model, vlloc};

const TEXTS: [&str; 3] = [
    "a small kitchen with a red table",
    "I'm in a bathroom, the wallpaper is ugly, there's a framed photo",
    "bedroom",
];

fn options(cache: SessionCache) -> EncoderOptions {
    EncoderOptions {
        intra_threads: 2,
        cache,
        ..EncoderOptions::default()
    }
}

/// The text embeddings' bits and the image embeddings' bits, and the two cache statuses.
fn embed(model: &Path, cache: SessionCache) -> (Vec<u32>, Vec<u32>, CacheStatus, CacheStatus) {
    let m = ModelDir::open(model).unwrap();
    let t = m.text_encoder(&options(cache.clone())).unwrap();
    let (_, e) = t.encode_texts(&TEXTS).unwrap();
    let v = m.vision_encoder(&options(cache)).unwrap();
    let img = image::DynamicImage::ImageRgb8(image::RgbImage::from_fn(96, 64, |x, y| {
        image::Rgb([(x * 3) as u8, (y * 5) as u8, ((x ^ y) * 7) as u8])
    }));
    let i = v.encode_images(&[img]).unwrap();
    let bits = |d: &[f32]| d.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    (
        bits(&e.data),
        bits(&i.data),
        t.cache_status().clone(),
        v.cache_status().clone(),
    )
}

fn entries(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|r| r.flatten().map(|e| e.path()).collect())
        .unwrap_or_default();
    v.retain(|p| p.extension().is_some_and(|e| e == "ort"));
    v.sort();
    v
}

fn text_entry(dir: &Path) -> PathBuf {
    entries(dir)
        .into_iter()
        .find(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with("text_model-")
        })
        .expect("a text entry")
}

#[test]
fn model_cache_is_written_once_then_mapped_with_identical_embeddings() {
    let dir = tempdir();
    let cache = dir.path().join("cache");
    let (t0, i0, s0, _) = embed(&tiny_model(), SessionCache::Off);
    assert_eq!(s0, CacheStatus::Off);
    let (t1, i1, s1, v1) = embed(&tiny_model(), SessionCache::Dir(cache.clone()));
    assert!(
        matches!(&s1, CacheStatus::Written { replaced: None, .. }),
        "{s1:?}"
    );
    assert!(matches!(&v1, CacheStatus::Written { .. }), "{v1:?}");
    assert_eq!(
        entries(&cache).len(),
        2,
        "one entry per tower, no temp file left"
    );
    assert_eq!(std::fs::read_dir(&cache).unwrap().count(), 2);
    let (t2, i2, s2, v2) = embed(&tiny_model(), SessionCache::Dir(cache.clone()));
    assert!(
        matches!(&s2, CacheStatus::Hit(p) if *p == text_entry(&cache)),
        "{s2:?}"
    );
    assert!(matches!(&v2, CacheStatus::Hit(_)), "{v2:?}");
    assert_eq!((&t0, &i0), (&t1, &i1));
    assert_eq!(
        (&t0, &i0),
        (&t2, &i2),
        "the mapped sessions give the same bits"
    );
    let m = ModelDir::open(tiny_model()).unwrap();
    assert!(
        m.text_encoder(&options(SessionCache::Dir(cache)))
            .unwrap()
            .is_mapped()
    );
}

#[test]
fn model_cache_damaged_entries_are_rebuilt_not_trusted() {
    let dir = tempdir();
    let cache = dir.path().join("cache");
    let (t0, i0, _, _) = embed(&tiny_model(), SessionCache::Off);
    embed(&tiny_model(), SessionCache::Dir(cache.clone()));
    let entry = text_entry(&cache);
    let whole = std::fs::read(&entry).unwrap();
    let damages: Vec<(&str, Vec<u8>)> = vec![
        ("truncated", whole[..whole.len() / 2].to_vec()),
        ("truncated", whole[..whole.len() - 1].to_vec()),
        ("truncated", Vec::new()),
        ("checksum", {
            let mut w = whole.clone();
            let mid = w.len() / 2;
            w[mid] ^= 0x40;
            w
        }),
        ("trailer says", {
            let mut w = whole[..whole.len() - 64].to_vec();
            w.push(0);
            w.extend_from_slice(&whole[whole.len() - 64..]);
            w
        }),
    ];
    for (why, bytes) in damages {
        std::fs::write(&entry, &bytes).unwrap();
        let (t, i, s, _) = embed(&tiny_model(), SessionCache::Dir(cache.clone()));
        match &s {
            CacheStatus::Written {
                path,
                replaced: Some(r),
            } => {
                assert_eq!(path, &entry);
                assert!(
                    r.contains(why) && r.contains(&entry.display().to_string()),
                    "{why}: {r}"
                );
            }
            other => panic!("{why}: {other:?}"),
        }
        assert!((&t, &i) == (&t0, &i0), "{why}: answers changed");
        let (_, _, s, _) = embed(&tiny_model(), SessionCache::Dir(cache.clone()));
        assert!(matches!(s, CacheStatus::Hit(_)), "{why}: {s:?}");
    }
}

#[test]
fn model_cache_a_changed_model_is_a_new_entry_with_its_own_answers() {
    let dir = tempdir();
    let model = copy_of_tiny_model(dir.path());
    let cache = dir.path().join("cache");
    embed(&model, SessionCache::Dir(cache.clone()));
    let old = text_entry(&cache);
    // Another text tower in the same place (the int8 fixture's): another key, and the answers
    // are the new tower's, not the cached old one's.
    let int8 = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-clip-int8");
    std::fs::copy(int8.join("text_model.onnx"), model.join("text_model.onnx")).unwrap();
    let (fresh, _, _, _) = embed(&model, SessionCache::Off);
    let (t, _, s, _) = embed(&model, SessionCache::Dir(cache.clone()));
    assert!(
        matches!(&s, CacheStatus::Written { replaced: None, .. }),
        "{s:?}"
    );
    assert_eq!(t, fresh);
    let new = text_entry(&cache);
    assert_ne!(new, old);
    assert!(!old.exists(), "the stale entry of the same file is removed");
    assert_eq!(entries(&cache).len(), 2);
    let (t, _, s, _) = embed(&model, SessionCache::Dir(cache.clone()));
    assert!(matches!(s, CacheStatus::Hit(_)));
    assert_eq!(t, fresh);
}

#[test]
fn model_cache_that_cannot_be_written_never_fails_the_load() {
    let dir = tempdir();
    let (t0, i0, _, _) = embed(&tiny_model(), SessionCache::Off);
    // A regular file where the cache directory should be: nothing can be created under it.
    let blocked = dir.path().join("not-a-dir");
    std::fs::write(&blocked, b"x").unwrap();
    let (t, i, s, v) = embed(&tiny_model(), SessionCache::Dir(blocked.join("cache")));
    assert!(
        matches!(&s, CacheStatus::Unwritten(why) if why.contains("not-a-dir")),
        "{s:?}"
    );
    assert!(matches!(&v, CacheStatus::Unwritten(_)), "{v:?}");
    assert_eq!((t, i), (t0, i0));
}

#[test]
fn model_cache_auto_writes_per_user_and_never_into_the_model_directory() {
    let dir = tempdir();
    let model = copy_of_tiny_model(dir.path());
    let listing = |d: &Path| {
        let mut v: Vec<_> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        v.sort();
        v
    };
    let before = listing(&model);
    let home = dir.path().join("home");
    for _ in 0..2 {
        let out = vlloc()
            .env("XDG_CACHE_HOME", &home)
            .env_remove("VLLOC_ORT_CACHE")
            .args([
                "embed",
                "--model",
                model.to_str().unwrap(),
                "--text",
                "a bedroom",
            ])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    assert_eq!(entries(&home.join("vlloc/ort")).len(), 1);
    assert_eq!(
        listing(&model),
        before,
        "the model directory is left as it was"
    );
}

#[test]
fn model_cache_locate_json_is_byte_identical_with_and_without_it() {
    let dir = tempdir();
    let data = image_dataset(&dir.path().join("data"), &SMALL_SCANS[..2], 5);
    let model = copy_of_tiny_model(dir.path());
    let idx = dir.path().join("index");
    let cache = dir.path().join("cache");
    let run = |cache_env: &str, args: &[&str]| {
        let out = vlloc()
            .env("VLLOC_ORT_CACHE", cache_env)
            .args(args)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        out.stdout
    };
    run("off", &crate::util::index_args(&data, &idx, &model, &[]));
    for (scan, text) in [
        (Some(SMALL_SCANS[0]), "a kitchen with a red kettle"),
        (None, "I'm in a bedroom and there's a window on my left"),
    ] {
        let mut args = vec![
            "locate",
            "--index",
            idx.to_str().unwrap(),
            "--json",
            "--top",
            "0",
        ];
        if let Some(s) = scan {
            args.extend(["--scan", s]);
        }
        args.push(text);
        let off = run("off", &args);
        let written = run(cache.to_str().unwrap(), &args);
        let mapped = run(cache.to_str().unwrap(), &args);
        assert_eq!(off, written);
        assert_eq!(off, mapped, "locate --json with the mapped entry");
    }
    assert_eq!(entries(&cache).len(), 1, "locate loads only the text tower");
    assert!(
        !model.join(".vlloc-cache").exists(),
        "VLLOC_ORT_CACHE=DIR writes only there"
    );
}
