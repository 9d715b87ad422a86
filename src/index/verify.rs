//! `vlloc verify`: every check of an index directory in one report, the store's
//! ([`crate::store::verify`]: catalog and segments) and the HNSW graphs'
//! ([`crate::search::hnsw::verify`]). Read-only: verifying writes nothing, takes no lock,
//! and may run beside a reader or a writer.
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::search::hnsw::verify::verify_graphs;
use crate::store::StoreError;
use crate::store::verify::{Finding, Severity, verify_store};

/// What `vlloc verify` checked and found.
#[derive(Debug, Clone, Serialize)]
pub struct VerifyReport {
    /// The index directory.
    pub index: PathBuf,
    /// The live (last committed) generation, if the catalog could tell.
    pub live_generation: Option<i64>,
    /// Segments the catalog records, each checked.
    pub segments: usize,
    /// Rows in those whose header could be read.
    pub rows: u64,
    /// Their bytes.
    pub bytes: u64,
    /// HNSW graphs loaded and checked.
    pub graphs: usize,
    /// Findings that are problems.
    pub problems: usize,
    /// Findings that are warnings.
    pub warnings: usize,
    /// Everything found, problems first, then in the order found.
    pub findings: Vec<Finding>,
}

impl VerifyReport {
    /// Whether nothing is wrong (warnings allowed).
    pub fn ok(&self) -> bool {
        self.problems == 0
    }
}

/// Checks the index directory `root`. An error only when it is not an index at all
/// (see [`verify_store`]); whatever is wrong inside one is in the report.
pub fn verify(root: &Path) -> Result<VerifyReport, StoreError> {
    if !root.is_dir() {
        return Err(StoreError::Invalid(format!(
            "{}: no such index directory",
            root.display()
        )));
    }
    let mut store = verify_store(root)?;
    let graphs = verify_graphs(root, store.live.as_ref(), &mut store.findings);
    let mut findings = store.findings.0;
    findings.sort_by_key(|f| f.severity);
    let problems = findings
        .iter()
        .filter(|f| f.severity == Severity::Problem)
        .count();
    Ok(VerifyReport {
        index: root.to_path_buf(),
        live_generation: store.live_generation,
        segments: store.segments,
        rows: store.rows,
        bytes: store.bytes,
        graphs,
        problems,
        warnings: findings.len() - problems,
        findings,
    })
}
