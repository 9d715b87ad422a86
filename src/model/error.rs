//! Errors of the model module: each names the file and what is wrong with it.

use std::path::PathBuf;

/// What can go wrong opening a model, finding ONNX Runtime, or encoding.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ModelError {
    /// The model path is not a directory.
    #[error("model directory {dir} does not exist or is not a directory")]
    NotADirectory {
        /// The path given.
        dir: PathBuf,
    },
    /// A file of the layout is missing.
    #[error(
        "model directory {dir} is missing {files} (a model directory holds text_model.onnx, vision_model.onnx, \
         tokenizer.json, preprocessor_config.json and config.json, as tools/export_clip.py writes them)"
    )]
    MissingFile {
        /// The model directory.
        dir: PathBuf,
        /// The missing file names, comma-separated.
        files: String,
    },
    /// A JSON config (or tokenizer.json) is malformed or has unusable values.
    #[error("{path}: {reason}")]
    BadConfig {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// An ONNX file's inputs or outputs are not those of the layout.
    #[error("{path}: expected {expected}, found {found}")]
    BadSignature {
        /// The ONNX file.
        path: PathBuf,
        /// The signature the layout prescribes.
        expected: String,
        /// What the file has.
        found: String,
    },
    /// Two parts of the model disagree on the embedding dimension.
    #[error("embedding dimensions disagree: {what}")]
    DimMismatch {
        /// Which files disagree, with their dimensions.
        what: String,
    },
    /// ONNX Runtime could not be found, loaded or is the wrong version.
    #[error(
        "ONNX Runtime: {problem}. Run `make ort` (installs ONNX Runtime {wanted} into .deps/onnxruntime/) \
         or set ORT_DYLIB_PATH to a libonnxruntime of version {wanted_series}"
    )]
    Runtime {
        /// What went wrong.
        problem: String,
        /// The version `make ort` installs.
        wanted: &'static str,
        /// The accepted versions, as `1.31.x`.
        wanted_series: String,
    },
    /// The device asked for cannot run the towers (no GPU build of ONNX Runtime, no CUDA
    /// execution provider or libraries, no GPU); nothing falls back to the CPU.
    #[error("device {device}: {problem}")]
    Device {
        /// The device, as `cuda:0`.
        device: String,
        /// What is missing, and how to get it.
        problem: String,
    },
    /// ONNX Runtime failed to load a model or run it.
    #[error("{path}: ONNX Runtime: {reason}")]
    Onnx {
        /// The ONNX file.
        path: PathBuf,
        /// ONNX Runtime's message.
        reason: String,
    },
    /// An image could not be read or decoded.
    #[error("image {path}: {reason}")]
    Image {
        /// The image file.
        path: PathBuf,
        /// Why it could not be used.
        reason: String,
    },
    /// No `--model`, no `$VLLOC_MODEL`, and no bundled model where one is looked for.
    #[error(
        "no --model given, $VLLOC_MODEL is not set, and no bundled model was found (looked in {looked}); \
         pass --model DIR (a directory written by tools/export_clip.py)"
    )]
    NoModel {
        /// The places searched, comma-separated.
        looked: String,
    },
    /// Input to an encoder that it cannot take.
    #[error("{0}")]
    BadInput(String),
    /// Reading a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
}
