//! Image preparation speed for the indexer: a 1024x512 equirectangular JPEG panorama, drawn
//! by the crate's synthetic renderer (`vlloc synth`: rooms, wall patterns, objects, doorways;
//! quality 90), decoded and turned into CLIP input by the indexer's own code
//! (`index::prepare::prepare`, libjpeg-turbo decoding, PIL-exact bicubic resize, CLIP
//! normalisation to 3x224x224 with the preprocessor settings of `tests/fixtures/tiny-clip`,
//! the same as OpenAI CLIP's).
//!
//! - `preprocess/decode_1024x512`: decode alone (`index::prepare::decode_image`).
//! - `preprocess/resize_crop/{whole_then_crop,crop_only}`: CLIP's resize (1024x512 to 448x224,
//!   bicubic) and centre crop of the decoded panorama, as two steps (the baseline: every
//!   resized pixel, then the crop) and as `Preprocessor::resize_and_crop_rgb8` does it (only the
//!   pixels the crop keeps). Both give the same bytes (asserted here).
//! - `preprocess/prepare/{pano,squash,crops:4:90}`: decode + project + resize + normalise
//!   for each view mode (`crops:4:90` writes four 224x224 perspective crops).
//!
//! `cargo bench --bench preprocess`. Needs no model beyond the checked-in fixture.
use std::hint::black_box;
use std::path::Path;
use std::time::Duration;

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use vlloc::dataset::Dataset;
use vlloc::dataset::panorama::{Lookup, Panorama};
use vlloc::index::ViewMode;
use vlloc::index::prepare::{decode_image, prepare, read_panorama};
use vlloc::model::ModelDir;
use vlloc::model::preprocess::{Filter, center_crop, resize_rgb8};
use vlloc_synth::{SynthOptions, generate};

fn bench_preprocess(c: &mut Criterion) {
    let model =
        Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/..")).join("tests/fixtures/tiny-clip");
    let pre = ModelDir::open(&model)
        .expect("the tiny-clip fixture")
        .preprocessor();
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    let synth = SynthOptions {
        scans: 1,
        seed: 5,
        width: 1024,
        rooms: Some(4),
        levels: Some(1),
        queries_per_view: 1,
        force: true,
        ..SynthOptions::default()
    };
    generate(&synth, &data).expect("synthetic building");
    let dataset = Dataset::open(&data).expect("dataset");
    let id = dataset.scan_ids().expect("scans").remove(0);
    let scan = dataset.load_scan(&id).expect("scan");
    let pano: Panorama = dataset
        .panoramas(&scan)
        .expect("panoramas")
        .into_iter()
        .find_map(|l| match l {
            Lookup::Found(p) => Some(p),
            _ => None,
        })
        .expect("a panorama");
    let read = read_panorama(&pano).expect("read");
    let path = pano.files()[0].to_path_buf();
    let bytes = std::fs::read(&path).expect("jpeg bytes");
    let decoded = decode_image(&path, &bytes).expect("decode");
    assert_eq!((decoded.width(), decoded.height()), (1024, 512));
    let mut g = c.benchmark_group("preprocess");
    g.sample_size(20)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(4));
    g.bench_function("decode_1024x512", |b| {
        b.iter(|| decode_image(&path, black_box(&bytes)).expect("decode"))
    });
    let (w, h) = pre.resized_size(decoded.width(), decoded.height());
    let (ch, cw) = pre.output_size();
    let filter = Filter::from_pil(pre.config().resample).expect("the fixture's filter");
    let whole_then_crop = || center_crop(&resize_rgb8(&decoded, w, h, filter), cw, ch);
    assert_eq!(whole_then_crop(), pre.resize_and_crop_rgb8(&decoded));
    g.bench_function("resize_crop/whole_then_crop", |b| b.iter(whole_then_crop));
    g.bench_function("resize_crop/crop_only", |b| {
        b.iter(|| pre.resize_and_crop_rgb8(black_box(&decoded)))
    });
    for mode in ["pano", "squash", "crops:4:90"] {
        let mode: ViewMode = mode.parse().expect("view mode");
        let mut out = vec![0f32; mode.vectors_per_view() * pre.output_len()];
        g.bench_function(BenchmarkId::new("prepare", mode.to_string()), |b| {
            b.iter(|| prepare(&pano, black_box(&read), mode, &pre, &mut out).expect("prepare"))
        });
    }
    g.finish();
}

criterion_group!(benches, bench_preprocess);
criterion_main!(benches);
