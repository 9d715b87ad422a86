//! `vlloc info`: what a dataset holds, per scan; or one scan's distance matrix.
use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use serde::Serialize;

use crate::dataset::Dataset;
use crate::dataset::panorama::Lookup;
use crate::graph::{DistMatrix, components};

/// Arguments of `vlloc info`.
#[derive(Debug, clap::Args)]
pub struct InfoArgs {
    /// Dataset directory (holds connectivity/ and optional per-scan folders).
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
    /// Only this scan (repeatable).
    #[arg(long, value_name = "SCAN")]
    pub scan: Vec<String>,
    /// Print the scan's all-pairs graph distances as JSON (needs exactly one --scan).
    #[arg(long)]
    pub distances: bool,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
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
    let dataset = Dataset::open(&args.data)?;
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
    if args.json {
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
