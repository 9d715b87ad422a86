//! vlloc: find where a person is in a mapped building from what they say about it.
//!
//! Data flow (see `../shared/docs/design.md`):
//!
//! ```text
//! dataset dir (Matterport3D layout) --dataset--> scans, views, edges, regions
//!        --graph--> all-pairs shortest-path distances per scan
//!        --store--> SQLite catalog (+ vector store, later)
//! ```
//!
//! Modules depend one way: `dataset`, `graph` -> `store`; nothing imports `cli`.
#![warn(missing_docs)]

pub use vlloc_dataset as dataset;
pub mod eval;
pub mod graph;
pub mod index;
pub mod locate;
pub mod model;
pub mod output;
pub mod projection;
pub mod rerank;
pub mod search;
pub mod store;
pub mod wire;
