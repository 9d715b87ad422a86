//! Finding, checking and initialising ONNX Runtime (once per process).
//!
//! vlloc uses `ort` 2.0.0-rc.15 with `load-dynamic`: the ONNX Runtime shared library is loaded
//! at run time, not linked. It must be version 1.31.x, the release that `ort` rc.15 is built for;
//! `make ort` (tools/install_ort.py) puts 1.31.1 from the PyPI `onnxruntime` wheel into
//! `.deps/onnxruntime/lib/` of the checkout.
//!
//! Discovery order, first match wins:
//!
//! 1. `ORT_DYLIB_PATH`: the library file itself (a set but wrong path is an error, not skipped);
//! 2. the project's install, `.deps/onnxruntime/lib/libonnxruntime.so.1.31.1` (or `libonnxruntime.so`)
//!    under the crate's source directory (`CARGO_MANIFEST_DIR` at build time), then under the
//!    directories above the running executable (so `target/release/vlloc` of a moved checkout
//!    still finds its `.deps`), then next to the executable itself.
//!
//! The version is read from the library's `OrtGetApiBase()->GetVersionString()` before `ort`
//! uses it, so a missing or wrong library gives one [`ModelError::Runtime`] saying how to fix it.
//!
//! The GPU build (`--device cuda`, [`Device::Cuda`]) is found the same way with
//! `.deps/onnxruntime-gpu/` in place of `.deps/onnxruntime/` (`make ort-gpu` puts the PyPI
//! `onnxruntime-gpu` wheel's libraries there), `ORT_DYLIB_PATH` first. A process loads one
//! library, chosen by the device of its first encoder; a GPU device then needs that library to
//! have the CUDA execution provider, and the provider to load: otherwise a
//! [`ModelError::Device`] names what is missing. Nothing falls back to the CPU.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::environment::Environment;
use ort::ep::ExecutionProvider;

use super::{Device, ModelError, Result};

/// The ONNX Runtime version `make ort` installs.
pub const ORT_VERSION: &str = "1.31.1";
/// The ONNX Runtime minor version this build of `ort` needs (1.31.x).
pub const ORT_MINOR: u32 = ort::MINOR_VERSION;
/// The environment variable that names the library explicitly.
pub const ORT_DYLIB_ENV: &str = "ORT_DYLIB_PATH";
/// The directory under `.deps/` of the CPU build (`make ort`).
pub const CPU_DIR: &str = "onnxruntime";
/// The directory under `.deps/` of the GPU build (`make ort-gpu`).
pub const GPU_DIR: &str = "onnxruntime-gpu";

/// Where the library was found and its version.
#[derive(Debug, Clone)]
pub struct RuntimeInfo {
    /// The library file.
    pub path: PathBuf,
    /// Its version string, e.g. `1.31.1`.
    pub version: String,
    /// Whether it has the CUDA execution provider (the GPU build).
    pub cuda: bool,
}

static ENVIRONMENT: OnceLock<std::result::Result<(Environment, RuntimeInfo), InitError>> =
    OnceLock::new();

fn runtime_error(problem: String) -> ModelError {
    ModelError::Runtime {
        problem,
        wanted: ORT_VERSION,
        wanted_series: format!("1.{ORT_MINOR}.x"),
    }
}

fn lib_file_names() -> Vec<String> {
    let (prefix, suffix) = (std::env::consts::DLL_PREFIX, std::env::consts::DLL_SUFFIX);
    if cfg!(target_os = "macos") {
        vec![
            format!("{prefix}onnxruntime.{ORT_VERSION}{suffix}"),
            format!("{prefix}onnxruntime{suffix}"),
        ]
    } else if cfg!(windows) {
        vec![format!("onnxruntime{suffix}")]
    } else {
        vec![
            format!("{prefix}onnxruntime{suffix}.{ORT_VERSION}"),
            format!("{prefix}onnxruntime{suffix}"),
        ]
    }
}

/// The places searched after `ORT_DYLIB_PATH`, in order (the CPU build's).
pub fn search_paths() -> Vec<PathBuf> {
    search_paths_in(CPU_DIR)
}

/// The places searched after `ORT_DYLIB_PATH` for the build under `.deps/<dir>`, in order.
fn search_paths_in(dir: &str) -> Vec<PathBuf> {
    let mut roots = vec![PathBuf::from(env!("CARGO_MANIFEST_DIR"))];
    let exe_dir = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(Path::to_path_buf));
    if let Some(dir) = &exe_dir {
        roots.extend(dir.ancestors().map(Path::to_path_buf));
    }
    let mut out = Vec::new();
    for root in roots {
        for name in lib_file_names() {
            let p = root.join(".deps").join(dir).join("lib").join(name);
            if !out.contains(&p) {
                out.push(p);
            }
        }
    }
    if let (Some(dir), CPU_DIR) = (exe_dir, dir) {
        out.extend(lib_file_names().into_iter().map(|n| dir.join(n)));
    }
    out
}

