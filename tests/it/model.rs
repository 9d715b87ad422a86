//! The CLIP model layer against transformers' own outputs.
//!
//! Fixture: `tests/fixtures/tiny-clip` (a random-weight CLIP with the real vocabulary and the
//! real preprocessing settings) and `tests/fixtures/tiny-clip-golden` (what transformers,
//! PIL and the slow CLIPTokenizer produce for it), both written by `tools/make_tiny_clip.py`.
//! The encoder tests need ONNX Runtime, found by the discovery order of
//! `vlloc::model::runtime` (run `make ort` first).
use std::path::{Path, PathBuf};

use serde::Deserialize;
use sha2::{Digest, Sha256};
use vlloc::model::{
    ClipTokenizer, EncoderOptions, ModelDir, ModelError, Preprocessor, TextEncoder, VisionEncoder,
    load_image,
};

pub fn tiny_clip() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-clip")
}

pub fn golden_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-clip-golden")
}

#[derive(Debug, Deserialize)]
pub struct Golden {
    pub texts: Vec<GoldenText>,
    pub images: Vec<GoldenImage>,
    pub preprocessor: GoldenPreprocessor,
    pub projection_dim: usize,
}

#[derive(Debug, Deserialize)]
pub struct GoldenText {
    pub text: String,
    pub ids: Vec<i64>,
    pub truncated: bool,
    pub untruncated_len: usize,
    pub fast_agrees: bool,
    pub embedding: Vec<f32>,
}

#[derive(Debug, Deserialize)]
pub struct GoldenImage {
    pub file: String,
    pub what: String,
    pub pixels: String,
    pub shape: Vec<usize>,
    pub pixel_values_sha256: String,
    pub embedding: Vec<f32>,
}

#[derive(Debug, Deserialize)]
pub struct GoldenPreprocessor {
    pub rescale_factor: f64,
    pub image_mean: [f64; 3],
    pub image_std: [f64; 3],
}

pub fn golden() -> Golden {
    let text = std::fs::read_to_string(golden_dir().join("golden.json")).expect("golden.json");
    serde_json::from_str(&text).expect("golden.json parses")
}

fn options() -> EncoderOptions {
    EncoderOptions {
        intra_threads: 2,
        ..EncoderOptions::default()
    }
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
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

/// transformers' pixel_values for a golden image, rebuilt from the stored u8 crop exactly as
/// CLIPImageProcessor computes them, and checked against the sha256 of its own output.
pub fn reference_pixels(g: &Golden, img: &GoldenImage) -> Vec<f32> {
    reference_pixels_in(&golden_dir(), &g.preprocessor, img)
}

/// [`reference_pixels`] for a golden-format directory `dir`.
pub fn reference_pixels_in(dir: &Path, p: &GoldenPreprocessor, img: &GoldenImage) -> Vec<f32> {
    let rgb = image::open(dir.join(&img.pixels))
        .expect("golden pixels")
        .to_rgb8();
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    assert_eq!(img.shape, vec![3, h, w], "{}", img.file);
    let mut out = vec![0f32; 3 * h * w];
    for (i, px) in rgb.pixels().enumerate() {
        for c in 0..3 {
            let x = (f64::from(px.0[c]) * p.rescale_factor) as f32;
            out[c * h * w + i] = (x - p.image_mean[c] as f32) / p.image_std[c] as f32;
        }
    }
    let bytes: Vec<u8> = out.iter().flat_map(|v| v.to_le_bytes()).collect();
    assert_eq!(
        hex::encode(Sha256::digest(&bytes)),
        img.pixel_values_sha256,
        "{}: rebuilt pixel_values differ from CLIPImageProcessor's",
        img.file
    );
    out
}

/// A copy of the tiny model in a temp dir, for breaking it.
fn model_copy() -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("temp dir");
    for f in vlloc::model::MODEL_FILES {
        std::fs::copy(tiny_clip().join(f), dir.path().join(f)).expect("copy fixture");
    }
    dir
}

