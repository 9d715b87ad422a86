//! Tokenizer speed: the crate's `ClipTokenizer` (ftfy clean-up + the real CLIP BPE of
//! `tests/fixtures/tiny-clip/tokenizer.json`, 49,408 tokens) on descriptions like the paper's.
//!
//! - `tokenize/one_description`: one 20-25 word description (cycling through eight).
//! - `tokenize/batch_8`: `encode_batch` of the eight.
//! - `tokenize/clean_only`: the ftfy/whitespace/lower-case clean-up alone.
//! - `tokenize/long_truncated`: a 120-word description cut to the 77-token context.
//! - `tokenize/unicode`: curly quotes, a ligature, full-width letters and an HTML entity,
//!   the clean-up's slow paths.
//!
//! `cargo bench --bench tokenize`. Needs no model beyond the checked-in fixture.
use std::hint::black_box;
use std::path::Path;
use std::time::Duration;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use vlloc::model::{ClipTokenizer, ModelDir};

/// vlloc bench's descriptions (one file, read by every benchmark of the text encoder).
fn descriptions() -> Vec<&'static str> {
    include_str!("descriptions.txt")
        .lines()
        .filter(|l| !l.trim().is_empty())
        .collect()
}

fn bench_tokenize(c: &mut Criterion) {
    let descriptions = descriptions();
    let dir =
        Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/..")).join("tests/fixtures/tiny-clip");
    let tokenizer = ModelDir::open(&dir)
        .and_then(|m| m.tokenizer())
        .expect("the tiny-clip fixture's tokenizer");
    let long = descriptions.join(" and ");
    let unicode = "I\u{2019}m in the \u{201c}o\u{fb03}ce\u{201d}: a ＤＥＳＫ, two chairs &amp; a lamp \
                   next to the window, the wallpaper is ugly";
    let first = tokenizer.encode(descriptions[0]).expect("tokens");
    assert!(first.ids.len() > 20 && !first.truncated);
    assert!(tokenizer.encode(&long).expect("tokens").truncated);
    let mut g = c.benchmark_group("tokenize");
    g.sample_size(50)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2));
    let mut i = 0;
    g.throughput(Throughput::Elements(1));
    g.bench_function("one_description", |b| {
        b.iter(|| {
            i = (i + 1) % descriptions.len();
            tokenizer
                .encode(black_box(descriptions[i]))
                .expect("tokens")
        })
    });
    g.bench_function("clean_only", |b| {
        b.iter(|| {
            i = (i + 1) % descriptions.len();
            ClipTokenizer::clean(black_box(descriptions[i]))
        })
    });
    g.bench_function("long_truncated", |b| {
        b.iter(|| tokenizer.encode(black_box(&long)).expect("tokens"))
    });
    g.bench_function("unicode", |b| {
        b.iter(|| tokenizer.encode(black_box(unicode)).expect("tokens"))
    });
    g.throughput(Throughput::Elements(descriptions.len() as u64));
    g.bench_function("batch_8", |b| {
        b.iter(|| {
            tokenizer
                .encode_batch(black_box(&descriptions))
                .expect("tokens")
        })
    });
    g.finish();
}

criterion_group!(benches, bench_tokenize);
criterion_main!(benches);
