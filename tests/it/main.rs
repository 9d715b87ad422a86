//! vlloc's integration tests: one binary, topic modules, a shared harness in `util`.
mod util;

mod malformed;
mod mp3d;
