//! The driver: replay a target's corpus, then mutate it for a bounded time.
//!
//! There is no coverage feedback on the stable toolchain in-process, so the driver uses the
//! parser's own answer as a rough stand-in: an input whose outcome (accepted, or the error
//! message with numbers and quoted text blanked out) is new joins the pool that later
//! mutations start from. That keeps inputs that got further into a format (past the JSON
//! syntax, to a record check) without knowing which lines of code ran.
use std::collections::HashSet;
use std::hash::{DefaultHasher, Hash, Hasher};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::alloc;
use crate::mutate::mutate;

/// What a parser made of one input: accepted, or refused with its message.
pub type Outcome = Result<(), String>;

/// One fuzz target: a parser of outside data and what to feed it.
#[derive(Debug, Clone, Copy)]
pub struct Target {
    /// The name: of the corpus folder `fuzz/corpus/<name>/` and of the crash folder.
    pub name: &'static str,
    /// Runs the parser on one input; panics when a documented invariant does not hold.
    pub run: fn(&[u8]) -> Outcome,
    /// Tokens of the format (keywords, field names, punctuation) that mutations insert.
    pub tokens: &'static [&'static [u8]],
    /// The longest input tried.
    pub max_len: usize,
}

/// How long and how to fuzz.
#[derive(Debug, Clone, Copy)]
pub struct Settings {
    /// Time for mutations, after the corpus is replayed.
    pub budget: Duration,
    /// Seed of the mutations (the same seed and corpus give the same inputs).
    pub seed: u64,
    /// An input that takes longer than this (twice) is a crash: a hang on larger input.
    pub slow: Duration,
}

impl Settings {
    /// From `VLLOC_FUZZ_SECONDS` (per target, default 10), `VLLOC_FUZZ_SEED` (default: from
    /// the clock, so that every run tries new inputs) and `VLLOC_FUZZ_SLOW_MS` (default 2000).
    pub fn from_env() -> Settings {
        let var = |name: &str| std::env::var(name).ok().filter(|v| !v.trim().is_empty());
        let seconds = var("VLLOC_FUZZ_SECONDS").map_or(10.0, |v| {
            v.trim()
                .parse::<f64>()
                .ok()
                .filter(|s| s.is_finite() && *s >= 0.0)
                .unwrap_or_else(|| panic!("VLLOC_FUZZ_SECONDS={v:?} is not a number of seconds"))
        });
        let seed = var("VLLOC_FUZZ_SEED").map_or_else(clock_seed, |v| {
            v.trim()
                .parse()
                .unwrap_or_else(|_| panic!("VLLOC_FUZZ_SEED={v:?} is not an integer"))
        });
        let slow_ms = var("VLLOC_FUZZ_SLOW_MS").map_or(2000, |v| {
            v.trim()
                .parse()
                .unwrap_or_else(|_| panic!("VLLOC_FUZZ_SLOW_MS={v:?} is not an integer"))
        });
        Settings {
            budget: Duration::from_secs_f64(seconds),
            seed,
            slow: Duration::from_millis(slow_ms),
        }
    }
}

fn clock_seed() -> u64 {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    now.as_secs() ^ (u64::from(now.subsec_nanos()) << 32)
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct Report {
    /// The target.
    pub target: &'static str,
    /// The mutations' seed.
    pub seed: u64,
    /// Corpus files replayed.
    pub corpus: usize,
    /// Inputs run, corpus included.
    pub execs: u64,
    /// Inputs the parser accepted.
    pub accepted: u64,
    /// Distinct outcomes seen (accepted, and each kind of error).
    pub outcomes: usize,
    /// Time taken, corpus included.
    pub elapsed: Duration,
}

impl std::fmt::Display for Report {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let secs = self.elapsed.as_secs_f64();
        write!(
            f,
            "fuzz target {}: {} runs in {secs:.1} s ({:.0}/s; {} corpus files, {} accepted, {} distinct outcomes; seed {})",
            self.target,
            self.execs,
            self.execs as f64 / secs.max(1e-9),
            self.corpus,
            self.accepted,
            self.outcomes,
            self.seed
        )
    }
}

