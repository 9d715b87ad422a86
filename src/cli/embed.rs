//! `vlloc embed`: print the L2-normalised CLIP embeddings of descriptions and images.
//!
//! Loads only the towers the inputs need (texts alone never load the vision model). Order of
//! the output: the `--text` values, then the lines of `--text-file`, then the `--image` files,
//! each in the order given. With `--json`, one object per line:
//! `{"text", "token_ids", "embedding"}` or `{"image", "embedding"}`. Without it, one line per
//! input: `text:"..."` or `image:PATH`, a tab, the values separated by spaces.
//! A description longer than the model's context is truncated (EOS kept) with a warning.
use std::io::{Read, Write};
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use serde::Serialize;

use super::args::{ModelChoice, Output, Threads, batch_size, read_at_most};
use vlloc::model::{EncoderOptions, ModelDir, clip::check_same_space};

/// Arguments of `vlloc embed`.
#[derive(Debug, clap::Args)]
pub struct EmbedArgs {
    #[command(flatten)]
    pub model: ModelChoice,
    /// A description to embed (repeatable).
    #[arg(long = "text", value_name = "T")]
    pub texts: Vec<String>,
    /// A file with one description per line (`-` reads standard input); blank lines are skipped.
    #[arg(long, value_name = "FILE")]
    pub text_file: Option<PathBuf>,
    /// An image file to embed (repeatable). PNG or JPEG; EXIF orientation is applied.
    #[arg(long = "image", value_name = "PATH")]
    pub images: Vec<PathBuf>,
    #[command(flatten)]
    pub output: Output,
    #[command(flatten)]
    pub threads: Threads,
    /// Largest number of inputs per ONNX Runtime run (1 to 1024).
    #[arg(long, default_value_t = 32, hide = true, value_parser = batch_size)]
    pub batch: usize,
    /// Encode the descriptions with the warm process of `vlloc locate --warm` for --index
    /// (its model: the index's, or --model), starting one if none runs: the same output,
    /// without loading the model. Images, and a call it cannot serve, are encoded here.
    #[arg(long, requires = "index")]
    pub warm: bool,
    /// With --warm: the index whose warm process encodes.
    #[arg(long, value_name = "DIR", requires = "warm")]
    pub index: Option<PathBuf>,
}

#[derive(Serialize)]
struct TextOut<'a> {
    text: &'a str,
    token_ids: &'a [i64],
    embedding: &'a [f32],
}

#[derive(Serialize)]
struct ImageOut<'a> {
    image: String,
    embedding: &'a [f32],
}

/// Runs `vlloc embed`, printing to standard output and warnings to standard error.
pub fn run(args: EmbedArgs) -> Result<()> {
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    run_to(args, &mut out, &mut std::io::stderr())?;
    out.flush()?;
    Ok(())
}

/// The most `--text-file` may hold: 64 MiB of descriptions is some 200,000 of them, and a
/// stream without end (`/dev/zero`, a runaway pipe) must not grow without bound.
const MAX_TEXT_FILE: u64 = 64 << 20;

fn read_lines(path: &PathBuf) -> Result<Vec<String>> {
    let reader: Box<dyn Read> = if path.as_os_str() == "-" {
        Box::new(std::io::stdin().lock())
    } else {
        let f = std::fs::File::open(path)
            .with_context(|| format!("cannot open --text-file {}", path.display()))?;
        Box::new(f)
    };
    let Some(bytes) = read_at_most(reader, MAX_TEXT_FILE)
        .with_context(|| format!("cannot read --text-file {}", path.display()))?
    else {
        bail!(
            "--text-file {}: over {} MiB; split it into smaller files",
            path.display(),
            MAX_TEXT_FILE >> 20
        );
    };
    let text = String::from_utf8(bytes).map_err(|e| {
        anyhow::anyhow!(
            "--text-file {}: not UTF-8 (at byte {})",
            path.display(),
            e.utf8_error().valid_up_to()
        )
    })?;
    Ok(text
        .lines()
        .filter(|line| !line.trim().is_empty())
        .map(str::to_string)
        .collect())
}

