//! The text and vision encoders: batches in, L2-normalised embeddings out.
//!
//! [`TextEncoder`] runs `text_model.onnx` on token ids at their real length: a batch is padded
//! only to its longest member (with the pad id, attention mask 0), and a single description not
//! at all. CLIP's text tower pools at the first EOS under a causal mask, so padding after EOS
//! cannot change a vector; the tests check padded-to-77 against unpadded. [`VisionEncoder`] runs
//! `vision_model.onnx` on preprocessed images ([`super::Preprocessor`]).
//!
//! Loading checks each ONNX file's signature against the layout (names, element types, ranks,
//! the image size and the embedding dimension of config.json) so that a wrong file fails at load
//! with a message naming it. An encoder holds its ONNX Runtime session behind a mutex: it is
//! `Send + Sync` and `encode_*` takes `&self`, so rayon workers can share one (runs are
//! serialised) or each build their own for parallel runs. Intra-op threads default to 2.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use image::DynamicImage;
use ort::session::Session;
use ort::session::builder::{GraphOptimizationLevel, SessionBuilder};
use ort::value::{Outlet, TensorElementType, TensorRef, ValueType};
use rayon::prelude::*;

use super::ort_cache::{self, CacheKey, CacheStatus, Entry, SessionCache};
use super::{
    ClipTokenizer, Device, ModelDir, ModelError, Preprocessor, Result, TEXT_MODEL, Tokens,
    VISION_MODEL, l2_normalize, runtime,
};

/// ONNX Runtime session settings of an encoder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EncoderOptions {
    /// Threads ONNX Runtime uses inside one operator (default 2).
    pub intra_threads: usize,
    /// Largest number of inputs sent to ONNX Runtime in one run (default 32); longer inputs are
    /// split into several runs.
    pub max_batch: usize,
    /// The `.ort` session cache (default: [`SessionCache::from_env`], i.e. beside the model,
    /// else per user, unless `VLLOC_ORT_CACHE` says otherwise). Not used on a GPU: the
    /// optimised graph saved there is the CPU provider's.
    pub cache: SessionCache,
    /// Where the session runs (default the CPU); a GPU that cannot be used is an error.
    pub device: Device,
}

impl Default for EncoderOptions {
    fn default() -> Self {
        Self {
            intra_threads: 2,
            max_batch: 32,
            cache: SessionCache::from_env(),
            device: Device::Cpu,
        }
    }
}

/// Row-major embeddings: `len()` rows of `dim` f32, each L2-normalised.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Embeddings {
    /// Dimension of a row.
    pub dim: usize,
    /// `len() * dim` values.
    pub data: Vec<f32>,
}

impl Embeddings {
    /// Number of rows.
    pub fn len(&self) -> usize {
        self.data.len().checked_div(self.dim).unwrap_or(0)
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Row `i`.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }

    /// The rows in order.
    pub fn rows(&self) -> impl ExactSizeIterator<Item = &[f32]> {
        self.data.chunks_exact(self.dim.max(1))
    }

    /// The rows as separate vectors.
    pub fn into_rows(self) -> Vec<Vec<f32>> {
        self.rows().map(<[f32]>::to_vec).collect()
    }
}

