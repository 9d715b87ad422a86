//! `vlloc info`: what a dataset holds, per scan; or one scan's distance matrix.
use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use serde::Serialize;

use crate::dataset::Dataset;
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
    for id in &ids {
        let scan = dataset
            .load_scan(id)
            .with_context(|| format!("reading scan {id}"))?;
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
        print_table(&mut out, &infos)?;
    }
    Ok(())
}

fn print_table(out: &mut impl Write, infos: &[ScanInfo]) -> std::io::Result<()> {
    writeln!(
        out,
        "{:<14} {:>6} {:>8} {:>6} {:>7} {:>10}",
        "scan", "views", "excluded", "edges", "regions", "components"
    )?;
    for i in infos {
        writeln!(
            out,
            "{:<14} {:>6} {:>8} {:>6} {:>7} {:>10}",
            i.scan, i.views, i.excluded, i.edges, i.regions, i.components
        )?;
    }
    let total = |f: fn(&ScanInfo) -> usize| infos.iter().map(f).sum::<usize>();
    writeln!(
        out,
        "{:<14} {:>6} {:>8} {:>6} {:>7} {:>10}",
        format!("{} scans", infos.len()),
        total(|i| i.views),
        total(|i| i.excluded),
        total(|i| i.edges),
        total(|i| i.regions),
        total(|i| i.components)
    )
}
