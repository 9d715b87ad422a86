//! `vlloc calibrate`: fit a model's conversation calibration (the turn temperature and the
//! visibility curves that weigh "there is no ...") on synthetic validation buildings, and
//! write it beside the model as `calibration.json` (or to `--out`), atomically.
use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result};

use super::args::{IndexDir, IndexModel, Output, Threads};
use vlloc::calibrate::{CalibrateRun, calibrate};
use vlloc::conversation::calibration::CALIBRATION_FILE;
use vlloc::store::fs::{sync_dir, write_file_atomically};

/// Arguments of `vlloc calibrate`.
#[derive(Debug, clap::Args)]
pub struct CalibrateArgs {
    /// An index of the validation buildings (never the ones quality is measured on).
    #[command(flatten)]
    pub index: IndexDir,
    /// Their facts.jsonl (`vlloc synth` writes it): what each panorama draws.
    #[arg(long, value_name = "FILE.jsonl")]
    pub facts: PathBuf,
    /// Their queries; the dialogues (`vlloc synth --dialogues-per-view`) fit the temperature.
    #[arg(long, value_name = "FILE.jsonl")]
    pub queries: PathBuf,
    #[command(flatten)]
    pub model: IndexModel,
    /// Where to write (default: calibration.json in the model directory, where locate,
    /// eval and serve look for it).
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    pub threads: Threads,
    #[command(flatten)]
    pub output: Output,
}

/// Runs `vlloc calibrate`.
pub fn run(args: CalibrateArgs) -> Result<()> {
    let fitted = calibrate(&CalibrateRun {
        index: args.index.dir.clone(),
        facts: args.facts.clone(),
        queries: args.queries.clone(),
        model: args.model.dir.clone(),
        threads: args.threads.get(),
    })?;
    let path = args
        .out
        .clone()
        .unwrap_or_else(|| fitted.model_dir.join(CALIBRATION_FILE));
    for warning in &fitted.warnings {
        eprintln!("vlloc: warning: {warning}");
    }
    let c = &fitted.calibration;
    let mut text = serde_json::to_string_pretty(c)?;
    text.push('\n');
    write_file_atomically(&path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))?;
    sync_dir(&path)?;
    let mut out = std::io::stdout().lock();
    if args.output.json {
        serde_json::to_writer(&mut out, c)?;
        writeln!(out)?;
        return Ok(());
    }
    let f = &c.fitted_on;
    writeln!(out, "wrote {}", path.display())?;
    writeln!(
        out,
        "turn temperature {:.3}: mean log-likelihood of the true view over {} dialogues {:.3} \
         (at 1: {:.3})",
        c.turn_temperature, f.dialogues, f.dialogue_log_likelihood[1], f.dialogue_log_likelihood[0]
    )?;
    writeln!(
        out,
        "visibility: shared curve q = sigmoid({:.2} s {:+.2}) over {} pairs of {} views, log-loss \
         {:.3} (the base rate alone: {:.3}); {} categories with curves of their own",
        c.visibility.shared.a,
        c.visibility.shared.b,
        f.pairs,
        f.views,
        f.visibility_log_loss,
        f.visibility_base_log_loss,
        c.visibility.categories.len()
    )?;
    match (&c.annotated, f.annotated_log_loss) {
        (Some(a), Some(loss)) => {
            let w = &a.shared;
            writeln!(
                out,
                "with the buildings' annotated objects: shared curve q = sigmoid({:.2} s {:+.2} \
                 {:+.2} [in the view's room] {:+.2} [its metres from the view there, at most \
                 {max}] {:+.2} [its apparent size there] {:+.2} [elsewhere on the view's level] \
                 {:+.2} [its apparent size there] {:+.2} [a panorama of its room in sight] \
                 {:+.2} [its metres from that panorama, at most {max}]), log-loss {loss:.3}; {} \
                 categories with curves of their own",
                w.a,
                w.b,
                w.room,
                w.distance,
                w.size,
                w.on_level,
                w.on_level_size,
                w.in_sight,
                w.sight_distance,
                a.categories.len(),
                max = vlloc::conversation::calibration::MAX_DISTANCE_M,
            )?
        }
        _ => writeln!(
            out,
            "no annotated objects in these buildings' .house files: no curves that use them"
        )?,
    }
    if let Some(alone) = fitted.annotation_alone_log_loss {
        writeln!(
            out,
            "the annotation alone (the score left out): log-loss {alone:.3}, for comparison \
             (not used)"
        )?;
    }
    Ok(())
}
