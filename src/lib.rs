//! vlloc: find where a person is in a mapped building from what they say about it.
//!
//! This library is the engine; the `vlloc` binary (src/main.rs: `cli`, `serve`, `bench`) is
//! its only front end, and the library never prints. Data flow (docs/architecture.md):
//!
//! ```text
//! dataset dir --dataset--> scans, views, edges, regions --graph--> all-pairs distances
//! panoramas --index (projection, model: CLIP vision)--> vectors --store--> catalog + segments
//! description --locate (model: CLIP text, search, rerank)--> ranked views --wire--> JSON
//! queries file --eval (locate's pieces)--> the paper's metrics          --output--> SVG map
//! ```
//!
//! Modules depend one way (tests/it/architecture.rs checks it): `dataset` (the
//! `vlloc-dataset` crate), `graph`, `model`, `projection` and `conversation` (pure text
//! functions for queries of several turns) import nothing else of the engine; `store` builds
//! on `graph` and `model`; `search` on `store`; `rerank` on `graph`; `locate`, `index` and
//! `eval` put them together; `session` keeps a conversation's turns encoded across
//! `locate`'s answers; `wire` is the JSON of `locate`.
#![warn(missing_docs)]
// The library never prints: warnings travel in return values and the binary prints them.
#![cfg_attr(not(test), deny(clippy::print_stdout, clippy::print_stderr))]

pub use vlloc_dataset as dataset;
pub mod calibrate;
pub mod contained;
pub mod conversation;
pub mod eval;
pub mod graph;
pub mod index;
pub mod locate;
pub mod model;
pub mod output;
pub mod projection;
pub mod rerank;
pub mod search;
pub mod session;
pub mod store;
pub mod wire;
