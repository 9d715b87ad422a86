//! Persistent state of an index directory: the SQLite catalog and memory-mapped vector files.
pub mod bundle;
pub mod catalog;
mod error;
pub mod failpoint;
pub mod fs;
pub mod index_dir;
pub mod kernels;
pub mod synthetic;
pub mod vectors;
pub mod verify;

pub use catalog::{Catalog, CatalogError};
pub use error::StoreError;
