//! `vlloc info`: what a dataset (`--data`) or an index (`--index`) holds, per scan; or one
//! scan's distance matrix.
use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use serde::Serialize;

use super::args::Output;
use vlloc::dataset::Dataset;
use vlloc::dataset::panorama::Lookup;
use vlloc::graph::{DistMatrix, components};
use vlloc::store::index_dir::{Failure, IndexReader};

/// Arguments of `vlloc info`.
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("source").required(true).args(["data", "index"])))]
pub struct InfoArgs {
    /// Dataset directory (holds connectivity/ and optional per-scan folders).
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
    /// Index directory: generation, model, view mode, vectors and failures per scan.
    #[arg(long, value_name = "DIR", conflicts_with = "distances")]
    pub index: Option<PathBuf>,
    /// Only this scan (repeatable).
    #[arg(long, value_name = "SCAN")]
    pub scan: Vec<String>,
    /// Print the scan's all-pairs graph distances as JSON (needs exactly one --scan).
    #[arg(long)]
    pub distances: bool,
    #[command(flatten)]
    pub output: Output,
}

/// One scan's counts, as `--json` prints them.
#[derive(Debug, Serialize)]
pub struct ScanInfo {
    /// Scan id.
    pub scan: String,
    /// Included views.
    pub views: usize,
    /// Connectivity records with `included: false`.
    pub excluded: usize,
    /// Undirected navigable edges.
    pub edges: usize,
    /// Regions (rooms) from the .house file, 0 without one.
    pub regions: usize,
    /// Connected components over included views.
    pub components: usize,
}

#[derive(Serialize)]
struct InfoOut<'a> {
    scans: &'a [ScanInfo],
}

#[derive(Serialize)]
struct DistancesOut<'a> {
    scan: &'a str,
    views: Vec<&'a str>,
    distances: Vec<Vec<Option<f32>>>,
}

/// Runs `vlloc info`.
pub fn run(args: InfoArgs) -> Result<()> {
    let (Some(data), None) = (&args.data, &args.index) else {
        return index_info(args);
    };
    let dataset = Dataset::open(data)?;
    let ids = if args.scan.is_empty() {
        dataset.scan_ids()?
    } else {
        args.scan.clone()
    };
    let mut out = std::io::stdout().lock();
    if args.distances {
        let [id] = ids.as_slice() else {
            bail!("--distances needs exactly one --scan (got {})", ids.len());
        };
        let scan = dataset.load_scan(id)?;
        let d = DistMatrix::shortest_paths(scan.views.len(), &scan.edges);
        let rows = (0..d.len())
            .map(|a| (0..d.len()).map(|b| d.get(a, b)).collect())
            .collect();
        let doc = DistancesOut {
            scan: &scan.id,
            views: scan.views.iter().map(|v| v.id.as_str()).collect(),
            distances: rows,
        };
        serde_json::to_writer(&mut out, &doc)?;
        writeln!(out)?;
        return Ok(());
    }
    let mut infos = Vec::with_capacity(ids.len());
    let mut images = Vec::with_capacity(ids.len());
    for id in &ids {
        let scan = dataset
            .load_scan(id)
            .with_context(|| format!("reading scan {id}"))?;
        let lookups = dataset.panoramas(&scan)?;
        images.push(
            lookups
                .iter()
                .filter(|l| matches!(l, Lookup::Found(_)))
                .count(),
        );
        infos.push(ScanInfo {
            scan: scan.id.clone(),
            views: scan.views.len(),
            excluded: scan.excluded(),
            edges: scan.edges.len(),
            regions: scan.regions.len(),
            components: components(scan.views.len(), &scan.edges),
        });
    }
    if args.output.json {
        serde_json::to_writer(&mut out, &InfoOut { scans: &infos })?;
        writeln!(out)?;
    } else {
        print_table(&mut out, &infos, &images)?;
    }
    Ok(())
}

/// The table: the JSON's columns plus how many views have a panorama on disk, so a user
/// sees at once what `index` would be missing.
fn print_table(out: &mut impl Write, infos: &[ScanInfo], images: &[usize]) -> std::io::Result<()> {
    fn row(out: &mut impl Write, cells: [String; 7]) -> std::io::Result<()> {
        let [a, b, c, d, e, f, g] = cells;
        writeln!(out, "{a:<14} {b:>6} {c:>8} {d:>6} {e:>7} {f:>10} {g:>7}")
    }
    let head = [
        "scan",
        "views",
        "excluded",
        "edges",
        "regions",
        "components",
        "images",
    ];
    row(out, head.map(String::from))?;
    for (i, imgs) in infos.iter().zip(images) {
        let counts = [i.views, i.excluded, i.edges, i.regions, i.components, *imgs];
        let [b, c, d, e, f, g] = counts.map(|n| n.to_string());
        row(out, [i.scan.clone(), b, c, d, e, f, g])?;
    }
    let total = |f: fn(&ScanInfo) -> usize| infos.iter().map(f).sum::<usize>().to_string();
    let all_images = images.iter().sum::<usize>().to_string();
    row(
        out,
        [
            format!("{} scans", infos.len()),
            total(|i| i.views),
            total(|i| i.excluded),
            total(|i| i.edges),
            total(|i| i.regions),
            total(|i| i.components),
            all_images,
        ],
    )?;
    let without_images = images.iter().filter(|&&n| n == 0).count();
    let without_regions = infos.iter().filter(|i| i.regions == 0).count();
    if without_images > 0 || without_regions > 0 {
        writeln!(
            out,
            "note: {without_images} scan(s) have no panoramas (needed by `index`), \
             {without_regions} no region data (needed for same-room metrics)"
        )?;
    }
    Ok(())
}

