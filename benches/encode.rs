//! Encoder speed on a CLIP model directory (default: the random ViT-B/32-shape model that
//! `make bench-model` writes to target/models/vit-b-32-random; `VLLOC_BENCH_MODEL` overrides).
//!
//! - `text/encode_25_words`: one 25-word description, tokenized and encoded (unpadded);
//!   `text/run_25_words`: the same ids, ONNX Runtime only; `text/tokenize_25_words`.
//! - `vision/batch_{1,8,32}`: preprocessed images through the vision tower; criterion's
//!   throughput line is images/s.
//! - `preprocess/*`: decode (libjpeg-turbo) + resize + crop + normalise of one image.
//!
//! Intra-op threads: `VLLOC_BENCH_THREADS` (default 2). `make bench-criterion` runs every
//! criterion bench on the bench model; the side-by-side with Python is `make bench`
//! (`vlloc bench` and tools/bench_python.py).
//! Without the model directory every benchmark is skipped (so `cargo test --all-targets` on a
//! fresh clone passes).
use std::hint::black_box;
use std::path::PathBuf;
use std::time::Duration;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use vlloc::model::{EncoderOptions, ModelDir, load_image};

/// 25 words, in the style of the paper's descriptions.
pub const DESCRIPTION: &str = "i am in a small bathroom with white tiles, there is a mirror above the sink \
                               and a towel hanging next to the shower door";

fn model_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("VLLOC_BENCH_MODEL")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
                .join("target/models/vit-b-32-random")
        });
    if dir.join("config.json").is_file() {
        Some(dir)
    } else {
        eprintln!(
            "benches/encode: no model at {} (run `make bench-model`); skipping",
            dir.display()
        );
        None
    }
}

fn options() -> EncoderOptions {
    let threads = std::env::var("VLLOC_BENCH_THREADS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    EncoderOptions {
        intra_threads: threads,
        max_batch: 32,
        ..EncoderOptions::default()
    }
}

fn bench_text(c: &mut Criterion) {
    let Some(dir) = model_dir() else { return };
    let model = ModelDir::open(&dir).expect("model");
    let enc = model.text_encoder(&options()).expect("text encoder");
    assert_eq!(DESCRIPTION.split_whitespace().count(), 25);
    let tokens = enc.tokenizer().encode(DESCRIPTION).expect("tokens");
    let mut g = c.benchmark_group("text");
    g.sample_size(50).measurement_time(Duration::from_secs(8));
    g.bench_function("tokenize_25_words", |b| {
        b.iter(|| enc.tokenizer().encode(black_box(DESCRIPTION)).unwrap())
    });
    g.bench_function("run_25_words", |b| {
        b.iter(|| {
            enc.encode_tokens(black_box(std::slice::from_ref(&tokens)))
                .unwrap()
        })
    });
    g.bench_function("encode_25_words", |b| {
        b.iter(|| enc.encode(black_box(DESCRIPTION)).unwrap())
    });
    g.finish();
}

fn bench_vision(c: &mut Criterion) {
    let Some(dir) = model_dir() else { return };
    let model = ModelDir::open(&dir).expect("model");
    let enc = model.vision_encoder(&options()).expect("vision encoder");
    let per = enc.preprocessor().output_len();
    // Deterministic pseudo-random pixels (values do not change the speed).
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let pixels: Vec<f32> = (0..32 * per)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 40) as f32 / (1u64 << 24) as f32 * 4.0 - 2.0
        })
        .collect();
    let mut g = c.benchmark_group("vision");
    for n in [1usize, 8, 32] {
        g.throughput(Throughput::Elements(n as u64));
        g.sample_size(10)
            .measurement_time(Duration::from_secs(if n == 32 { 40 } else { 15 }));
        g.bench_with_input(BenchmarkId::new("batch", n), &n, |b, &n| {
            b.iter(|| enc.encode_pixels(black_box(&pixels[..n * per]), n).unwrap())
        });
    }
    g.finish();
}

fn bench_preprocess(c: &mut Criterion) {
    let Some(dir) = model_dir() else { return };
    let pre = ModelDir::open(&dir).expect("model").preprocessor();
    let tmp = std::env::temp_dir().join(format!("vlloc-bench-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let mut g = c.benchmark_group("preprocess");
    g.sample_size(20);
    for (w, h) in [(640u32, 480u32), (2048, 1024)] {
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([(x % 256) as u8, (y % 256) as u8, ((x ^ y) % 256) as u8])
        });
        let path = tmp.join(format!("{w}x{h}.jpg"));
        image::DynamicImage::ImageRgb8(img).save(&path).unwrap();
        g.bench_function(format!("jpeg_{w}x{h}"), |b| {
            b.iter(|| pre.pixel_values(&load_image(black_box(&path)).unwrap()))
        });
    }
    g.finish();
    let _ = std::fs::remove_dir_all(&tmp);
}

criterion_group!(benches, bench_text, bench_vision, bench_preprocess);
criterion_main!(benches);
