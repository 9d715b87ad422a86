//! Errors of the index store: every variant names the file it is about.
use std::path::PathBuf;

/// An index could not be read or written.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StoreError {
    /// The file could not be opened, read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What the operating system said.
        source: std::io::Error,
    },
    /// The file is damaged or is not a vlloc vector file.
    #[error("{}: corrupt index file: {reason}", path.display())]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The file was written in a format version this vlloc does not read.
    #[error("{}: vector file format version {found}, this vlloc reads version {supported}", path.display())]
    FormatVersion {
        /// The file.
        path: PathBuf,
        /// Version in the file.
        found: u32,
        /// Version this binary reads.
        supported: u32,
    },
    /// Vectors of another model than the index was built with.
    #[error(
        "{}: this index was built with model {index_model} (fingerprint {index_fingerprint}); \
         the model given is {given_model} (fingerprint {given_fingerprint}). Use the index's \
         model, or build a new index in another directory with --index",
        path.display()
    )]
    ModelMismatch {
        /// The index directory.
        path: PathBuf,
        /// Name of the index's model.
        index_model: String,
        /// Fingerprint of the index's model.
        index_fingerprint: String,
        /// Name of the model given.
        given_model: String,
        /// Fingerprint of the model given.
        given_fingerprint: String,
    },
    /// Another process is writing this index.
    #[error("{}: another `vlloc index` is writing this index (lock held); wait for it to finish", path.display())]
    Locked {
        /// The index directory (its lock is an flock on the directory itself).
        path: PathBuf,
    },
    /// A bundle (`vlloc index --bundle`) is unfinished, damaged or cannot be written.
    #[error("{}: {reason}", path.display())]
    Bundle {
        /// The bundle directory or the file concerned.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The catalog failed.
    #[error(transparent)]
    Catalog(#[from] crate::store::catalog::CatalogError),
    /// A request the data cannot satisfy (wrong dimension, unknown scan ...).
    #[error("{0}")]
    Invalid(String),
}

impl StoreError {
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        StoreError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    pub(crate) fn corrupt(path: &std::path::Path, reason: impl Into<String>) -> Self {
        StoreError::Corrupt {
            path: path.to_path_buf(),
            reason: reason.into(),
        }
    }
}
