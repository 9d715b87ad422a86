//! vlloc's integration tests: one binary, topic modules, a shared harness in `util`.
mod util;

mod architecture;
mod asking;
mod browser;
mod demo_model;
mod device;
mod embed;
mod eval;
mod hnsw;
mod index;
mod locate;
mod malformed;
mod model;
mod model_cache;
mod mp3d;
mod negation;
mod quantized;
mod serve;
mod sessions;
mod shard;
mod synth;
mod verify;
mod warm;
