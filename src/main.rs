//! The `vlloc` binary: the command line (`cli`), the HTTP server (`serve`) and the
//! benchmark command (`bench`) over the engine library (`vlloc`). These modules belong to the
//! binary crate, so the library cannot import them: the engine stays free of argument
//! parsing, printing and HTTP.
use std::process::ExitCode;

mod bench;
mod cli;
mod serve;

fn main() -> ExitCode {
    opt_out_of_runtime_telemetry();
    cli::main()
}

/// ONNX Runtime 1.31's Linux build logs a `ProcessInfo` telemetry event, and writes a device id
/// and an upload queue under `~/.cache/Microsoft/DeveloperTools/`, when its environment is
/// created, before `DisableTelemetryEvents` (the library's `with_telemetry(false)`) can take
/// effect; only `ORT_DISABLE_TELEMETRY=1`, read at that moment, turns all of it off. A value the
/// user set is left as it is; the warm process and servers vlloc starts inherit it.
fn opt_out_of_runtime_telemetry() {
    const VAR: &str = "ORT_DISABLE_TELEMETRY";
    if std::env::var_os(VAR).is_none() {
        // SAFETY: the first thing main does, before any thread exists to read the environment.
        unsafe { std::env::set_var(VAR, "1") };
    }
}
