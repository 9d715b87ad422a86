//! Argument groups that several commands share, each with one help text and one default.
use std::io::Read;
use std::path::PathBuf;

use anyhow::Result;
use vlloc::model::bundled;

/// `--index DIR`.
#[derive(Debug, Clone, clap::Args)]
pub struct IndexDir {
    /// Index directory (`vlloc index` creates it).
    #[arg(
        id = "index",
        long = "index",
        value_name = "DIR",
        default_value = "index"
    )]
    pub dir: PathBuf,
}

/// `--model DIR` for commands that encode with any model: embed, index, bench.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ModelChoice {
    /// Model directory, as tools/export_clip.py writes it (default: $VLLOC_MODEL, else the
    /// bundled demo model models/demo, which knows only synthetic buildings).
    #[arg(id = "model", long = "model", value_name = "DIR")]
    pub dir: Option<PathBuf>,
}

impl ModelChoice {
    /// The model to use; says on stderr when it is the bundled demo model.
    pub fn resolve(&self) -> Result<PathBuf> {
        let chosen = bundled::resolve(self.dir.as_deref())?;
        if chosen.bundled {
            eprintln!("vlloc: {}", bundled::bundled_notice(&chosen.path));
        }
        Ok(chosen.path)
    }
}

/// `--model DIR` for commands that query an index: locate, eval, serve.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct IndexModel {
    /// Model directory (default: the one the index was built with).
    #[arg(id = "model", long = "model", value_name = "DIR")]
    pub dir: Option<PathBuf>,
}

/// `--threads N`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct Threads {
    /// ONNX Runtime and search threads (default: all cores).
    #[arg(id = "threads", long = "threads", value_name = "N", value_parser = thread_count)]
    pub count: Option<usize>,
}

impl Threads {
    /// The number asked for, or every core.
    pub fn get(&self) -> usize {
        self.count
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()))
            .max(1)
    }
}

/// `--json`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct Output {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// The most threads (or serve workers) a command starts: past the cores there is nothing to
/// gain, and a mistyped 100000000 must be an error, not a process that hangs creating them.
pub const MAX_THREADS: usize = 1024;

/// Parses a thread (or worker) count: 1 to [`MAX_THREADS`].
pub fn thread_count(s: &str) -> Result<usize, String> {
    let n: usize = s
        .parse()
        .map_err(|_| format!("{s:?} is not a whole number"))?;
    if (1..=MAX_THREADS).contains(&n) {
        Ok(n)
    } else {
        Err(format!("{n} is out of range: 1 to {MAX_THREADS}"))
    }
}

/// Parses a batch size: inputs per model run, 1 to [`vlloc::index::MAX_BATCH`] (a larger one
/// would only allocate more; the model's speed stops growing long before).
pub fn batch_size(s: &str) -> Result<usize, String> {
    let n: usize = s
        .parse()
        .map_err(|_| format!("{s:?} is not a whole number"))?;
    if (1..=vlloc::index::MAX_BATCH).contains(&n) {
        Ok(n)
    } else {
        Err(format!(
            "{n} is out of range: 1 to {}",
            vlloc::index::MAX_BATCH
        ))
    }
}

/// Reads `reader` to its end, but never more than `max` bytes: `None` when it holds more (a
/// file given on the command line, or a stream without end such as `/dev/zero`). The caller
/// names the file in its own messages.
pub fn read_at_most(reader: impl Read, max: u64) -> std::io::Result<Option<Vec<u8>>> {
    let mut bytes = Vec::new();
    reader.take(max + 1).read_to_end(&mut bytes)?;
    Ok((bytes.len() as u64 <= max).then_some(bytes))
}
