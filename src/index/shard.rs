//! Sharded indexing: `vlloc index --shard I/N --bundle DIR` encodes one shard's scans into a
//! bundle ([`crate::store::bundle`]) instead of a generation, so that N processes (a Ray task
//! each, on any machine that sees the dataset) can index one dataset and `vlloc merge`
//! commits their bundles together.
//!
//! A scan belongs to shard `u64::from_be_bytes(sha256(id)[0..8]) % N` (the id's UTF-8 bytes;
//! [`shard_of`]), which depends on nothing but the id and N: the same on every platform and
//! Rust version, and easy to reproduce elsewhere (Python:
//! `int.from_bytes(hashlib.sha256(id.encode()).digest()[:8], "big") % n`).
//!
//! A rerun into the same directory resumes an unfinished bundle (scans already written are
//! reused), is a no-op on a finished bundle of the same job (same model, view mode, dtype,
//! shard, scans, metadata and image contents: every image is read and hashed again, none
//! encoded), and is refused on a finished bundle of another job: bundles are immutable.
use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;
use sha2::{Digest, Sha256};

use super::prepare::read_panorama;
use super::{
    IndexError, IndexOptions, Progress, ViewCounts, check_batch, encode_scans, index_config,
};
use crate::dataset::Dataset;
use crate::dataset::panorama::Lookup;
use crate::model::ModelDir;
pub use crate::store::bundle::Shard;
use crate::store::bundle::{Bundle, BundleWriter};
use crate::store::catalog::content_hash;
use crate::store::index_dir::{Failure, IndexConfig};

pub use crate::store::bundle::MAX_SHARDS;

/// Parses `I/N`: shard I (0-based) of N, with 1 <= N <= [`MAX_SHARDS`] and I < N.
pub fn parse_shard(s: &str) -> Result<Shard, String> {
    let usage = "expected I/N: shard I (0-based) of N shards, e.g. 0/4";
    let (i, n) = s.split_once('/').ok_or_else(|| format!("{s:?}: {usage}"))?;
    let number = |t: &str| {
        t.trim()
            .parse::<u32>()
            .map_err(|_| format!("{s:?}: {t:?} is not a whole number; {usage}"))
    };
    let (index, count) = (number(i)?, number(n)?);
    if !(1..=MAX_SHARDS).contains(&count) {
        return Err(format!(
            "{s:?}: {count} shards is out of range: 1 to {MAX_SHARDS}"
        ));
    }
    if index >= count {
        return Err(format!(
            "{s:?}: shard {index} does not exist: shards are numbered 0 to {} of {count}",
            count - 1
        ));
    }
    Ok(Shard { index, count })
}

/// The shard of `count` that scan `id` belongs to (see the module docs).
pub fn shard_of(id: &str, count: u32) -> u32 {
    let digest = Sha256::digest(id.as_bytes());
    let mut first = [0u8; 8];
    first.copy_from_slice(&digest[..8]);
    (u64::from_be_bytes(first) % u64::from(count.max(1))) as u32
}

/// The scans of `scans` in `shard`, in their order (all of them without a shard).
pub fn select(scans: &[String], shard: Option<Shard>) -> Vec<String> {
    scans
        .iter()
        .filter(|id| shard.is_none_or(|s| shard_of(id, s.count) == s.index))
        .cloned()
        .collect()
}

/// What `vlloc index --bundle` did.
#[derive(Debug, Clone, Serialize)]
pub struct BundleSummary {
    /// The bundle directory.
    pub bundle: PathBuf,
    /// The shard, if the scans were chosen by one.
    pub shard: Option<Shard>,
    /// True when the directory already held this finished bundle and nothing was written.
    pub already_complete: bool,
    /// Scans in the bundle.
    pub scans: usize,
    /// Scans reused from an earlier, killed run into the same directory.
    pub resumed: usize,
    /// What became of their views (skipped: their vectors were in the directory already).
    #[serde(flatten)]
    pub counts: ViewCounts,
    /// Wall time, seconds.
    pub seconds: f64,
    /// Encoded views per second.
    pub views_per_second: f64,
    /// Problems that did not stop the run. Not in the JSON summary.
    #[serde(skip)]
    pub warnings: Vec<String>,
}

