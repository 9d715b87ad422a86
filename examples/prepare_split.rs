//! Where the indexer's per-view preparation spends its time, stage by stage, on the panoramas
//! of `vlloc bench`'s index probe (one `vlloc synth` building, seed 11, 1024x512 JPEGs; a
//! measurement aid for docs/benchmarks.md, "The index pipeline"):
//!
//! ```sh
//! cargo run --release --example prepare_split -- MODEL_DIR [ROUNDS]
//! ```
//!
//! One thread, each stage timed over every panorama in turn, ROUNDS times (default 5); it
//! prints the median per image and the [min, max] of the rounds' medians.
use std::hint::black_box;
use std::io::Cursor;
use std::path::Path;
use std::time::Instant;

use image::ImageDecoder;
use sha2::{Digest, Sha256};
use vlloc::dataset::Dataset;
use vlloc::dataset::panorama::Lookup;
use vlloc::index::ViewMode;
use vlloc::index::prepare::{decode_image, prepare, read_panorama};
use vlloc::model::ModelDir;
use vlloc::model::preprocess::{decode_jpeg_columns, read_image_file};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let model = ModelDir::open(Path::new(&args[1])).expect("model directory");
    let rounds: usize = args.get(2).map_or(5, |r| r.parse().expect("ROUNDS"));
    let pre = model.preprocessor();
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    // The probe's building (src/bench/mod.rs, index_data with 64 views).
    let synth = vlloc_synth::SynthOptions {
        scans: 1,
        seed: 11,
        width: 1024,
        rooms: Some(16),
        force: true,
        ..Default::default()
    };
    vlloc_synth::generate(&synth, &data).expect("synthetic building");
    let dataset = Dataset::open(&data).expect("dataset");
    let scan = dataset
        .load_scan(&dataset.scan_ids().expect("scans")[0])
        .expect("scan");
    let panos: Vec<_> = dataset
        .panoramas(&scan)
        .expect("panoramas")
        .into_iter()
        .filter_map(|l| match l {
            Lookup::Found(p) => Some(p),
            _ => None,
        })
        .collect();
    let paths: Vec<_> = panos.iter().map(|p| p.files()[0].to_path_buf()).collect();
    let bytes: Vec<Vec<u8>> = paths.iter().map(|p| std::fs::read(p).unwrap()).collect();
    let mean_kb = bytes.iter().map(Vec::len).sum::<usize>() as f64 / bytes.len() as f64 / 1e3;
    let decoded: Vec<_> = paths
        .iter()
        .zip(&bytes)
        .map(|(p, b)| decode_image(p, b).unwrap())
        .collect();
    let cropped: Vec<_> = decoded
        .iter()
        .map(|d| pre.resize_and_crop_rgb8(d))
        .collect();
    eprintln!(
        "{} panoramas, {}x{}, {mean_kb:.0} kB on average",
        panos.len(),
        decoded[0].width(),
        decoded[0].height()
    );
    let bands: Vec<_> = bytes
        .iter()
        .map(|b| decode_jpeg_columns(b, |w, h| pre.source_columns(w, h)).expect("a band"))
        .collect();
    for ((band, whole), crop) in bands.iter().zip(&decoded).zip(&cropped) {
        assert_eq!(
            &pre.resize_and_crop_columns(band),
            crop,
            "band != whole decode"
        );
        let _ = whole;
    }
    eprintln!(
        "band: columns {}..{} of {}",
        bands[0].x0,
        bands[0].x0 + bands[0].pixels.width(),
        bands[0].full_width
    );
    let read: Vec<_> = panos.iter().map(|p| read_panorama(p).unwrap()).collect();
    let (paths, bytes, decoded, cropped, bands, read, panos, pre) = (
        &paths, &bytes, &decoded, &cropped, &bands, &read, &panos, &pre,
    );
    let mut out = vec![0f32; pre.output_len()];
    type Stage<'a> = (&'a str, Box<dyn FnMut(usize) + 'a>);
    let mut stages: Vec<Stage> = vec![
        (
            "read the file",
            Box::new(move |i| {
                black_box(read_image_file(&paths[i]).unwrap());
            }),
        ),
        (
            "sha256 of the bytes",
            Box::new(move |i| {
                black_box(Sha256::digest(&bytes[i]));
            }),
        ),
        (
            "read_panorama (read + hash)",
            Box::new(move |i| {
                black_box(read_panorama(&panos[i]).unwrap());
            }),
        ),
        (
            "header: image's into_dimensions",
            Box::new(move |i| {
                let reader = image::ImageReader::with_format(
                    Cursor::new(&bytes[i][..]),
                    image::ImageFormat::Jpeg,
                );
                black_box(reader.into_dimensions().unwrap());
            }),
        ),
        (
            "header: EXIF orientation",
            Box::new(move |i| {
                let mut d =
                    image::codecs::jpeg::JpegDecoder::new(Cursor::new(&bytes[i][..])).unwrap();
                black_box(d.orientation().unwrap());
            }),
        ),
        (
            "decode_image (all of it)",
            Box::new(move |i| {
                black_box(decode_image(&paths[i], &bytes[i]).unwrap());
            }),
        ),
        (
            "resize_and_crop_rgb8",
            Box::new(move |i| {
                black_box(pre.resize_and_crop_rgb8(&decoded[i]));
            }),
        ),
        (
            "normalize_into",
            Box::new(move |i| pre.normalize_into(&cropped[i], black_box(&mut out))),
        ),
        (
            "zeroed output buffer",
            Box::new(move |_| {
                black_box(vec![0f32; pre.output_len()]);
            }),
        ),
    ];
    stages.push((
        "decode_jpeg_columns (band)",
        Box::new(move |i| {
            black_box(decode_jpeg_columns(&bytes[i], |w, h| pre.source_columns(w, h)).unwrap());
        }),
    ));
    stages.push((
        "resize_and_crop_columns (band)",
        Box::new(move |i| {
            black_box(pre.resize_and_crop_columns(&bands[i]));
        }),
    ));
    let mut whole_out = vec![0f32; pre.output_len()];
    stages.push((
        "before: decode_image + resize_and_crop + normalise",
        Box::new(move |i| {
            let d = decode_image(&paths[i], &bytes[i]).unwrap();
            pre.normalize_into(&pre.resize_and_crop_rgb8(&d), &mut whole_out);
            black_box(&whole_out);
        }),
    ));
    let mut total = vec![0f32; pre.output_len()];
    stages.push((
        "prepare (what the indexer runs)",
        Box::new(move |i| {
            prepare(&panos[i], &read[i], ViewMode::Pano, pre, &mut total).unwrap();
            black_box(&total);
        }),
    ));
    // Rounds outside, stages inside: every stage sees the machine's drift alike.
    let mut per_round = vec![Vec::new(); stages.len()];
    for _ in 0..rounds {
        for ((_, f), medians) in stages.iter_mut().zip(&mut per_round) {
            let mut times = Vec::new();
            for i in 0..paths.len() {
                let t = Instant::now();
                f(i);
                times.push(t.elapsed().as_secs_f64() * 1e3);
            }
            medians.push(median(times));
        }
    }
    println!("stage | ms per image: median [min, max of {rounds} rounds]");
    for ((name, _), per_round) in stages.iter().zip(per_round) {
        let (lo, hi) = per_round
            .iter()
            .fold((f64::MAX, 0f64), |(a, b), &x| (a.min(x), b.max(x)));
        println!("{name} | {:.3} [{lo:.3}, {hi:.3}]", median(per_round));
    }
}
