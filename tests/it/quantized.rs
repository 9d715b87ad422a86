//! An int8 model loads and runs unchanged, and stays close to the fp32 model it came from.
//!
//! Fixture: `tests/fixtures/tiny-clip-int8`, the tiny-clip fixture quantised by
//! `tools/quantize_model.py` (`make fixture-int8`; its tokenizer.json is a link to tiny-clip's).
//! Its embeddings are compared with transformers' fp32 outputs for tiny-clip
//! (`tests/fixtures/tiny-clip-golden`).
//!
//! What this guarantees, on every x86 CPU: the fixture is quantised with per-channel 7-bit
//! weights (`reduce_range`), so ONNX Runtime's u8s8 integer products are exact everywhere: on
//! CPUs without VNNI, VPMADDUBSW adds two u8 x s8 products into a saturating int16, and with
//! weights in [-64, 63] the pair stays below 2^15; VNNI accumulates in int32. The int8 model
//! therefore lands on the same embeddings on every CPU up to fp32 rounding in the float
//! operators, and the bounds below hold with the same margin on each. Measured with ONNX Runtime
//! 1.31.1 on a Xeon without VNNI: text cosine min 0.99899 (batched), images 0.99990. A weight
//! zero point off by 3 in every tower weight gives about 0.9965 and fails; a uniform 5 % scale
//! error is absorbed by LayerNorm and is not caught. The full-range 8-bit fixture this replaced
//! gave 0.9995 on a VNNI CPU and 0.99878 (saturated) on one without.
use std::path::{Path, PathBuf};

use vlloc::model::{EncoderOptions, ModelDir, TextEncoder, VisionEncoder};

use crate::model::{golden, golden_dir, reference_pixels, tiny_clip};

/// Lowest cosine of an int8 text embedding to fp32's (the tiny model's 32-wide layers leave
/// little room: ViT-B/32 keeps 0.9992 or more).
const MIN_TEXT_COSINE: f64 = 0.998;
/// Lowest cosine of an int8 image embedding to fp32's.
const MIN_IMAGE_COSINE: f64 = 0.9995;

fn tiny_clip_int8() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-clip-int8")
}

fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let dot: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| f64::from(*x) * f64::from(*y))
        .sum();
    let na: f64 = a.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
    dot / (na * nb)
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn int8_model_dir_opens_like_fp32() {
    let q = ModelDir::open(tiny_clip_int8()).expect("the int8 layout is a vlloc model directory");
    let f = ModelDir::open(tiny_clip()).unwrap();
    assert_eq!(q.dim(), f.dim());
    assert_eq!(q.logit_scale(), f.logit_scale());
    assert_ne!(q.fingerprint().unwrap(), f.fingerprint().unwrap());
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(tiny_clip_int8().join("config.json")).unwrap())
            .unwrap();
    assert_eq!(config["precision"], "int8");
    // The towers really are quantised (not copies of the fp32 files).
    for name in ["text_model.onnx", "vision_model.onnx"] {
        let onnx = std::fs::read(tiny_clip_int8().join(name)).unwrap();
        assert!(
            onnx.windows(b"DynamicQuantize".len())
                .any(|w| w == b"DynamicQuantize"),
            "{name} has no DynamicQuantize* node"
        );
    }
}

#[test]
fn int8_text_embeds_stay_close_to_fp32() {
    let g = golden();
    let m = ModelDir::open(tiny_clip_int8()).unwrap();
    let enc = TextEncoder::load(&m, &EncoderOptions::default()).unwrap();
    let texts: Vec<&str> = g.texts.iter().map(|t| t.text.as_str()).collect();
    let (tokens, batch) = enc.encode_texts(&texts).unwrap();
    let (mut min_cos, mut sum, mut max_d) = (1f64, 0f64, 0f32);
    for ((t, e), tok) in g.texts.iter().zip(batch.rows()).zip(&tokens) {
        assert_eq!(tok.ids, t.ids, "{:?}", t.text);
        let c = cosine(e, &t.embedding);
        assert!(c >= MIN_TEXT_COSINE, "{:?}: cosine {c:.5} to fp32", t.text);
        min_cos = min_cos.min(c);
        sum += c;
        max_d = max_d.max(max_abs(e, &t.embedding));
    }
    eprintln!(
        "int8 text_embeds vs fp32 (transformers): {} texts, cosine min {min_cos:.6} mean {:.6}, \
         max abs {max_d:.2e}",
        g.texts.len(),
        sum / g.texts.len() as f64
    );
    // A real quantisation moves the vectors: the comparison is not against a copy.
    assert!(max_d > 1e-5, "int8 embeddings equal fp32's: not quantised?");
}

#[test]
fn int8_image_embeds_stay_close_to_fp32() {
    let g = golden();
    let m = ModelDir::open(tiny_clip_int8()).unwrap();
    let enc = VisionEncoder::load(&m, &EncoderOptions::default()).unwrap();
    let paths: Vec<PathBuf> = g
        .images
        .iter()
        .map(|i| golden_dir().join("images").join(&i.file))
        .collect();
    let ours = enc.encode_paths(&paths).unwrap();
    let mut reference = Vec::new();
    for img in &g.images {
        reference.extend(reference_pixels(&g, img));
    }
    let same_pixels = enc.encode_pixels(&reference, g.images.len()).unwrap();
    let mut min_cos = 1f64;
    for (i, img) in g.images.iter().enumerate() {
        for (what, row) in [
            ("decoded", ours.row(i)),
            ("same pixels", same_pixels.row(i)),
        ] {
            let c = cosine(row, &img.embedding);
            assert!(
                c >= MIN_IMAGE_COSINE,
                "{} ({what}): cosine {c:.5} to fp32",
                img.file
            );
            min_cos = min_cos.min(c);
        }
    }
    eprintln!(
        "int8 image_embeds vs fp32 (transformers): {} images, cosine min {min_cos:.6}",
        g.images.len()
    );
}

/// A text's vector is the same, bit for bit, whatever it is encoded with: fp32 towers mask
/// the padding, and an int8 tower (whose activation ranges span its whole batch) is run one
/// text at a time. Cached vectors (`vlloc::model::text_cache`) rely on it.
#[test]
fn a_text_vector_does_not_depend_on_its_batch() {
    let texts = [
        "a kitchen with a red kettle",
        "i am in a small bathroom with white tiles, there is a mirror above the sink",
        "hallway",
    ];
    for dir in [tiny_clip(), tiny_clip_int8()] {
        let m = ModelDir::open(&dir).unwrap();
        let enc = TextEncoder::load(&m, &EncoderOptions::default()).unwrap();
        let (_, batch) = enc.encode_texts(&texts).unwrap();
        for (i, text) in texts.iter().enumerate() {
            let (_, alone) = enc.encode(text).unwrap();
            assert_eq!(
                batch.row(i),
                alone.as_slice(),
                "{}: {text:?} batched differs from alone",
                dir.display()
            );
        }
    }
}
