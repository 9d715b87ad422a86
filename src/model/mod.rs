//! CLIP models: the on-disk layout, the tokenizer, image preprocessing and the two encoders.
//!
//! A model is a directory in the layout that `tools/export_clip.py` writes from any Hugging Face
//! CLIP checkpoint (see `../shared/docs/design.md`, "Models"):
//!
//! ```text
//! text_model.onnx          input_ids i64 [b,s], attention_mask i64 [b,s] -> text_embeds f32 [b,d]
//! vision_model.onnx        pixel_values f32 [b,3,H,W]                      -> image_embeds f32 [b,d]
//! tokenizer.json           tokenizers format, CLIP BPE (bos 49406, eos 49407, 77 max)
//! preprocessor_config.json CLIPImageProcessor fields
//! config.json              projection_dim, logit_scale (the multiplier), max_position_embeddings, source
//! ```
//!
//! [`ModelDir::open`] checks that the files are there and reads the two JSON configs; nothing
//! loads ONNX Runtime until an encoder is built, and each command loads only the tower it needs
//! ([`ModelDir::text_encoder`] for queries, [`ModelDir::vision_encoder`] for indexing).
//! [`ModelDir::fingerprint`] is a content hash of the five files, so an index can refuse vectors
//! made by another model.
//!
//! Submodules: [`runtime`] (finding and initialising ONNX Runtime), [`tokenize`] (CLIP BPE with
//! the reference clean-up), [`preprocess`] (CLIPImageProcessor semantics), [`clip`] (encoders).
//! Tokenizing and preprocessing are pure and tested against transformers without ORT.

use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use serde::Deserialize;
use sha2::{Digest, Sha256};

pub mod bundled;
pub mod clip;
pub mod device;
mod error;
mod ftfy;
pub mod identity;
pub mod ort_cache;
pub mod text_cache;
#[rustfmt::skip]
mod ftfy_tables;
pub mod preprocess;
pub mod resample;
pub mod runtime;
pub mod tokenize;
mod tokenizer_file;

pub use clip::{Embeddings, EncoderOptions, TextEncoder, VisionEncoder};
pub use device::Device;
pub use error::ModelError;
pub use identity::ModelLocation;
pub use ort_cache::{CacheStatus, SessionCache};
pub use preprocess::{Preprocessor, PreprocessorConfig, load_image};
pub use tokenize::{ClipTokenizer, Tokens};

/// Result of the model module.
pub type Result<T, E = ModelError> = std::result::Result<T, E>;

/// The text tower's file name in a model directory.
pub const TEXT_MODEL: &str = "text_model.onnx";
/// The vision tower's file name in a model directory.
pub const VISION_MODEL: &str = "vision_model.onnx";
/// The tokenizer's file name in a model directory.
pub const TOKENIZER: &str = "tokenizer.json";
/// The image preprocessor's settings file in a model directory.
pub const PREPROCESSOR_CONFIG: &str = "preprocessor_config.json";
/// The model's own settings file in a model directory.
pub const CONFIG: &str = "config.json";

/// Every file of the layout, in the order the fingerprint hashes them.
pub const MODEL_FILES: [&str; 5] = [
    CONFIG,
    PREPROCESSOR_CONFIG,
    TOKENIZER,
    TEXT_MODEL,
    VISION_MODEL,
];

/// `config.json` of a model directory (other fields are ignored).
#[derive(Debug, Clone, Deserialize)]
pub struct ModelConfig {
    /// Dimension of the joint embedding space (both towers' output size).
    pub projection_dim: usize,
    /// The logit multiplier: exp of CLIP's trained `logit_scale` parameter (100 for OpenAI CLIP).
    pub logit_scale: f32,
    /// The text tower's context length (77 for CLIP).
    pub max_position_embeddings: usize,
    /// Where the weights came from (a hub id, a path, or `random-init:...`).
    #[serde(default)]
    pub source: Option<String>,
    /// A short name for the model, if the exporter gave one.
    #[serde(default)]
    pub name: Option<String>,
    /// Start-of-text token id.
    #[serde(default = "default_bos")]
    pub bos_token_id: u32,
    /// End-of-text token id (the text tower pools at its first occurrence).
    #[serde(default = "default_eos")]
    pub eos_token_id: u32,
    /// Padding id used when a batch pads shorter descriptions (HF pads CLIP with EOS).
    #[serde(default)]
    pub pad_token_id: Option<u32>,
    /// `"int8"` for a model quantised by `tools/quantize_model.py`, absent (fp32) otherwise.
    #[serde(default)]
    pub precision: Option<String>,
}

impl ModelConfig {
    /// Whether a text's vector depends on the texts batched with it: int8 towers quantise
    /// their activations with one range over the whole batch; fp32 ones mask the padding.
    pub fn batch_dependent(&self) -> bool {
        self.precision.as_deref().is_some_and(|p| p != "fp32")
    }
}

fn default_bos() -> u32 {
    49406
}
fn default_eos() -> u32 {
    49407
}

/// An opened model directory: its configs, validated, and lazily its fingerprint.
#[derive(Debug)]
pub struct ModelDir {
    path: PathBuf,
    config: ModelConfig,
    preprocessor: PreprocessorConfig,
    fingerprint: OnceLock<String>,
}

