//! Persistent state of an index: the SQLite catalog (and, later, vectors and generations).
pub mod catalog;

pub use catalog::{Catalog, CatalogError};