/// Find the library by the discovery order (without loading it).
pub fn find_library() -> Result<PathBuf> {
    find_library_for(Device::Cpu)
}

/// Find the library a process whose first encoder runs on `device` loads: `ORT_DYLIB_PATH`,
/// else the CPU build for the CPU, the GPU build (`.deps/onnxruntime-gpu/`) for a GPU.
pub fn find_library_for(device: Device) -> Result<PathBuf> {
    if let Some(p) = std::env::var_os(ORT_DYLIB_ENV).filter(|p| !p.is_empty()) {
        let p = PathBuf::from(p);
        if !p.is_file() {
            return Err(runtime_error(format!(
                "{ORT_DYLIB_ENV}={} does not name a file",
                p.display()
            )));
        }
        return Ok(p);
    }
    if device.is_gpu() {
        let looked = search_paths_in(GPU_DIR);
        return looked.iter().find(|p| p.is_file()).cloned().ok_or_else(|| {
            device_error(
                device,
                format!(
                    "no GPU build of ONNX Runtime found: {ORT_DYLIB_ENV} is not set and there is no \
                     .deps/{GPU_DIR}/lib/{} in {} or above the executable. Run `make ort-gpu` \
                     (the onnxruntime-gpu {ORT_VERSION} wheel's libraries) or set {ORT_DYLIB_ENV} \
                     to the libonnxruntime of an onnxruntime-gpu {ORT_VERSION} install",
                    lib_file_names()[0],
                    env!("CARGO_MANIFEST_DIR")
                ),
            )
        });
    }
    search_paths()
        .into_iter()
        .find(|p| p.is_file())
        .ok_or_else(|| {
            runtime_error(format!(
                "no ONNX Runtime library found ({ORT_DYLIB_ENV} is not set and there is no \
             .deps/onnxruntime/lib/{} in {} or above the executable)",
                lib_file_names()[0],
                env!("CARGO_MANIFEST_DIR")
            ))
        })
}

/// Load the library just to read its version string (`OrtGetApiBase()->GetVersionString()`).
pub fn library_version(path: &Path) -> Result<String> {
    // SAFETY: loading ONNX Runtime runs its static initialisers, which have no preconditions;
    // the symbol is looked up with the C signature ONNX Runtime declares for it.
    unsafe {
        let lib = libloading::Library::new(path)
            .map_err(|e| runtime_error(format!("cannot load {}: {e}", path.display())))?;
        let get_base: libloading::Symbol<unsafe extern "C" fn() -> *const ort::sys::OrtApiBase> =
            lib.get(b"OrtGetApiBase").map_err(|_| {
                runtime_error(format!(
                    "{} is not ONNX Runtime (no OrtGetApiBase)",
                    path.display()
                ))
            })?;
        let base = get_base();
        if base.is_null() {
            return Err(runtime_error(format!(
                "{}: OrtGetApiBase returned null",
                path.display()
            )));
        }
        let v = ((*base).GetVersionString)();
        if v.is_null() {
            return Err(runtime_error(format!(
                "{}: no version string",
                path.display()
            )));
        }
        let version = std::ffi::CStr::from_ptr(v).to_string_lossy().into_owned();
        // Keep the library loaded: unloading ONNX Runtime is not supported by it.
        std::mem::forget(lib);
        Ok(version)
    }
}

fn check_version(path: &Path, version: &str) -> Result<()> {
    let mut parts = version.split('.');
    let major = parts.next().and_then(|s| s.parse::<u32>().ok());
    let minor = parts.next().and_then(|s| s.parse::<u32>().ok());
    if major == Some(1) && minor == Some(ORT_MINOR) {
        Ok(())
    } else {
        Err(runtime_error(format!(
            "{} is ONNX Runtime {version}, but this build of vlloc (ort {}) needs 1.{ORT_MINOR}.x",
            path.display(),
            "2.0.0-rc.15"
        )))
    }
}

fn device_error(device: Device, problem: String) -> ModelError {
    ModelError::Device {
        device: device.to_string(),
        problem,
    }
}

/// Find, check and initialise ONNX Runtime once; later calls return the same environment.
/// A program should set `ORT_DISABLE_TELEMETRY=1` before the first call, as the vlloc binary
/// does: ONNX Runtime reads it when the environment is created.
pub fn environment() -> Result<Environment> {
    init(Device::Cpu).map(|(env, _)| env)
}