/// An input that made the target panic, allocate too much or take too long.
#[derive(Debug, Clone)]
pub struct Crash {
    /// The target.
    pub target: &'static str,
    /// What happened.
    pub what: String,
    /// Where the input was saved.
    pub input: PathBuf,
}

impl std::fmt::Display for Crash {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "fuzz target {}: {}; the input is saved at {} (fix the parser, then keep the input \
             in fuzz/corpus/{}/: see docs/fuzzing.md)",
            self.target,
            self.what,
            self.input.display(),
            self.target
        )
    }
}

/// The corpus folder of a target, `fuzz/corpus/<name>/`.
pub fn corpus_dir(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("corpus")
        .join(name)
}

/// Where a target's crashing inputs go: `target/fuzz-crashes/<name>/` (under
/// `CARGO_TARGET_DIR` when set).
pub fn crash_dir(name: &str) -> PathBuf {
    let fuzz = Path::new(env!("CARGO_MANIFEST_DIR"));
    let workspace = fuzz.parent().unwrap_or(fuzz);
    let target = match std::env::var_os("CARGO_TARGET_DIR") {
        Some(dir) => workspace.join(dir),
        None => workspace.join("target"),
    };
    target.join("fuzz-crashes").join(name)
}

/// The files of a target's corpus, sorted by name; a missing folder is an error (a target
/// without seeds would only try random bytes).
pub fn read_corpus(name: &str) -> Result<Vec<(PathBuf, Vec<u8>)>, String> {
    let dir = corpus_dir(name);
    let entries = std::fs::read_dir(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let mut files = Vec::new();
    for entry in entries {
        let path = entry.map_err(|e| format!("{}: {e}", dir.display()))?.path();
        if path.is_file() {
            let bytes = std::fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?;
            files.push((path, bytes));
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(format!("{}: no corpus files", dir.display()));
    }
    Ok(files)
}

/// Most inputs kept to mutate from (the corpus, then inputs of new outcomes).
const POOL_MAX: usize = 1024;

/// Replays `target`'s corpus, then mutates it until `settings.budget` is spent.
pub fn fuzz(target: &Target, settings: &Settings) -> Result<Report, Crash> {
    let started = Instant::now();
    let corpus = read_corpus(target.name).map_err(|what| Crash {
        target: target.name,
        what,
        input: corpus_dir(target.name),
    })?;
    let mut runner = Runner {
        target,
        slow: settings.slow,
        refused_to: crash_dir(target.name).join("allocation-over-limit"),
        execs: 0,
        accepted: 0,
    };
    let mut seen = HashSet::new();
    let mut pool = Vec::new();
    for (_, input) in &corpus {
        let outcome = runner.run(input)?;
        seen.insert(signature(&outcome));
        pool.push(input.clone());
    }
    let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
    let mutate_until = Instant::now() + settings.budget;
    while Instant::now() < mutate_until {
        // A quarter of the time a corpus file, so that the pool never crowds them out.
        let from = if rng.random_bool(0.25) {
            rng.random_range(0..corpus.len())
        } else {
            rng.random_range(0..pool.len())
        };
        let mut input = pool[from].clone();
        mutate(&mut rng, &mut input, &pool, target.tokens, target.max_len);
        let outcome = runner.run(&input)?;
        if seen.insert(signature(&outcome)) {
            if pool.len() < POOL_MAX {
                pool.push(input);
            } else {
                // Full: replace an input found earlier, never a corpus file.
                let i = rng.random_range(corpus.len()..pool.len());
                pool[i] = input;
            }
        }
    }
    Ok(Report {
        target: target.name,
        seed: settings.seed,
        corpus: corpus.len(),
        execs: runner.execs,
        accepted: runner.accepted,
        outcomes: seen.len(),
        elapsed: started.elapsed(),
    })
}

struct Runner<'a> {
    target: &'a Target,
    slow: Duration,
    refused_to: PathBuf,
    execs: u64,
    accepted: u64,
}

impl Runner<'_> {
    /// Runs the target on one input; a panic, a refused allocation or slowness is a crash.
    fn run(&mut self, input: &[u8]) -> Result<Outcome, Crash> {
        let (result, took, refused) = self.run_once(input);
        let problem = match (&result, refused) {
            (Err(panic), _) => Some(format!("panicked: {panic}")),
            (Ok(_), Some(bytes)) => Some(format!(
                "asked for {bytes} bytes in one allocation (the limit is {} MiB)",
                alloc::LIMIT >> 20
            )),
            // Slow twice in a row: not just a busy machine.
            (Ok(_), None) if took > self.slow && self.run_once(input).1 > self.slow => Some(
                format!("took {took:.1?} on one input of {} bytes", input.len()),
            ),
            _ => None,
        };
        if let Some(what) = problem {
            return Err(self.crash(input, what));
        }
        let outcome = result.unwrap_or_else(|_| unreachable!("a panic is a crash above"));
        self.accepted += u64::from(outcome.is_ok());
        Ok(outcome)
    }

    fn run_once(&mut self, input: &[u8]) -> (Result<Outcome, String>, Duration, Option<usize>) {
        self.execs += 1;
        let run = self.target.run;
        alloc::watch(input, &self.refused_to);
        let start = Instant::now();
        let result = catch_unwind(AssertUnwindSafe(|| run(input)));
        let took = start.elapsed();
        let refused = alloc::unwatch();
        (result.map_err(|p| panic_message(&*p)), took, refused)
    }

    fn crash(&self, input: &[u8], what: String) -> Crash {
        let mut hasher = DefaultHasher::new();
        input.hash(&mut hasher);
        let dir = crash_dir(self.target.name);
        let path = dir.join(format!("crash-{:016x}", hasher.finish()));
        let saved = std::fs::create_dir_all(&dir).and_then(|()| std::fs::write(&path, input));
        let what = match saved {
            Ok(()) => what,
            Err(e) => format!("{what} (and the input could not be saved: {e})"),
        };
        Crash {
            target: self.target.name,
            what,
            input: path,
        }
    }
}

fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "a panic without a message".into())
}

/// An outcome with what varies from input to input blanked out, as `#`: quoted text, and
/// every word that is not plain (letters and `-_'():,.`, at most 20 characters), so numbers,
/// positions and values read back from the input do not count; and only the first words,
/// which say what the problem is (what follows tends to quote the input, unquoted).
fn signature(outcome: &Outcome) -> String {
    let Err(message) = outcome else {
        return "accepted".into();
    };
    // Quoted spans first: they may hold spaces.
    let mut unquoted = String::new();
    let mut chars = message.chars().take(400);
    while let Some(c) = chars.next() {
        if c != '"' && c != '`' {
            unquoted.push(c);
            continue;
        }
        while let Some(q) = chars.next() {
            match q {
                // Debug-quoted text escapes its quotes.
                '\\' => {
                    chars.next();
                }
                q if q == c => break,
                _ => {}
            }
        }
        unquoted.push_str(" # ");
    }
    let plain = |w: &str| {
        w.len() <= 20
            && w.chars()
                .all(|c| c.is_ascii_alphabetic() || "-_'():,.".contains(c))
    };
    let mut out: Vec<&str> = Vec::new();
    for word in unquoted.split_whitespace() {
        let word = if plain(word) { word } else { "#" };
        if !(word == "#" && out.last() == Some(&"#")) {
            out.push(word);
        }
    }
    out.truncate(8);
    out.join(" ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sig(message: &str) -> String {
        signature(&Err(message.into()))
    }

    #[test]
    fn signatures_blank_out_what_comes_from_the_input() {
        let a = sig("x.json: record 3: image_id \"a/b\" has characters");
        assert_eq!(
            a,
            sig("x.json: record 12: image_id \"z z\\\" \" has characters")
        );
        assert_ne!(a, sig("x.json: record 3: duplicate"));
        let c = sig("x.json: record 2: missing field `pose` (view 0a1b2c,[1,2]\u{7f})");
        assert_eq!(
            c,
            sig("x.json: record 3: missing field `included` (view 9)")
        );
        assert_ne!(c, sig("x.json: record 3: pose has 15 numbers"));
        let d = sig("non-finite number `NaN x` at line 1");
        assert_eq!(d, sig("non-finite number `1e999` at line 7"));
        assert_eq!(signature(&Ok(())), "accepted");
    }
}