#[test]
fn model_dir_reads_the_layout() {
    let m = ModelDir::open(tiny_clip()).unwrap();
    assert_eq!(m.dim(), 48);
    assert_eq!(m.dim(), golden().projection_dim);
    assert_eq!(m.name(), "tiny-clip-random");
    assert!(
        m.logit_scale() > 1.0,
        "the multiplier, not its log: {}",
        m.logit_scale()
    );
    assert_eq!(m.config().max_position_embeddings, 77);
    assert_eq!(m.preprocessor_config().output_size(), (224, 224));
    let fp = m.fingerprint().unwrap().to_string();
    assert_eq!(fp.len(), 64);
    assert_eq!(
        ModelDir::open(tiny_clip()).unwrap().fingerprint().unwrap(),
        fp
    );

    let copy = model_copy();
    let cfg = copy.path().join("config.json");
    let mut text = std::fs::read_to_string(&cfg).unwrap();
    text.push(' ');
    std::fs::write(&cfg, text).unwrap();
    assert_ne!(
        ModelDir::open(copy.path()).unwrap().fingerprint().unwrap(),
        fp,
        "fingerprint ignores content"
    );
}

#[test]
fn token_ids_match_the_slow_clip_tokenizer() {
    let g = golden();
    let tok = ModelDir::open(tiny_clip()).unwrap().tokenizer().unwrap();
    let mut bad = Vec::new();
    for t in &g.texts {
        let got = tok.encode(&t.text).unwrap();
        if got.ids != t.ids
            || got.truncated != t.truncated
            || got.untruncated_len != t.untruncated_len
        {
            bad.push(format!(
                "{:?}: got {:?} (truncated {}, {}), want {:?} (truncated {}, {})",
                t.text,
                got.ids,
                got.truncated,
                got.untruncated_len,
                t.ids,
                t.truncated,
                t.untruncated_len
            ));
        }
    }
    let fast_differs = g.texts.iter().filter(|t| !t.fast_agrees).count();
    eprintln!(
        "tokenizer: {} golden texts identical ({} of them differ between tokenizer.json alone and the slow tokenizer)",
        g.texts.len() - bad.len(),
        fast_differs
    );
    assert!(
        bad.is_empty(),
        "token ids differ from CLIPTokenizer:\n{}",
        bad.join("\n")
    );
    assert!(
        fast_differs > 0,
        "the golden texts should exercise the ftfy clean-up"
    );
    assert!(
        g.texts.iter().any(|t| t.truncated)
            && g.texts.iter().any(|t| t.ids.len() == 77 && !t.truncated)
    );
}

#[test]
fn truncation_keeps_eos() {
    let tok = ModelDir::open(tiny_clip()).unwrap().tokenizer().unwrap();
    let long = "word ".repeat(200);
    let t = tok.encode(&long).unwrap();
    assert_eq!(t.ids.len(), 77);
    assert_eq!(*t.ids.last().unwrap(), i64::from(tok.eos()));
    assert_eq!(t.ids[0], i64::from(tok.bos()));
    assert!(t.truncated);
    assert_eq!(t.untruncated_len, 202);
    let e = tok.encode("").unwrap();
    assert_eq!(e.ids, vec![49406, 49407]);
    assert!(!e.truncated);
    assert_eq!(ClipTokenizer::clean("  Don’t  SHOUT\t"), "don't shout");
}

#[test]
fn pixel_values_match_clip_image_processor() {
    let g = golden();
    let pre: Preprocessor = ModelDir::open(tiny_clip()).unwrap().preprocessor();
    let mut report = Vec::new();
    let mut failures = Vec::new();
    for img in &g.images {
        let want = reference_pixels(&g, img);
        let got =
            pre.pixel_values(&load_image(golden_dir().join("images").join(&img.file)).unwrap());
        let mean = got
            .iter()
            .zip(&want)
            .map(|(a, b)| f64::from((a - b).abs()))
            .sum::<f64>()
            / want.len() as f64;
        let max = max_abs(&got, &want);
        report.push(format!(
            "  {:<26} mean {mean:.2e}  max {max:.2e}  ({})",
            img.file, img.what
        ));
        if mean > 0.01 || max > 0.05 {
            failures.push(img.file.clone());
        }
        if img.file.ends_with(".png") {
            // PNG decoding is exact on both sides, so the port of PIL must be too.
            assert_eq!(
                max, 0.0,
                "{}: pixel_values differ from CLIPImageProcessor on a PNG",
                img.file
            );
        }
    }
    eprintln!("pixel_values vs CLIPImageProcessor:\n{}", report.join("\n"));
    assert!(
        failures.is_empty(),
        "outside mean <= 0.01, max <= 0.05: {failures:?}\n{}",
        report.join("\n")
    );
}

