//! The `vlloc` binary: the command line (`cli`), the HTTP server (`serve`) and the
//! benchmark command (`bench`) over the engine library (`vlloc`). These modules belong to the
//! binary crate, so the library cannot import them: the engine stays free of argument
//! parsing, printing and HTTP.
use std::process::ExitCode;

mod bench;
mod cli;
mod serve;

fn main() -> ExitCode {
    cli::main()
}
