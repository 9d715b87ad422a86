//! Fuzzing of vlloc's parsers of outside data, on the stable toolchain, inside `cargo test`.
//!
//! A [`Target`] feeds bytes to one real parser (a connectivity file, a `.house` file, a
//! query file, a vector file header, an HNSW manifest, a panorama image; the HTTP request
//! head and the `POST /locate` body have their targets in the binary's `serve` module) and
//! panics when the parser breaks what its documentation promises: an accepted input must
//! satisfy the documented invariants, a refused one must get an error naming the file.
//! [`driver::fuzz`] first replays every file of the target's corpus (`fuzz/corpus/<name>/`),
//! then mutates those inputs for a bounded time; a panic, an allocation over
//! [`alloc::LIMIT`] (in binaries that install [`alloc::LimitedAlloc`]) or a slow input is a
//! [`Crash`], whose input is saved under `target/fuzz-crashes/<name>/`. How to run it and how
//! to keep a crash in the corpus: docs/fuzzing.md.
#![deny(clippy::print_stdout, clippy::print_stderr)]
#![warn(missing_docs)]

pub mod alloc;
pub mod driver;
mod mutate;
pub mod targets;

pub use driver::{Crash, Outcome, Report, Settings, Target, fuzz};
