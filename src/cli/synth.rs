//! `vlloc synth`: write a synthetic dataset in the Matterport3D layout (connectivity JSON,
//! `.house`, panoramas) plus `queries.jsonl` and `facts.jsonl`, for tests, the demo, benchmarks
//! and finetuning.
//! The work is in [`vlloc_synth`]; this file maps flags to [`SynthOptions`] and prints a
//! short summary.
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};

use vlloc_synth::{PanoFormat, SynthOptions, generate};

/// Panorama layout on disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum FormatArg {
    /// `<scan>/matterport_stitched_images/<view>.jpg`, 2:1 equirectangular.
    Equirect,
    /// `<scan>/matterport_skybox_images/<view>_skybox<k>_sami.jpg`, six faces.
    Skybox,
}

/// Arguments of `vlloc synth`.
#[derive(Debug, clap::Args)]
pub struct SynthArgs {
    /// Output dataset directory (created; must be empty unless --force).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Number of synthetic buildings.
    #[arg(
        long,
        value_name = "N",
        default_value_t = 1,
        conflicts_with = "graph_from"
    )]
    pub scans: usize,
    /// Seed: the same seed and flags give byte-identical files.
    #[arg(long, value_name = "S", default_value_t = 0)]
    pub seed: u64,
    /// Reuse a real building's views and graph (a `<scan>_connectivity.json`) with
    /// synthetic rooms around them; repeat for several buildings.
    #[arg(long, value_name = "FILE")]
    pub graph_from: Vec<PathBuf>,
    /// Panorama layout.
    #[arg(long, value_enum, default_value_t = FormatArg::Equirect)]
    pub format: FormatArg,
    /// Equirectangular width in pixels (height is half); also the default skybox face
    /// size, as width / 2.
    #[arg(long, value_name = "PX", default_value_t = 1024)]
    pub width: u32,
    /// Skybox face size in pixels (default: width / 2).
    #[arg(long, value_name = "PX")]
    pub face_size: Option<u32>,
    /// Rooms per building (default: random 8..=16; 1-4 gives a small flat, handy for tests).
    #[arg(long, value_name = "N")]
    pub rooms: Option<usize>,
    /// Levels per building, 1 or 2, joined by a stairwell (default: two for bigger houses;
    /// flats of 1-4 rooms always have one).
    #[arg(long, value_name = "N")]
    pub levels: Option<usize>,
    /// Descriptions per included view in queries.jsonl.
    #[arg(long, value_name = "N", default_value_t = 2)]
    pub queries_per_view: usize,
    /// Dialogue queries per included view (2-4 turns adding details), appended to
    /// queries.jsonl after the single descriptions, which stay as they are without them.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub dialogues_per_view: usize,
    /// Negation queries per included view (a description plus "there is no X"), appended
    /// after the dialogues.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub negations_per_view: usize,
    /// JPEG quality (1-100).
    #[arg(long, value_name = "Q", default_value_t = 90)]
    pub quality: u8,
    /// Write into a non-empty output directory (existing files of the same names are
    /// overwritten; nothing is deleted).
    #[arg(long)]
    pub force: bool,
}

impl SynthArgs {
    /// The library options these flags mean.
    pub fn options(&self) -> SynthOptions {
        SynthOptions {
            scans: self.scans,
            seed: self.seed,
            graph_from: self.graph_from.clone(),
            format: match self.format {
                FormatArg::Equirect => PanoFormat::Equirect,
                FormatArg::Skybox => PanoFormat::Skybox,
            },
            width: self.width,
            face_size: self.face_size,
            rooms: self.rooms,
            levels: self.levels,
            queries_per_view: self.queries_per_view,
            dialogues_per_view: self.dialogues_per_view,
            negations_per_view: self.negations_per_view,
            jpeg_quality: self.quality,
            force: self.force,
        }
    }
}

/// Run `vlloc synth`.
pub fn run(args: SynthArgs) -> Result<()> {
    let start = Instant::now();
    let summary = generate(&args.options(), &args.out)
        .with_context(|| format!("cannot synthesise a dataset into {}", args.out.display()))?;
    let secs = start.elapsed().as_secs_f64();
    let mut totals = (0, 0, 0);
    for s in &summary.scans {
        println!(
            "{}  {} views ({} included), {} edges, {} rooms on {} level{}, {} objects, {} images, {} queries",
            s.id,
            s.views,
            s.included,
            s.edges,
            s.rooms,
            s.levels,
            if s.levels == 1 { "" } else { "s" },
            s.objects,
            s.images,
            s.queries + s.dialogues + s.negations
        );
        totals.0 += s.views;
        totals.1 += s.images;
        totals.2 += s.queries + s.dialogues + s.negations;
    }
    println!(
        "wrote {} scan{} ({} views, {} images, {} queries) to {} in {secs:.2} s",
        summary.scans.len(),
        if summary.scans.len() == 1 { "" } else { "s" },
        totals.0,
        totals.1,
        totals.2,
        args.out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct T {
        #[command(flatten)]
        args: SynthArgs,
    }

    #[test]
    fn flags_parse() {
        let t = T::try_parse_from([
            "x", "--out", "d", "--seed", "7", "--format", "skybox", "--width", "256", "--rooms",
            "3",
        ])
        .unwrap();
        let o = t.args.options();
        assert_eq!(
            (o.seed, o.format, o.width, o.rooms),
            (7, PanoFormat::Skybox, 256, Some(3))
        );
        assert!(
            T::try_parse_from(["x", "--out", "d", "--scans", "2", "--graph-from", "g.json"])
                .is_err()
        );
        assert!(T::try_parse_from(["x"]).is_err(), "--out is required");
    }
}