#[test]
fn text_embeds_match_transformers() {
    let g = golden();
    let m = ModelDir::open(tiny_clip()).unwrap();
    let enc = TextEncoder::load(&m, &options()).unwrap();
    let mut worst = 0f32;
    for t in &g.texts {
        let (tokens, e) = enc.encode(&t.text).unwrap();
        assert_eq!(tokens.ids, t.ids, "{:?}", t.text);
        let d = max_abs(&e, &t.embedding);
        assert!(d <= 1e-4, "{:?}: max abs {d:e} from transformers", t.text);
        let norm: f32 = e.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5, "not L2-normalised: {norm}");
        worst = worst.max(d);
    }
    // The whole set as batches (padded to each batch's longest) gives the same vectors.
    let texts: Vec<&str> = g.texts.iter().map(|t| t.text.as_str()).collect();
    let (_, batch) = enc.encode_texts(&texts).unwrap();
    let mut worst_batch = 0f32;
    for (t, e) in g.texts.iter().zip(batch.rows()) {
        worst_batch = worst_batch.max(max_abs(e, &t.embedding));
    }
    eprintln!(
        "text_embeds vs transformers: max abs {worst:.2e} one at a time, {worst_batch:.2e} batched"
    );
    assert!(worst_batch <= 1e-4, "batched: {worst_batch:e}");
}

#[test]
fn padded_to_77_agrees_with_unpadded() {
    let g = golden();
    let enc = TextEncoder::load(&ModelDir::open(tiny_clip()).unwrap(), &options()).unwrap();
    let ids: Vec<&[i64]> = g.texts.iter().map(|t| t.ids.as_slice()).collect();
    let padded = enc.encode_padded(&ids, 77).unwrap();
    let mut worst = 0f32;
    for (i, t) in ids.iter().enumerate() {
        let one = enc.encode_padded(&[t], t.len()).unwrap();
        worst = worst.max(max_abs(one.row(0), padded.row(i)));
    }
    eprintln!("padded to 77 vs unpadded: max abs {worst:.2e}");
    assert!(worst <= 1e-5, "{worst:e}");
}

#[test]
fn image_embeds_match_transformers() {
    let g = golden();
    let m = ModelDir::open(tiny_clip()).unwrap();
    let enc = VisionEncoder::load(&m, &options()).unwrap();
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
    let theirs = enc.encode_pixels(&reference, g.images.len()).unwrap();
    let mut report = Vec::new();
    let mut min_cos = 1f64;
    for (i, img) in g.images.iter().enumerate() {
        let c = cosine(ours.row(i), &img.embedding);
        let d = max_abs(theirs.row(i), &img.embedding);
        min_cos = min_cos.min(c);
        report.push(format!(
            "  {:<26} cosine {c:.7}  (same pixels: max abs {d:.1e})",
            img.file
        ));
        assert!(
            d <= 1e-4,
            "{}: on transformers' own pixel_values, max abs {d:e}",
            img.file
        );
    }
    eprintln!("image_embeds vs transformers:\n{}", report.join("\n"));
    assert!(
        min_cos >= 0.999,
        "cosine below 0.999:\n{}",
        report.join("\n")
    );
    // one image at a time agrees with the batch
    let single = enc.encode_paths(&paths[..1]).unwrap();
    assert!(max_abs(single.row(0), ours.row(0)) < 1e-5);
}

#[test]
fn missing_file_is_named() {
    let copy = model_copy();
    std::fs::remove_file(copy.path().join("tokenizer.json")).unwrap();
    let e = ModelDir::open(copy.path()).unwrap_err();
    assert!(matches!(e, ModelError::MissingFile { .. }), "{e:?}");
    let msg = e.to_string();
    assert!(
        msg.contains("tokenizer.json") && msg.contains(&copy.path().display().to_string()),
        "{msg}"
    );
    let e = ModelDir::open(copy.path().join("nope")).unwrap_err();
    assert!(matches!(e, ModelError::NotADirectory { .. }), "{e:?}");
}