/// `vlloc info --index DIR --json`.
#[derive(Serialize)]
struct IndexInfo<'a> {
    generation: i64,
    view_mode: &'a str,
    dtype: &'a str,
    model: IndexModel<'a>,
    /// Question phrase vectors stored for the model (see `phrase_vectors` in schema.sql).
    phrases: usize,
    scans: Vec<IndexScan<'a>>,
    failed: &'a [Failure],
}

#[derive(Serialize)]
struct IndexModel<'a> {
    name: &'a str,
    fingerprint: &'a str,
    dim: usize,
}

#[derive(Serialize)]
struct IndexScan<'a> {
    scan: &'a str,
    views: usize,
    vectors: usize,
    failed: usize,
}

fn index_info(args: InfoArgs) -> Result<()> {
    let Some(root) = &args.index else {
        bail!("give --data DIR or --index DIR");
    };
    let reader = IndexReader::open(root)?;
    let wanted = (!args.scan.is_empty()).then_some(args.scan.as_slice());
    let snap = reader.snapshot(wanted)?;
    let failed: Vec<Failure> = snap
        .failures
        .iter()
        .filter(|f| snap.scans.contains_key(&f.scan))
        .cloned()
        .collect();
    let scans = snap
        .scans
        .iter()
        .map(|(id, slice)| IndexScan {
            scan: id,
            views: slice.scan.views.len(),
            vectors: slice.rows.iter().map(|r| r.len()).sum(),
            failed: slice.rows.iter().filter(|r| r.is_empty()).count(),
        })
        .collect::<Vec<_>>();
    let c = &snap.config;
    let phrases = reader.catalog().phrase_vector_count(&c.model.fingerprint)?;
    let info = IndexInfo {
        generation: snap.generation,
        view_mode: &c.view_mode,
        dtype: c.dtype.name(),
        model: IndexModel {
            name: &c.model.name,
            fingerprint: &c.model.fingerprint,
            dim: c.model.dim,
        },
        phrases,
        scans,
        failed: &failed,
    };
    let mut out = std::io::stdout().lock();
    if args.output.json {
        serde_json::to_writer(&mut out, &info)?;
        writeln!(out)?;
        return Ok(());
    }
    writeln!(out, "index      {}", root.display())?;
    writeln!(out, "generation {}", info.generation)?;
    writeln!(
        out,
        "model      {} (dim {}, fingerprint {})",
        c.model.name,
        c.model.dim,
        &c.model.fingerprint[..12.min(c.model.fingerprint.len())]
    )?;
    writeln!(
        out,
        "view mode  {} ({} vector(s) per view), {}",
        c.view_mode,
        c.vectors_per_view,
        c.dtype.name()
    )?;
    writeln!(
        out,
        "phrases    {phrases} question phrase vector(s) stored (suggestions encode any other)"
    )?;
    writeln!(out)?;
    writeln!(
        out,
        "{:<14} {:>6} {:>8} {:>7}",
        "scan", "views", "vectors", "failed"
    )?;
    for s in &info.scans {
        writeln!(
            out,
            "{:<14} {:>6} {:>8} {:>7}",
            s.scan, s.views, s.vectors, s.failed
        )?;
    }
    let total = |f: fn(&IndexScan) -> usize| info.scans.iter().map(f).sum::<usize>();
    writeln!(
        out,
        "{:<14} {:>6} {:>8} {:>7}",
        format!("{} scans", info.scans.len()),
        total(|s| s.views),
        total(|s| s.vectors),
        total(|s| s.failed)
    )?;
    if !failed.is_empty() {
        writeln!(out, "\n{} view(s) have no vector:", failed.len())?;
        for f in &failed {
            writeln!(
                out,
                "  {} {}  {}  {}",
                f.scan,
                f.view,
                f.path.as_deref().unwrap_or("-"),
                f.reason
            )?;
        }
    }
    Ok(())
}
