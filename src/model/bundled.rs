//! The default model: what `--model` means when it is not given.
//!
//! The checkout ships `models/demo`, a small CLIP trained only on `vlloc synth` buildings (see
//! its README). Commands that take `--model` fall back to it so that a fresh clone works end to
//! end, and the CLI says so on stderr ([`bundled_notice`]), because that model knows nothing
//! of real buildings.
//!
//! Looked up in order: `$VLLOC_MODEL`, then `models/demo` in the directories above the
//! executable (so `target/release/vlloc` finds the checkout's), then in the source checkout the
//! binary was built from.

use std::path::{Path, PathBuf};

use super::ModelError;

/// Environment variable naming the model used when `--model` is not given.
pub const MODEL_ENV: &str = "VLLOC_MODEL";

/// The bundled model's path relative to the checkout.
pub const BUNDLED_MODEL: &str = "models/demo";

/// A model's recommended view mode, one line (`pano`, `squash`, `crops:K:FOV`).
pub const VIEW_MODE_FILE: &str = "view_mode";

/// The places searched after `$VLLOC_MODEL`, in order.
pub fn search_paths() -> Vec<PathBuf> {
    let mut roots: Vec<PathBuf> = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(Path::to_path_buf))
        .map(|dir| dir.ancestors().map(Path::to_path_buf).collect())
        .unwrap_or_default();
    roots.push(PathBuf::from(env!("CARGO_MANIFEST_DIR")));
    let mut out: Vec<PathBuf> = Vec::new();
    for root in roots {
        let p = root.join(BUNDLED_MODEL);
        if !out.contains(&p) {
            out.push(p);
        }
    }
    out
}

/// The model a command runs on, and whether it is the bundled demo model (the CLI then says
/// so on stderr, because that model knows nothing of real buildings).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChosenModel {
    /// The model directory.
    pub path: PathBuf,
    /// Found by the fallback search, not named by `--model` or `$VLLOC_MODEL`.
    pub bundled: bool,
}

/// What the CLI says when it falls back to the bundled model.
pub fn bundled_notice(path: &Path) -> String {
    format!(
        "no --model: using the bundled demo model {} (trained on synthetic buildings only; for \
         real scans export CLIP with tools/export_clip.py and pass --model)",
        path.display()
    )
}

/// The model to use: `explicit` if given, else the default. The error says where it looked.
pub fn resolve(explicit: Option<&Path>) -> Result<ChosenModel, ModelError> {
    let named = |path: PathBuf| ChosenModel {
        path,
        bundled: false,
    };
    if let Some(p) = explicit {
        return Ok(named(p.to_path_buf()));
    }
    if let Some(p) = std::env::var_os(MODEL_ENV).filter(|p| !p.is_empty()) {
        return Ok(named(PathBuf::from(p)));
    }
    let candidates = search_paths();
    if let Some(found) = candidates.iter().find(|p| p.join(super::CONFIG).is_file()) {
        return Ok(ChosenModel {
            path: found.clone(),
            bundled: true,
        });
    }
    let looked: Vec<String> = candidates.iter().map(|p| p.display().to_string()).collect();
    Err(ModelError::NoModel {
        looked: looked.join(", "),
    })
}

/// The view mode a model directory recommends (its `view_mode` file), if it has one.
pub fn recommended_view_mode(model: &Path) -> Result<Option<String>, ModelError> {
    let path = model.join(VIEW_MODE_FILE);
    match std::fs::read_to_string(&path) {
        Ok(s) => Ok(Some(s.trim().to_string()).filter(|s| !s.is_empty())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(source) => Err(ModelError::Io { path, source }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn explicit_model_wins() {
        let p = Path::new("/some/model");
        assert_eq!(resolve(Some(p)).unwrap().path, p);
    }

    #[test]
    fn search_paths_include_the_source_checkout_once() {
        // Last, unless the executable lives inside the checkout (target/...): then it is
        // already among the executable's ancestors and not repeated.
        let paths = search_paths();
        let checkout = Path::new(env!("CARGO_MANIFEST_DIR")).join(BUNDLED_MODEL);
        assert_eq!(paths.iter().filter(|p| **p == checkout).count(), 1);
        let exe = std::env::current_exe().unwrap();
        if !exe.starts_with(env!("CARGO_MANIFEST_DIR")) {
            assert_eq!(paths.last().unwrap(), &checkout);
        }
    }

    #[test]
    fn recommended_view_mode_reads_one_trimmed_line() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(recommended_view_mode(dir.path()).unwrap(), None);
        std::fs::write(dir.path().join(VIEW_MODE_FILE), "squash\n").unwrap();
        assert_eq!(
            recommended_view_mode(dir.path()).unwrap().as_deref(),
            Some("squash")
        );
    }
}