#[test]
fn bad_configs_are_named() {
    let copy = model_copy();
    std::fs::write(copy.path().join("config.json"), r#"{"projection_dim": 48}"#).unwrap();
    let e = ModelDir::open(copy.path()).unwrap_err().to_string();
    assert!(
        e.contains("config.json") && e.contains("logit_scale"),
        "{e}"
    );
    std::fs::write(
        copy.path().join("config.json"),
        r#"{"projection_dim": 48, "logit_scale": -1, "max_position_embeddings": 77}"#,
    )
    .unwrap();
    let e = ModelDir::open(copy.path()).unwrap_err().to_string();
    assert!(
        e.contains("logit_scale must be the positive multiplier"),
        "{e}"
    );
    let copy = model_copy();
    std::fs::write(
        copy.path().join("preprocessor_config.json"),
        r#"{"resample": 0}"#,
    )
    .unwrap();
    let e = ModelDir::open(copy.path()).unwrap_err().to_string();
    assert!(
        e.contains("preprocessor_config.json") && e.contains("nearest"),
        "{e}"
    );
    let copy = model_copy();
    std::fs::write(copy.path().join("tokenizer.json"), "{not json").unwrap();
    let e = ModelDir::open(copy.path())
        .unwrap()
        .tokenizer()
        .unwrap_err()
        .to_string();
    assert!(e.contains("tokenizer.json"), "{e}");
}

#[test]
fn onnx_files_with_other_signatures_are_refused() {
    // The vision tower where the text tower should be.
    let copy = model_copy();
    std::fs::copy(
        tiny_clip().join("vision_model.onnx"),
        copy.path().join("text_model.onnx"),
    )
    .unwrap();
    let e = TextEncoder::load(&ModelDir::open(copy.path()).unwrap(), &options()).unwrap_err();
    assert!(matches!(e, ModelError::BadSignature { .. }), "{e:?}");
    let msg = e.to_string();
    assert!(
        msg.contains("text_model.onnx")
            && msg.contains("input_ids")
            && msg.contains("pixel_values"),
        "{msg}"
    );

    // A vision model whose input and output have other names.
    std::fs::copy(
        golden_dir().join("bad/vision_other_names.onnx"),
        copy.path().join("vision_model.onnx"),
    )
    .unwrap();
    let e = VisionEncoder::load(&ModelDir::open(copy.path()).unwrap(), &options()).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, ModelError::BadSignature { .. }), "{e:?}");
    assert!(
        msg.contains("vision_model.onnx") && msg.contains("images") && msg.contains("image_embeds"),
        "{msg}"
    );

    // The right names but another image size than preprocessor_config.json's.
    std::fs::copy(
        golden_dir().join("bad/vision_other_size.onnx"),
        copy.path().join("vision_model.onnx"),
    )
    .unwrap();
    let e = VisionEncoder::load(&ModelDir::open(copy.path()).unwrap(), &options()).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, ModelError::BadSignature { .. }), "{e:?}");
    assert!(msg.contains("224") && msg.contains("256"), "{msg}");

    // Not an ONNX file at all.
    std::fs::write(copy.path().join("vision_model.onnx"), b"not onnx").unwrap();
    let e = VisionEncoder::load(&ModelDir::open(copy.path()).unwrap(), &options()).unwrap_err();
    assert!(matches!(e, ModelError::Onnx { .. }), "{e:?}");
    assert!(e.to_string().contains("vision_model.onnx"), "{e}");
}

#[test]
fn towers_of_different_dimensions_are_refused() {
    let copy = model_copy();
    std::fs::copy(
        golden_dir().join("bad/vision_other_dim.onnx"),
        copy.path().join("vision_model.onnx"),
    )
    .unwrap();
    let m = ModelDir::open(copy.path()).unwrap();
    TextEncoder::load(&m, &options()).expect("the text tower is fine");
    let e = VisionEncoder::load(&m, &options()).unwrap_err();
    assert!(matches!(e, ModelError::DimMismatch { .. }), "{e:?}");
    let msg = e.to_string();
    assert!(
        msg.contains("vision_model.onnx") && msg.contains("56") && msg.contains("48"),
        "{msg}"
    );

    // config.json disagreeing with both towers
    let copy = model_copy();
    let cfg = copy.path().join("config.json");
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("\"projection_dim\": 48", "\"projection_dim\": 64");
    std::fs::write(&cfg, text).unwrap();
    let e = TextEncoder::load(&ModelDir::open(copy.path()).unwrap(), &options()).unwrap_err();
    assert!(
        matches!(e, ModelError::DimMismatch { .. }) && e.to_string().contains("64"),
        "{e}"
    );
}