fn onnx_err(
    path: &Path,
) -> impl Fn(ort::Error<ort::session::builder::SessionBuilder>) -> ModelError + '_ {
    move |e| ModelError::Onnx {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

/// A session and what holds its weights: with a cache hit, the mapped `.ort` entry (which
/// must outlive the session: the session's initializers point into it).
struct Opened {
    session: Session,
    entry: Option<Entry>,
    cache: CacheStatus,
}

fn builder(
    path: &Path,
    options: &EncoderOptions,
    level: GraphOptimizationLevel,
) -> Result<SessionBuilder> {
    let env = runtime::environment_for(options.device)?;
    let b = Session::builder(&env)
        .map_err(|e| ModelError::Onnx {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?
        .with_optimization_level(level)
        .map_err(onnx_err(path))?
        .with_intra_threads(options.intra_threads.max(1))
        .map_err(onnx_err(path))?
        .with_inter_threads(1)
        .map_err(onnx_err(path))?;
    match options.device {
        Device::Cpu => Ok(b),
        Device::Cuda(n) => runtime::cuda_provider(b, n).map_err(|problem| ModelError::Device {
            device: options.device.to_string(),
            problem,
        }),
    }
}

fn plain_session(path: &Path, options: &EncoderOptions) -> Result<Session> {
    builder(path, options, GraphOptimizationLevel::All)?
        .commit_from_file(path)
        .map_err(|e| match options.device {
            Device::Cpu => ModelError::Onnx {
                path: path.to_path_buf(),
                reason: e.to_string(),
            },
            device => ModelError::Device {
                device: device.to_string(),
                problem: format!(
                    "ONNX Runtime could not start {} on it (is there an NVIDIA GPU and driver?): {e}",
                    path.display()
                ),
            },
        })
}

/// A session from a checked cache entry: the mapped bytes used in place, no optimisation
/// (the entry holds the optimised graph).
fn session_from_entry(
    path: &Path,
    options: &EncoderOptions,
    entry: &Entry,
) -> Result<Session, String> {
    let text = |e: ort::Error<SessionBuilder>| e.to_string();
    let mut b = builder(path, options, GraphOptimizationLevel::Disable)
        .map_err(|e| e.to_string())?
        .with_config_entry("session.use_ort_model_bytes_directly", "1")
        .map_err(text)?
        .with_config_entry("session.use_ort_model_bytes_for_initializers", "1")
        .map_err(text)?;
    b.commit_from_memory(entry.ort_bytes())
        .map_err(|e| e.to_string())
}

/// Open the session of the tower `path`, through the `.ort` cache when `options.cache` has one
/// (see [`super::ort_cache`]): a valid entry is mapped; otherwise the session is made from the
/// `.onnx` file and its optimised graph saved as a new entry, if a cache directory is writable.
/// The cache never fails a load that would succeed without it.
fn open_session(path: &Path, options: &EncoderOptions) -> Result<Opened> {
    let dirs = options.cache.dirs(path);
    if dirs.is_empty() || options.device.is_gpu() {
        return Ok(Opened {
            session: plain_session(path, options)?,
            entry: None,
            cache: CacheStatus::Off,
        });
    }
    let version = runtime::info()?.version;
    let key = match CacheKey::of(path, &version) {
        Ok(k) => k,
        Err(e) => {
            // The model file itself cannot be read: let the plain load name the problem.
            let session = plain_session(path, options)?;
            return Ok(Opened {
                session,
                entry: None,
                cache: CacheStatus::Unwritten(format!("{}: {e}", path.display())),
            });
        }
    };
    let mut replaced = None;
    for dir in &dirs {
        let file = dir.join(&key.file_name);
        let problem = match Entry::open(&file, &key.key) {
            Ok(None) => continue,
            Ok(Some(entry)) => {
                // The checksum is computed on a second thread while ONNX Runtime builds the
                // session from the same bytes (it checks their structure itself); a session
                // made from a damaged entry is dropped unused.
                let (intact, session) = std::thread::scope(|s| {
                    let intact = s.spawn(|| entry.is_intact());
                    let session = session_from_entry(path, options, &entry);
                    (intact.join().unwrap_or(false), session)
                });
                match (intact, session) {
                    (true, Ok(session)) => {
                        return Ok(Opened {
                            session,
                            entry: Some(entry),
                            cache: CacheStatus::Hit(file),
                        });
                    }
                    (false, _) => ort_cache::DAMAGED.to_string(),
                    (true, Err(e)) => format!("ONNX Runtime refused it: {e}"),
                }
            }
            Err(e) => e,
        };
        let _ = std::fs::remove_file(&file);
        replaced.get_or_insert(format!("{}: {problem}", file.display()));
    }
    let mut why = Vec::new();
    for dir in &dirs {
        let tmp = match ort_cache::temp_entry(dir, &key) {
            Ok(t) => t,
            Err(e) => {
                why.push(format!("{}: {e}", dir.display()));
                continue;
            }
        };
        let saved = builder(path, options, GraphOptimizationLevel::All)?
            .with_optimized_model_path(&tmp)
            .map_err(onnx_err(path))?
            .with_config_entry("session.save_model_format", "ORT")
            .map_err(onnx_err(path))?
            .commit_from_file(path);
        let session = match saved {
            Ok(s) => s,
            Err(e) => {
                // Saving may be what failed (disk full): load once more without it.
                let _ = std::fs::remove_file(&tmp);
                let session = plain_session(path, options)?;
                return Ok(Opened {
                    session,
                    entry: None,
                    cache: CacheStatus::Unwritten(format!("{}: {e}", dir.display())),
                });
            }
        };
        let cache = match ort_cache::finish_entry(dir, &tmp, &key) {
            Ok(dest) => CacheStatus::Written {
                path: dest,
                replaced,
            },
            Err(e) => {
                let _ = std::fs::remove_file(&tmp);
                CacheStatus::Unwritten(format!("{}: {e}", dir.display()))
            }
        };
        return Ok(Opened {
            session,
            entry: None,
            cache,
        });
    }
    Ok(Opened {
        session: plain_session(path, options)?,
        entry: None,
        cache: CacheStatus::Unwritten(why.join("; ")),
    })
}

/// One tensor of a signature: name, element type and dims (`-1` dynamic).
fn describe(outlets: &[Outlet]) -> String {
    outlets
        .iter()
        .map(|o| match o.dtype() {
            ValueType::Tensor { ty, shape, .. } => {
                let dims: Vec<String> = shape
                    .iter()
                    .map(|d| {
                        if *d < 0 {
                            "?".to_string()
                        } else {
                            d.to_string()
                        }
                    })
                    .collect();
                format!("{} {} [{}]", o.name(), elem_name(*ty), dims.join(","))
            }
            other => format!("{} {other:?}", o.name()),
        })
        .collect::<Vec<_>>()
        .join(", ")
}

fn elem_name(t: TensorElementType) -> &'static str {
    match t {
        TensorElementType::Float32 => "f32",
        TensorElementType::Float16 => "f16",
        TensorElementType::Float64 => "f64",
        TensorElementType::Int64 => "i64",
        TensorElementType::Int32 => "i32",
        _ => "other",
    }
}

/// The dims of the tensor `name` of type `ty` and rank `rank`, if it is there.
fn tensor<'a>(
    outlets: &'a [Outlet],
    name: &str,
    ty: TensorElementType,
    rank: usize,
) -> Option<&'a [i64]> {
    outlets
        .iter()
        .find(|o| o.name() == name)
        .and_then(|o| match o.dtype() {
            ValueType::Tensor { ty: t, shape, .. } if *t == ty && shape.len() == rank => {
                Some(&shape[..])
            }
            _ => None,
        })
}