/// `vlloc embed` writing to `out` (vectors) and `err` (warnings).
pub fn run_to(args: EmbedArgs, out: &mut dyn Write, err: &mut dyn Write) -> Result<()> {
    let mut texts = args.texts.clone();
    if let Some(path) = &args.text_file {
        texts.extend(read_lines(path)?);
    }
    if texts.is_empty() && args.images.is_empty() {
        bail!("nothing to embed: give --text, --text-file or --image");
    }
    // Texts alone, at the batch the warm encoder runs: the warm process's bytes are these.
    if let Some(index) = args.index.as_deref().filter(|_| args.warm)
        && args.images.is_empty()
        && args.batch == EncoderOptions::default().max_batch
    {
        let start = crate::serve::warm::client::Start {
            threads: args.threads.count,
            idle_s: super::locate::warm_idle(),
        };
        if let Some(rows) =
            crate::serve::warm::client::embed(index, args.model.dir.as_deref(), &texts, &start)
        {
            for (i, (text, row)) in texts.iter().zip(&rows).enumerate() {
                let tokens = vlloc::model::tokenize::Tokens {
                    ids: row.token_ids.clone(),
                    truncated: row.truncated,
                    untruncated_len: row.untruncated_len,
                };
                print_text(
                    out,
                    err,
                    i,
                    text,
                    &tokens,
                    row.context,
                    &row.embedding,
                    args.output.json,
                )?;
            }
            return Ok(());
        }
    }
    let model = ModelDir::open(args.model.resolve()?)?;
    let options = EncoderOptions {
        intra_threads: args.threads.get(),
        max_batch: args.batch.max(1),
        ..EncoderOptions::default()
    };
    let text_encoder = if texts.is_empty() {
        None
    } else {
        Some(model.text_encoder(&options)?)
    };
    let vision_encoder = if args.images.is_empty() {
        None
    } else {
        Some(model.vision_encoder(&options)?)
    };
    if let (Some(t), Some(v)) = (&text_encoder, &vision_encoder) {
        check_same_space(t, v)?;
    }

    if let Some(encoder) = &text_encoder {
        let (tokens, embeddings) = encoder.encode_texts(&texts)?;
        let context = encoder.tokenizer().context_length();
        for (i, ((text, tok), e)) in texts.iter().zip(&tokens).zip(embeddings.rows()).enumerate() {
            print_text(out, err, i, text, tok, context, e, args.output.json)?;
        }
    }
    if let Some(encoder) = &vision_encoder {
        let embeddings = encoder.encode_paths(&args.images)?;
        for (path, e) in args.images.iter().zip(embeddings.rows()) {
            if args.output.json {
                serde_json::to_writer(
                    &mut *out,
                    &ImageOut {
                        image: path.display().to_string(),
                        embedding: e,
                    },
                )?;
                writeln!(out)?;
            } else {
                writeln!(out, "image:{}\t{}", path.display(), join(e))?;
            }
        }
    }
    Ok(())
}

/// Prints description `i` (0-based), its warning if it was cut, then its line.
#[allow(clippy::too_many_arguments)]
fn print_text(
    out: &mut dyn Write,
    err: &mut dyn Write,
    i: usize,
    text: &str,
    tok: &vlloc::model::tokenize::Tokens,
    context: usize,
    e: &[f32],
    json: bool,
) -> Result<()> {
    if tok.truncated {
        writeln!(
            err,
            "vlloc: warning: description {} has {} tokens, more than the model's {context}: \
             only its first {} are encoded (EOS kept): {:?}",
            i + 1,
            tok.untruncated_len,
            context - 2,
            preview(text)
        )?;
    }
    if json {
        serde_json::to_writer(
            &mut *out,
            &TextOut {
                text,
                token_ids: &tok.ids,
                embedding: e,
            },
        )?;
        writeln!(out)?;
    } else {
        writeln!(out, "text:{text:?}\t{}", join(e))?;
    }
    Ok(())
}

fn preview(text: &str) -> String {
    let words: Vec<&str> = text.split_whitespace().take(8).collect();
    let mut s = words.join(" ");
    if text.split_whitespace().count() > 8 {
        s.push_str(" ...");
    }
    s
}

fn join(v: &[f32]) -> String {
    v.iter()
        .map(|x| format!("{x:.7}"))
        .collect::<Vec<_>>()
        .join(" ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn preview_is_short() {
        assert_eq!(preview("a b c"), "a b c");
        assert_eq!(preview("1 2 3 4 5 6 7 8 9 10"), "1 2 3 4 5 6 7 8 ...");
    }

    #[test]
    fn nothing_to_embed_is_an_error_before_loading_anything() {
        let args = EmbedArgs {
            model: super::super::args::ModelChoice {
                dir: Some(PathBuf::from("/nonexistent")),
            },
            texts: vec![],
            text_file: None,
            images: vec![],
            output: Default::default(),
            threads: Default::default(),
            batch: 32,
            warm: false,
            index: None,
        };
        let e = run_to(args, &mut Vec::new(), &mut Vec::new()).unwrap_err();
        assert!(e.to_string().contains("nothing to embed"), "{e}");
    }
}