/// The environment for sessions on `device`: initialised from the library for `device` if this
/// is the process's first use of ONNX Runtime; for a GPU, an error unless the library loaded has
/// the CUDA execution provider.
pub fn environment_for(device: Device) -> Result<Environment> {
    let (env, info) = init(device)?;
    if device.is_gpu() && !info.cuda {
        return Err(device_error(
            device,
            format!(
                "{} (ONNX Runtime {}) has no CUDA execution provider: it is the CPU build. Run \
                 `make ort-gpu` and use .deps/{GPU_DIR}/ (or set {ORT_DYLIB_ENV} to the libonnxruntime \
                 of onnxruntime-gpu {ORT_VERSION})",
                info.path.display(),
                info.version
            ),
        ));
    }
    Ok(env)
}

/// Checks that sessions can be put on `device` without building one: for a GPU, that the
/// library has the CUDA execution provider and that the provider and the CUDA libraries it
/// needs load. A missing GPU shows only when a session starts on it.
pub fn check_device(device: Device) -> Result<()> {
    let env = environment_for(device)?;
    if let Device::Cuda(n) = device {
        let builder = ort::session::Session::builder(&env)
            .map_err(|e| device_error(device, e.to_string()))?;
        cuda_provider(builder, n).map_err(|e| device_error(device, e))?;
    }
    Ok(())
}

/// `builder` with the CUDA execution provider on device `n`, registered so that a failure is
/// an error (never `ort`'s default of carrying on with the CPU).
pub(crate) fn cuda_provider(
    builder: ort::session::builder::SessionBuilder,
    n: u32,
) -> std::result::Result<ort::session::builder::SessionBuilder, String> {
    let id = i32::try_from(n).map_err(|_| format!("CUDA device {n} is out of range"))?;
    builder
        .with_execution_providers([ort::ep::CUDA::default()
            .with_device_id(id)
            .build()
            .error_on_failure()])
        .map_err(|e| {
            format!(
                "the CUDA execution provider did not load: {}. It needs the CUDA and cuDNN \
                 libraries onnxruntime-gpu {ORT_VERSION} was built for on the library path \
                 (LD_LIBRARY_PATH) and an NVIDIA driver",
                e.to_string().trim_end()
            )
        })
}

/// Where ONNX Runtime was loaded from and its version (initialising it if needed).
pub fn info() -> Result<RuntimeInfo> {
    init(Device::Cpu).map(|(_, info)| info)
}

fn init(device: Device) -> Result<(Environment, RuntimeInfo)> {
    let r = ENVIRONMENT.get_or_init(|| {
        let go = || -> Result<(Environment, RuntimeInfo)> {
            let path = find_library_for(device)?;
            let version = library_version(&path)?;
            check_version(&path, &version)?;
            let env = ort::init_from(&path)
                .map_err(|e| runtime_error(format!("cannot initialise {}: {e}", path.display())))?
                .with_name("vlloc")
                // Only what comes after creation: the environment's own event and device id
                // need ORT_DISABLE_TELEMETRY=1 before it, which the vlloc binary sets and a
                // program using this library must set itself.
                .with_telemetry(false)
                .build()
                .map_err(|e| runtime_error(format!("cannot create the environment: {e}")))?;
            let cuda = ort::ep::CUDA::is_available().unwrap_or(false);
            Ok((
                env,
                RuntimeInfo {
                    path,
                    version,
                    cuda,
                },
            ))
        };
        go().map_err(|e| match e {
            ModelError::Runtime { problem, .. } => InitError::Runtime(problem),
            ModelError::Device { device, problem } => InitError::Device(device, problem),
            other => InitError::Runtime(other.to_string()),
        })
    });
    match r {
        Ok((env, info)) => Ok((env.clone(), info.clone())),
        Err(InitError::Runtime(problem)) => Err(runtime_error(problem.clone())),
        Err(InitError::Device(device, problem)) => Err(ModelError::Device {
            device: device.clone(),
            problem: problem.clone(),
        }),
    }
}

/// Why the one initialisation failed, kept for every later call.
#[derive(Debug)]
enum InitError {
    Runtime(String),
    Device(String, String),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn version_check_accepts_only_the_matching_minor() {
        let p = Path::new("/x/libonnxruntime.so");
        assert!(check_version(p, "1.31.1").is_ok());
        assert!(check_version(p, "1.31.0").is_ok());
        let err = check_version(p, "1.22.0").unwrap_err().to_string();
        assert!(
            err.contains("1.22.0") && err.contains("make ort") && err.contains("ORT_DYLIB_PATH"),
            "{err}"
        );
        assert!(check_version(p, "2.31.0").is_err());
        assert!(check_version(p, "garbage").is_err());
    }

    #[test]
    fn search_paths_start_at_the_checkout() {
        let first = &search_paths()[0];
        assert!(
            first.starts_with(env!("CARGO_MANIFEST_DIR")),
            "{}",
            first.display()
        );
        assert!(
            first.ends_with(".deps/onnxruntime/lib/libonnxruntime.so.1.31.1")
                || !cfg!(target_os = "linux")
        );
    }
}