/// Encodes the scans of `options.scans` that are in `shard` (all of them without one) into
/// a bundle at `bundle`; `options.index` is not used.
pub fn run(
    options: &IndexOptions,
    bundle: &Path,
    shard: Option<Shard>,
    progress: &dyn Progress,
) -> Result<BundleSummary, IndexError> {
    let started = Instant::now();
    check_batch(options)?;
    let dataset = Dataset::open(&options.data)?;
    let model = ModelDir::open(&options.model)?;
    super::check_device(&model, options)?;
    let config = index_config(&model, options)?;
    let ids = select(&options.scans, shard);
    let scans = ids
        .iter()
        .map(|id| dataset.load_scan(id))
        .collect::<Result<Vec<_>, _>>()?;
    let mut summary = BundleSummary {
        bundle: bundle.to_path_buf(),
        shard,
        already_complete: false,
        scans: scans.len(),
        resumed: 0,
        counts: ViewCounts::default(),
        seconds: 0.0,
        views_per_second: 0.0,
        warnings: Vec::new(),
    };
    if bundle.join(crate::store::bundle::MANIFEST_FILE).exists() {
        let finished = Bundle::open(bundle)?;
        check_same_job(&finished, &config, shard, &dataset, &scans)?;
        summary.already_complete = true;
        let views = scans.iter().map(|s| s.views.len()).sum();
        summary.counts = ViewCounts::new(views, 0, bundle_failures(&finished));
        // What a run killed after its manifest left: no part of the bundle.
        if let Err(e) = crate::store::bundle::remove_journal(bundle) {
            summary.warnings.push(e);
        }
        summary.seconds = started.elapsed().as_secs_f64();
        return Ok(summary);
    }
    let location = crate::model::ModelLocation::of(&options.model).ok();
    let mut writer = BundleWriter::begin(bundle, config, shard, location)?;
    let done = match encode_scans(&mut writer, &dataset, &model, &scans, options, progress) {
        Ok(done) => done,
        // Strict's own message speaks of an index's previous generation.
        Err(IndexError::Strict { failures }) => {
            let f = &failures[0];
            return Err(IndexError::Store(crate::store::StoreError::Bundle {
                path: bundle.to_path_buf(),
                reason: format!(
                    "--strict: {} view(s) have no usable panorama (first: {} {} {}: {}); the bundle is not finished (no manifest), and a rerun resumes it",
                    failures.len(),
                    f.scan,
                    f.view,
                    f.path.as_deref().unwrap_or("-"),
                    f.reason
                ),
            }));
        }
        Err(e) => return Err(e),
    };
    summary.resumed = writer.resumed();
    summary.warnings = writer.finish()?;
    summary.counts = done;
    summary.seconds = started.elapsed().as_secs_f64();
    summary.views_per_second = summary.counts.indexed as f64 / summary.seconds.max(1e-9);
    Ok(summary)
}

fn bundle_failures(bundle: &Bundle) -> Vec<Failure> {
    bundle
        .manifest()
        .scans
        .iter()
        .flat_map(|e| {
            e.failures.iter().map(|f| Failure {
                scan: e.scan.id.clone(),
                view: f.view.clone(),
                path: f.path.clone(),
                reason: f.reason.clone(),
            })
        })
        .collect()
}