impl ModelDir {
    /// Open a model directory: all five files must exist and both JSON configs must parse and
    /// make sense. Loads no ONNX file.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        if !path.is_dir() {
            return Err(ModelError::NotADirectory { dir: path });
        }
        let missing: Vec<&str> = MODEL_FILES
            .iter()
            .copied()
            .filter(|f| !path.join(f).is_file())
            .collect();
        if !missing.is_empty() {
            return Err(ModelError::MissingFile {
                dir: path,
                files: missing.join(", "),
            });
        }
        let config_path = path.join(CONFIG);
        let config: ModelConfig = read_json(&config_path)?;
        let bad = |reason: String| ModelError::BadConfig {
            path: config_path.clone(),
            reason,
        };
        if config.projection_dim == 0 {
            return Err(bad("projection_dim must be positive".into()));
        }
        if !(config.logit_scale.is_finite() && config.logit_scale > 0.0) {
            return Err(bad(format!(
                "logit_scale must be the positive multiplier exp(t) (100 for OpenAI CLIP), got {}",
                config.logit_scale
            )));
        }
        if config.max_position_embeddings < 2 {
            return Err(bad(format!(
                "max_position_embeddings must be at least 2 (bos + eos), got {}",
                config.max_position_embeddings
            )));
        }
        let preprocessor = PreprocessorConfig::from_file(&path.join(PREPROCESSOR_CONFIG))?;
        Ok(Self {
            path,
            config,
            preprocessor,
            fingerprint: OnceLock::new(),
        })
    }

    /// The directory.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Path of one of the layout's files (see [`MODEL_FILES`]).
    pub fn file(&self, name: &str) -> PathBuf {
        self.path.join(name)
    }

    /// `config.json`.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// `preprocessor_config.json`.
    pub fn preprocessor_config(&self) -> &PreprocessorConfig {
        &self.preprocessor
    }

    /// Embedding dimension (`projection_dim`).
    pub fn dim(&self) -> usize {
        self.config.projection_dim
    }

    /// The logit multiplier (exp of the trained parameter; 100 for OpenAI CLIP).
    pub fn logit_scale(&self) -> f32 {
        self.config.logit_scale
    }

    /// The model's name: `name` from config.json, else `source`, else the directory's name.
    pub fn name(&self) -> String {
        self.config
            .name
            .clone()
            .or_else(|| self.config.source.clone())
            .or_else(|| {
                self.path
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
            })
            .unwrap_or_else(|| "clip".into())
    }

    /// Hex sha256 over the five files (each framed by its name and length), computed once.
    /// Reads every byte of both towers (about 0.6 GB for ViT-B/32).
    pub fn fingerprint(&self) -> Result<&str> {
        if let Some(f) = self.fingerprint.get() {
            return Ok(f);
        }
        let mut hasher = Sha256::new();
        hasher.update(b"vlloc-model-fingerprint-v1\0");
        let mut buf = vec![0u8; 1 << 20];
        for name in MODEL_FILES {
            let path = self.file(name);
            let io = |source| ModelError::Io {
                path: path.clone(),
                source,
            };
            let mut file = File::open(&path).map_err(io)?;
            let len = file.metadata().map_err(io)?.len();
            hasher.update(name.as_bytes());
            hasher.update([0]);
            hasher.update(len.to_le_bytes());
            loop {
                let n = file.read(&mut buf).map_err(io)?;
                if n == 0 {
                    break;
                }
                hasher.update(&buf[..n]);
            }
        }
        let hex = hex::encode(hasher.finalize());
        Ok(self.fingerprint.get_or_init(|| hex))
    }

    /// The CLIP tokenizer of this model (`tokenizer.json`, ids checked against config.json).
    pub fn tokenizer(&self) -> Result<ClipTokenizer> {
        ClipTokenizer::from_model_dir(self)
    }

    /// The image preprocessor of this model (`preprocessor_config.json`).
    pub fn preprocessor(&self) -> Preprocessor {
        Preprocessor::from_config(&self.preprocessor)
    }

    /// Load the text tower (and its tokenizer). Queries need only this.
    pub fn text_encoder(&self, options: &EncoderOptions) -> Result<TextEncoder> {
        TextEncoder::load(self, options)
    }

    /// Load the vision tower (and its preprocessor). Indexing needs only this.
    pub fn vision_encoder(&self, options: &EncoderOptions) -> Result<VisionEncoder> {
        VisionEncoder::load(self, options)
    }
}

/// The most a model directory's JSON file (config, preprocessor config, tokenizer) may hold:
/// CLIP's tokenizer.json is about 4 MB, its configs a few KB.
pub(crate) const MAX_MODEL_JSON: u64 = 64 << 20;

/// The bytes of a model directory's JSON file, read within [`MAX_MODEL_JSON`] and only if it
/// is a regular file.
pub(crate) fn read_model_json_bytes(path: &Path) -> Result<Vec<u8>> {
    use crate::dataset::bounded::{BoundedReadError, read_bounded};
    read_bounded(path, MAX_MODEL_JSON).map_err(|e| match e {
        BoundedReadError::Io(source) => ModelError::Io {
            path: path.to_path_buf(),
            source,
        },
        BoundedReadError::NotRegular => ModelError::BadConfig {
            path: path.to_path_buf(),
            reason: "not a regular file".into(),
        },
        BoundedReadError::TooLarge { bytes } => ModelError::BadConfig {
            path: path.to_path_buf(),
            reason: format!(
                "{bytes} bytes, over the {} MiB limit of a model JSON file",
                MAX_MODEL_JSON >> 20
            ),
        },
    })
}

pub(crate) fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let bytes = read_model_json_bytes(path)?;
    serde_json::from_slice(&bytes).map_err(|e| ModelError::BadConfig {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

/// L2-normalise a vector in place (a zero vector stays zero).
pub fn l2_normalize(v: &mut [f32]) {
    let norm = v
        .iter()
        .map(|x| f64::from(*x) * f64::from(*x))
        .sum::<f64>()
        .sqrt();
    if norm > 0.0 {
        let inv = (1.0 / norm) as f32;
        v.iter_mut().for_each(|x| *x *= inv);
    }
}