fn signature_error(path: &Path, expected: &str, session: &Session) -> ModelError {
    ModelError::BadSignature {
        path: path.to_path_buf(),
        expected: expected.to_string(),
        found: format!(
            "inputs {}; outputs {}",
            describe(session.inputs()),
            describe(session.outputs())
        ),
    }
}

/// Check an embedding output's static dimension against config.json.
fn check_dim(path: &Path, output: &str, dims: &[i64], want: usize) -> Result<()> {
    match dims.get(1) {
        Some(&d) if d >= 0 && d as usize != want => Err(ModelError::DimMismatch {
            what: format!(
                "{} outputs {output} of dimension {d}, but config.json projection_dim is {want} \
                 (both towers must embed into that space)",
                path.display()
            ),
        }),
        _ => Ok(()),
    }
}

/// Copy, shape-check and L2-normalise a `[n, dim]` output.
fn take_embeddings(
    path: &Path,
    out: &ort::value::DynValue,
    n: usize,
    dim: usize,
) -> Result<Vec<f32>> {
    let (shape, data) = out
        .try_extract_tensor::<f32>()
        .map_err(|e| ModelError::Onnx {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
    if shape.len() != 2 || shape[0] as usize != n || shape[1] as usize != dim {
        return Err(ModelError::DimMismatch {
            what: format!(
                "{} returned an output of shape {shape} for {n} inputs, expected [{n}, {dim}]",
                path.display()
            ),
        });
    }
    let mut v = data.to_vec();
    v.chunks_exact_mut(dim).for_each(l2_normalize);
    Ok(v)
}

const TEXT_SIGNATURE: &str = "inputs input_ids i64 [batch, sequence] and attention_mask i64 [batch, sequence]; output text_embeds f32 [batch, dim]";
const VISION_SIGNATURE: &str =
    "input pixel_values f32 [batch, 3, height, width]; output image_embeds f32 [batch, dim]";

/// The text tower with its tokenizer.
#[derive(Debug)]
pub struct TextEncoder {
    // Declared before `entry`: the session must be dropped before the mapping it reads.
    session: Mutex<Session>,
    entry: Option<Entry>,
    cache: CacheStatus,
    path: PathBuf,
    tokenizer: ClipTokenizer,
    dim: usize,
    pad_id: i64,
    /// The most texts a run takes: 1 for a batch-dependent (int8) model, so that a text's
    /// vector is the same whatever it is asked with.
    max_batch: usize,
}

impl TextEncoder {
    /// Load `text_model.onnx` and `tokenizer.json` of a model directory and check them.
    pub fn load(model: &ModelDir, options: &EncoderOptions) -> Result<Self> {
        let path = model.file(TEXT_MODEL);
        // The tokenizer is read on a second thread while ONNX Runtime builds the session, which
        // keeps one core busy: a one-shot locate waits for the longer of the two, not the sum.
        let (tokenizer, opened) = std::thread::scope(|s| {
            let tokenizer = s.spawn(|| model.tokenizer());
            let opened = open_session(&path, options);
            let tokenizer = tokenizer
                .join()
                .unwrap_or_else(|panic| std::panic::resume_unwind(panic));
            (tokenizer, opened)
        });
        let tokenizer = tokenizer?;
        let Opened {
            session,
            entry,
            cache,
        } = opened?;
        let ids = tensor(session.inputs(), "input_ids", TensorElementType::Int64, 2);
        let mask = tensor(
            session.inputs(),
            "attention_mask",
            TensorElementType::Int64,
            2,
        );
        let out = tensor(
            session.outputs(),
            "text_embeds",
            TensorElementType::Float32,
            2,
        );
        let (Some(_), Some(_), Some(out), 2) = (ids, mask, out, session.inputs().len()) else {
            return Err(signature_error(&path, TEXT_SIGNATURE, &session));
        };
        check_dim(&path, "text_embeds", out, model.dim())?;
        let pad_id = i64::from(model.config().pad_token_id.unwrap_or(tokenizer.eos()));
        Ok(Self {
            session: Mutex::new(session),
            entry,
            cache,
            path,
            tokenizer,
            dim: model.dim(),
            pad_id,
            max_batch: if model.config().batch_dependent() {
                1
            } else {
                options.max_batch.max(1)
            },
        })
    }

    /// Embedding dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// What the `.ort` session cache did when this encoder was loaded.
    pub fn cache_status(&self) -> &CacheStatus {
        &self.cache
    }

    /// Whether the session runs from a mapped cache entry.
    pub fn is_mapped(&self) -> bool {
        self.entry.is_some()
    }

    /// The tokenizer.
    pub fn tokenizer(&self) -> &ClipTokenizer {
        &self.tokenizer
    }

    /// Tokenize and encode one description.
    pub fn encode(&self, text: &str) -> Result<(Tokens, Vec<f32>)> {
        let tokens = self.tokenizer.encode(text)?;
        let e = self.encode_tokens(std::slice::from_ref(&tokens))?;
        Ok((tokens, e.data))
    }

    /// Tokenize and encode several descriptions, in order.
    pub fn encode_texts<S: AsRef<str>>(&self, texts: &[S]) -> Result<(Vec<Tokens>, Embeddings)> {
        let tokens = self.tokenizer.encode_batch(texts)?;
        let e = self.encode_tokens(&tokens)?;
        Ok((tokens, e))
    }

    /// Encode tokenized descriptions; each run pads only to the longest of its batch.
    pub fn encode_tokens(&self, tokens: &[Tokens]) -> Result<Embeddings> {
        let mut data = Vec::with_capacity(tokens.len() * self.dim);
        for chunk in tokens.chunks(self.max_batch) {
            let len = chunk.iter().map(|t| t.ids.len()).max().unwrap_or(0);
            data.extend(self.run(chunk.iter().map(|t| t.ids.as_slice()), chunk.len(), len)?);
        }
        Ok(Embeddings {
            dim: self.dim,
            data,
        })
    }

    /// Encode id sequences padded (pad id, mask 0) to `len`, which must be at least the longest:
    /// for checking that padding does not change a vector.
    pub fn encode_padded(&self, ids: &[&[i64]], len: usize) -> Result<Embeddings> {
        if ids.iter().any(|s| s.len() > len) {
            return Err(ModelError::BadInput(format!(
                "cannot pad to {len}: a sequence is longer"
            )));
        }
        let data = self.run(ids.iter().copied(), ids.len(), len)?;
        Ok(Embeddings {
            dim: self.dim,
            data,
        })
    }

    fn run<'a>(
        &self,
        seqs: impl Iterator<Item = &'a [i64]>,
        n: usize,
        len: usize,
    ) -> Result<Vec<f32>> {
        if n == 0 {
            return Ok(Vec::new());
        }
        if len == 0 {
            return Err(ModelError::BadInput(
                "cannot encode an empty id sequence".into(),
            ));
        }
        let mut ids = vec![self.pad_id; n * len];
        let mut mask = vec![0i64; n * len];
        for (i, s) in seqs.enumerate() {
            ids[i * len..i * len + s.len()].copy_from_slice(s);
            mask[i * len..i * len + s.len()].fill(1);
        }
        let err = |e: ort::Error| ModelError::Onnx {
            path: self.path.clone(),
            reason: e.to_string(),
        };
        let ids_t = TensorRef::from_array_view(([n, len], ids.as_slice())).map_err(err)?;
        let mask_t = TensorRef::from_array_view(([n, len], mask.as_slice())).map_err(err)?;
        let mut session = self.session.lock().unwrap_or_else(|p| p.into_inner());
        let outputs = session
            .run(ort::inputs!["input_ids" => ids_t, "attention_mask" => mask_t])
            .map_err(err)?;
        take_embeddings(&self.path, &outputs["text_embeds"], n, self.dim)
    }
}

/// The vision tower with its preprocessor.
#[derive(Debug)]
pub struct VisionEncoder {
    // Declared before `entry`: the session must be dropped before the mapping it reads.
    session: Mutex<Session>,
    entry: Option<Entry>,
    cache: CacheStatus,
    path: PathBuf,
    preprocessor: Preprocessor,
    dim: usize,
    max_batch: usize,
}

impl VisionEncoder {
    /// Load `vision_model.onnx` and `preprocessor_config.json` of a model directory and check them.
    pub fn load(model: &ModelDir, options: &EncoderOptions) -> Result<Self> {
        let preprocessor = model.preprocessor();
        let path = model.file(VISION_MODEL);
        let Opened {
            session,
            entry,
            cache,
        } = open_session(&path, options)?;
        let input = tensor(
            session.inputs(),
            "pixel_values",
            TensorElementType::Float32,
            4,
        );
        let out = tensor(
            session.outputs(),
            "image_embeds",
            TensorElementType::Float32,
            2,
        );
        let (Some(input), Some(out), 1) = (input, out, session.inputs().len()) else {
            return Err(signature_error(&path, VISION_SIGNATURE, &session));
        };
        let (h, w) = preprocessor.output_size();
        let fixed = |d: i64, want: u32| d < 0 || d == i64::from(want);
        if !(fixed(input[1], 3) && fixed(input[2], h) && fixed(input[3], w)) {
            return Err(ModelError::BadSignature {
                path: path.clone(),
                expected: format!(
                    "pixel_values [batch, 3, {h}, {w}] (the output size of preprocessor_config.json)"
                ),
                found: describe(session.inputs()),
            });
        }
        check_dim(&path, "image_embeds", out, model.dim())?;
        Ok(Self {
            session: Mutex::new(session),
            entry,
            cache,
            path,
            preprocessor,
            dim: model.dim(),
            max_batch: options.max_batch.max(1),
        })
    }

    /// Embedding dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// What the `.ort` session cache did when this encoder was loaded.
    pub fn cache_status(&self) -> &CacheStatus {
        &self.cache
    }

    /// Whether the session runs from a mapped cache entry.
    pub fn is_mapped(&self) -> bool {
        self.entry.is_some()
    }

    /// The preprocessor.
    pub fn preprocessor(&self) -> &Preprocessor {
        &self.preprocessor
    }

    /// Encode a batch of preprocessed images: `pixels` holds `n` consecutive `[3, H, W]` blocks.
    pub fn encode_pixels(&self, pixels: &[f32], n: usize) -> Result<Embeddings> {
        let per = self.preprocessor.output_len();
        if pixels.len() != n * per {
            return Err(ModelError::BadInput(format!(
                "pixel buffer of {} values for {n} images; expected {n} x {per}",
                pixels.len()
            )));
        }
        let (h, w) = self.preprocessor.output_size();
        let mut data = Vec::with_capacity(n * self.dim);
        for chunk in pixels.chunks(self.max_batch * per) {
            let m = chunk.len() / per;
            let err = |e: ort::Error| ModelError::Onnx {
                path: self.path.clone(),
                reason: e.to_string(),
            };
            let t =
                TensorRef::from_array_view(([m, 3, h as usize, w as usize], chunk)).map_err(err)?;
            let mut session = self.session.lock().unwrap_or_else(|p| p.into_inner());
            let outputs = session
                .run(ort::inputs!["pixel_values" => t])
                .map_err(err)?;
            data.extend(take_embeddings(
                &self.path,
                &outputs["image_embeds"],
                m,
                self.dim,
            )?);
        }
        Ok(Embeddings {
            dim: self.dim,
            data,
        })
    }

    /// Preprocess (in parallel, with rayon) and encode decoded images.
    pub fn encode_images(&self, images: &[DynamicImage]) -> Result<Embeddings> {
        let per = self.preprocessor.output_len();
        let mut pixels = vec![0f32; images.len() * per];
        pixels
            .par_chunks_mut(per.max(1))
            .zip(images.par_iter())
            .for_each(|(slot, img)| self.preprocessor.pixel_values_into(img, slot));
        self.encode_pixels(&pixels, images.len())
    }

    /// Load (EXIF orientation applied), preprocess and encode image files.
    pub fn encode_paths<P: AsRef<Path> + Sync>(&self, paths: &[P]) -> Result<Embeddings> {
        let per = self.preprocessor.output_len();
        let mut pixels = vec![0f32; paths.len() * per];
        pixels
            .par_chunks_mut(per.max(1))
            .zip(paths.par_iter())
            .try_for_each(|(slot, p)| {
                let img = super::load_image(p)?;
                self.preprocessor.pixel_values_into(&img, slot);
                Ok::<_, ModelError>(())
            })?;
        self.encode_pixels(&pixels, paths.len())
    }
}

/// Check that a text and a vision encoder embed into the same space (same dimension).
pub fn check_same_space(text: &TextEncoder, vision: &VisionEncoder) -> Result<()> {
    if text.dim() != vision.dim() {
        return Err(ModelError::DimMismatch {
            what: format!(
                "{} embeds into {} dimensions but {} into {}",
                text.path.display(),
                text.dim(),
                vision.path.display(),
                vision.dim()
            ),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embeddings_rows() {
        let e = Embeddings {
            dim: 2,
            data: vec![1.0, 0.0, 0.0, 1.0, 0.6, 0.8],
        };
        assert_eq!(e.len(), 3);
        assert_eq!(e.row(2), &[0.6, 0.8]);
        assert_eq!(e.clone().into_rows().len(), 3);
        assert_eq!(Embeddings::default().len(), 0);
    }

    #[test]
    fn encoders_are_send_and_sync() {
        fn check<T: Send + Sync>() {}
        check::<TextEncoder>();
        check::<VisionEncoder>();
    }
}
