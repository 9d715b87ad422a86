//! How an index recognises its model without rehashing it: the canonical directory and a
//! signature of the model files' sizes and modification times. The content fingerprint
//! ([`super::ModelDir::fingerprint`]) is the real identity; this is the cheap check that lets
//! `locate` trust an unchanged directory without hashing hundreds of megabytes per query.
use std::path::Path;

use super::MODEL_FILES;

/// Where a model was found when an index was built, and the signature of its files then.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelLocation {
    /// The model directory (absolute).
    pub path: String,
    /// Signature of the model files' metadata ([`stat_signature`]).
    pub stat: String,
}

impl ModelLocation {
    /// The location of the model directory `dir` as it is now.
    pub fn of(dir: &Path) -> std::io::Result<ModelLocation> {
        let path = std::fs::canonicalize(dir)?;
        Ok(ModelLocation {
            stat: stat_signature(&path)?,
            path: path.display().to_string(),
        })
    }

    /// Whether `dir` is this location, unchanged since it was recorded.
    pub fn is_unchanged(&self, dir: &Path) -> bool {
        std::fs::canonicalize(dir).is_ok_and(|p| p.display().to_string() == self.path)
            && stat_signature(dir).is_ok_and(|s| s == self.stat)
    }
}

/// A signature of the model files' sizes and modification times (cheap to compute).
pub fn stat_signature(dir: &Path) -> std::io::Result<String> {
    let mut parts = Vec::new();
    for name in MODEL_FILES {
        let meta = std::fs::metadata(dir.join(name))?;
        let mtime = meta
            .modified()?
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        parts.push(format!("{name}:{}:{mtime}", meta.len()));
    }
    Ok(parts.join(";"))
}