#[test]
fn unreadable_images_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing.png");
    let e = load_image(&missing).unwrap_err();
    assert!(
        matches!(e, ModelError::Image { .. }) && e.to_string().contains("missing.png"),
        "{e}"
    );
    let garbage = dir.path().join("garbage.png");
    std::fs::write(&garbage, b"this is not an image at all").unwrap();
    let e = load_image(&garbage).unwrap_err();
    assert!(
        matches!(e, ModelError::Image { .. }) && e.to_string().contains("garbage.png"),
        "{e}"
    );
    let truncated = dir.path().join("truncated.png");
    let bytes = std::fs::read(golden_dir().join("images/rgb_landscape.png")).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 3]).unwrap();
    let e = load_image(&truncated).unwrap_err();
    assert!(e.to_string().contains("truncated.png"), "{e}");
    // through the encoder too, naming the bad one among good ones
    let enc = VisionEncoder::load(&ModelDir::open(tiny_clip()).unwrap(), &options()).unwrap();
    let paths = vec![golden_dir().join("images/grey.png"), garbage.clone()];
    let e = enc.encode_paths(&paths).unwrap_err();
    assert!(e.to_string().contains("garbage.png"), "{e}");
}

#[test]
fn exif_orientation_is_applied() {
    let img = load_image(golden_dir().join("images/exif_rotated.jpg")).unwrap();
    assert_eq!(
        (img.width(), img.height()),
        (200, 320),
        "stored 320x200 with Orientation 6"
    );
}

/// A larger comparison on demand: `VLLOC_TOKENIZER_CASES=cases.json` (written by
/// tools/tokenizer_cases.py: random adversarial texts with the slow CLIPTokenizer's ids) prints
/// the cases that differ; skipped when the variable is not set.
#[test]
fn tokenizer_cases_from_env() {
    let Some(path) = std::env::var_os("VLLOC_TOKENIZER_CASES") else {
        return;
    };
    #[derive(Deserialize)]
    struct Cases {
        texts: Vec<String>,
        ids: Vec<Vec<i64>>,
    }
    let cases: Cases = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
    let tok = ModelDir::open(tiny_clip()).unwrap().tokenizer().unwrap();
    let mut bad = Vec::new();
    for (text, want) in cases.texts.iter().zip(&cases.ids) {
        let got = tok.encode(text).unwrap().ids;
        if &got != want {
            bad.push(format!(
                "{text:?}\n  cleaned {:?}\n  got  {got:?}\n  want {want:?}",
                ClipTokenizer::clean(text)
            ));
        }
    }
    eprintln!("{} of {} cases differ", bad.len(), cases.texts.len());
    eprintln!(
        "{}",
        bad.iter().take(20).cloned().collect::<Vec<_>>().join("\n")
    );
    // Known classes (tools/tokenizer_cases.py): mojibake repair, Unicode-version letters, 'ſ.
    assert!(
        bad.len() * 100 <= cases.texts.len(),
        "more than 1% of the cases differ"
    );
}

/// A larger preprocessing comparison on demand: `VLLOC_IMAGE_CASES=DIR` (written by
/// tools/image_cases.py: random sizes, modes and JPEG variants with CLIPImageProcessor's
/// output); skipped when the variable is not set.
#[test]
fn image_cases_from_env() {
    let Some(dir) = std::env::var_os("VLLOC_IMAGE_CASES").map(PathBuf::from) else {
        return;
    };
    #[derive(Deserialize)]
    struct Cases {
        preprocessor: GoldenPreprocessor,
        images: Vec<GoldenImage>,
    }
    let cases: Cases =
        serde_json::from_slice(&std::fs::read(dir.join("cases.json")).unwrap()).unwrap();
    let pre = ModelDir::open(tiny_clip()).unwrap().preprocessor();
    let (mut exact, mut worst_mean, mut worst_max) = (0, 0f64, 0f32);
    let mut bad = Vec::new();
    for img in &cases.images {
        let want = reference_pixels_in(&dir, &cases.preprocessor, img);
        let got = pre.pixel_values(&load_image(dir.join("images").join(&img.file)).unwrap());
        let mean = got
            .iter()
            .zip(&want)
            .map(|(a, b)| f64::from((a - b).abs()))
            .sum::<f64>()
            / want.len() as f64;
        let max = max_abs(&got, &want);
        exact += usize::from(max == 0.0);
        worst_mean = worst_mean.max(mean);
        worst_max = worst_max.max(max);
        if mean > 0.01 || max > 0.05 || (img.file.ends_with(".png") && max > 0.0) {
            bad.push(format!("{}: mean {mean:.2e} max {max:.2e}", img.file));
        }
    }
    eprintln!(
        "{} images: {exact} bit-exact, worst mean {worst_mean:.2e}, worst max {worst_max:.2e}",
        cases.images.len()
    );
    assert!(bad.is_empty(), "{}", bad.join("\n"));
}
