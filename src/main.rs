//! The `vlloc` binary: parse arguments, run one command, map errors to exit codes.
use std::process::ExitCode;

fn main() -> ExitCode {
    vlloc::cli::main()
}