/// Whether a finished bundle is what this run would write; an error says the first
/// difference.
fn check_same_job(
    bundle: &Bundle,
    config: &IndexConfig,
    shard: Option<Shard>,
    dataset: &Dataset,
    scans: &[crate::dataset::Scan],
) -> Result<(), IndexError> {
    let refuse = |what: String| {
        IndexError::Store(crate::store::StoreError::Bundle {
            path: bundle.root().to_path_buf(),
            reason: format!(
                "already a finished bundle, of another job ({what}); bundles are immutable: write this one to another --bundle directory"
            ),
        })
    };
    let b = bundle.config();
    if b.model.fingerprint != config.model.fingerprint {
        return Err(refuse(format!(
            "it holds model {} ({}), this run's is {} ({})",
            b.model.name, b.model.fingerprint, config.model.name, config.model.fingerprint
        )));
    }
    if b.view_mode != config.view_mode || b.dtype != config.dtype {
        return Err(refuse(format!(
            "it holds view mode {} as {}, this run asks for {} as {}",
            b.view_mode, b.dtype, config.view_mode, config.dtype
        )));
    }
    let m = bundle.manifest();
    if m.shard != shard {
        let show = |s: Option<Shard>| s.map_or("no shard".to_string(), |s| format!("shard {s}"));
        return Err(refuse(format!(
            "it holds {}, this run asks for {}",
            show(m.shard),
            show(shard)
        )));
    }
    let held: Vec<&str> = m.scans.iter().map(|e| e.scan.id.as_str()).collect();
    let wanted: Vec<&str> = scans.iter().map(|s| s.id.as_str()).collect();
    if held != wanted {
        return Err(refuse(format!(
            "it holds scans {}, this run's are {}",
            held.join(","),
            wanted.join(",")
        )));
    }
    for (i, (entry, scan)) in m.scans.iter().zip(scans).enumerate() {
        // A damaged bundle is no finished job: say so now rather than at the merge.
        bundle.verify_scan(i)?;
        if entry.content_hash != content_hash(scan) {
            return Err(refuse(format!(
                "the metadata of scan {} has changed",
                scan.id
            )));
        }
        let lookups = dataset.panoramas(scan)?;
        let hashes: Vec<Option<String>> = lookups
            .par_iter()
            .map(|l| match l {
                Lookup::Found(pano) => read_panorama(pano).ok().map(|r| r.hash),
                _ => None,
            })
            .collect();
        for (layout, hash) in entry.views.iter().zip(&hashes) {
            if layout.content_hash != *hash {
                return Err(refuse(format!(
                    "the images of view {} of scan {} have changed",
                    layout.view, scan.id
                )));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_parse_with_bounds() {
        assert_eq!(parse_shard("0/1").unwrap(), Shard { index: 0, count: 1 });
        assert_eq!(parse_shard("3/4").unwrap(), Shard { index: 3, count: 4 });
        for (bad, says) in [
            ("4/4", "shard 4 does not exist"),
            ("0/0", "out of range"),
            ("0/65537", "out of range"),
            ("1", "expected I/N"),
            ("a/2", "not a whole number"),
            ("-1/2", "not a whole number"),
        ] {
            let e = parse_shard(bad).unwrap_err();
            assert!(e.contains(says), "{bad}: {e}");
        }
    }

    #[test]
    fn the_shard_of_a_scan_is_fixed_by_its_id() {
        // Pinned values: the assignment must never change between versions or platforms
        // (Python: int.from_bytes(hashlib.sha256(b"gZ6f7yhEvPG").digest()[:8], "big") % n).
        assert_eq!(shard_of("gZ6f7yhEvPG", 1), 0);
        let pinned: Vec<u32> = ["gZ6f7yhEvPG", "YmJkqBEsHnH", "GdvgFV5R1Z5"]
            .iter()
            .map(|id| shard_of(id, 10))
            .collect();
        assert_eq!(pinned, PINNED_10);
        let ids: Vec<String> = (0..1000).map(|i| format!("scan{i}")).collect();
        let mut per_shard = [0usize; 4];
        for id in &ids {
            per_shard[shard_of(id, 4) as usize] += 1;
        }
        assert!(
            per_shard.iter().all(|&n| (200..300).contains(&n)),
            "{per_shard:?}"
        );
        let all: usize = (0..4)
            .map(|i| select(&ids, Some(Shard { index: i, count: 4 })).len())
            .sum();
        assert_eq!(all, ids.len(), "every scan in exactly one shard");
    }

    const PINNED_10: [u32; 3] = [7, 9, 2];
}
