//! `vlloc locate`: where is the person who said this?
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

use super::args::{IndexDir, IndexModel, Output, Threads, read_at_most};
use vlloc::conversation::evidence::NegationMode;
use vlloc::locate::{Answer, LocateRequest, LocateResult, Locator, MAX_TURNS, asked_before_last};
use vlloc::model::tokenize::MAX_TEXT_CHARS;
use vlloc::output::svg::{MapSpec, write_map};
use vlloc::rerank::RerankMode;
use vlloc::search::Pooling;
use vlloc::wire::{
    LocateBody, LocateJson, RoomJson, SessionBody, create_session, post_locate, post_turn,
};

/// Arguments of `vlloc locate`.
#[derive(Debug, clap::Args)]
pub struct LocateArgs {
    /// What the person says about where they are; further arguments are further turns of
    /// the conversation ("I'm in a bedroom" "there's a window on my left"), fused into one
    /// answer.
    #[arg(value_name = "TURN", required_unless_present_any = ["turns_file", "session"])]
    pub turns: Vec<String>,
    /// Read the turns from FILE, one per line (empty lines are skipped; a line of only
    /// spaces is an error).
    #[arg(long = "turns", value_name = "FILE", conflicts_with = "turns")]
    pub turns_file: Option<PathBuf>,
    #[command(flatten)]
    pub index: IndexDir,
    /// The building to search; without it, every scan of the index.
    #[arg(long, value_name = "SCAN")]
    pub scan: Option<String>,
    /// Number of results (0 = every view) [default: 5].
    #[arg(long, value_name = "K")]
    pub top: Option<usize>,
    /// Reranking: none, expected-distance, within:R (metres), smooth:SIGMA (metres)
    /// [default: none].
    #[arg(long, value_name = "MODE")]
    pub rerank: Option<RerankMode>,
    /// Softmax temperature (probabilities ∝ exp(logit_scale · score / T)) [default: 1].
    #[arg(long, value_name = "T")]
    pub temperature: Option<f32>,
    /// Suggest the N yes/no questions that best tell the remaining views apart (expected
    /// information gain; needs --scan and the model's calibration; at most 20) [default: 0;
    /// 3 in a session].
    #[arg(long, value_name = "N", requires = "scan")]
    pub suggest: Option<usize>,
    /// A structured answer to a question, CATEGORY=yes|no ("table=no"), fused after the
    /// turns; repeatable. Needs the model's calibration.
    #[arg(long = "answer", value_name = "CATEGORY=yes|no", value_parser = parse_answer)]
    pub answers: Vec<Answer>,
    /// The last turn replies to the question about CATEGORY (a suggestion's "category":
    /// "mirror" for "Do you see a mirror?"), so "no", "I don't see one" or "yes" is read
    /// as being about it. Needs the model's calibration.
    #[arg(long, value_name = "CATEGORY")]
    pub asked: Option<String>,
    #[command(flatten)]
    pub output: Output,
    /// Write a top-down SVG map of the scan's probabilities (needs --scan).
    #[arg(long, value_name = "OUT.svg", requires = "scan")]
    pub map: Option<PathBuf>,
    /// The true view, starred on the map and reported in the table.
    #[arg(long, value_name = "VIEW", requires = "scan")]
    pub target: Option<String>,
    #[command(flatten)]
    pub model: IndexModel,
    /// Ask a running `vlloc serve` (e.g. http://127.0.0.1:7878) instead of loading the
    /// model and index here: warm latency.
    #[arg(long, value_name = "URL", conflicts_with_all = ["map", "target", "model"])]
    pub server: Option<String>,
    /// With --server: say the turns as the next turns of a kept conversation (a session of
    /// the server, which encodes only the new turns and reads each as the reply to the
    /// question it suggested first, as --asked does), printing the answer to all its turns
    /// so far. `--session new --scan S` starts one with this command's --top, --rerank,
    /// --temperature and --suggest (3 unless given) and prints its id, on stderr as
    /// "vlloc: session ID" (and alone on stdout, or as the session's JSON with --json, when
    /// no turn is given); `--session ID` continues it, under the settings it was started
    /// with. Sessions unused for the server's --session-idle are forgotten.
    #[arg(long, value_name = "ID|new", requires = "server", conflicts_with_all = ["approx", "answers", "asked"])]
    pub session: Option<String>,
    /// Without --scan: search through the HNSW graph built at index time instead of every
    /// view (faster on large indexes, may miss a few of the best views).
    ///
    /// The views found are scored exactly; probabilities are normalised over the
    /// candidates the graph returned (an upper bound of the exact probability). Falls back
    /// to exact search, with a warning, when the index has no graph for its live generation
    /// (the next `vlloc index` builds it); `--top 0` is always exact.
    #[arg(long, conflicts_with_all = ["scan", "map", "target"])]
    pub approx: bool,
    /// Pooling over a view's crops (crops view mode).
    #[arg(long, value_name = "max|mean", default_value_t = Pooling::Max, hide = true)]
    pub pooling: Pooling,
    #[command(flatten)]
    pub threads: Threads,
    /// Answer through a warm local process for this index (also VLLOC_WARM=1): the same
    /// output, without loading the model and index each time. The first call starts one
    /// (`vlloc serve --warm`, on a per-user Unix socket) and waits for it; it exits after
    /// $VLLOC_WARM_IDLE seconds without a request (default 600). Whenever the warm process
    /// cannot answer (none can start, a dead or foreign socket, an error), the call answers
    /// in-process. --map and --target are answered in-process.
    #[arg(long, conflicts_with = "server")]
    pub warm: bool,
}

/// Whether `--warm` or `VLLOC_WARM` asks for the warm path.
fn warm_asked(args: &LocateArgs) -> bool {
    args.warm
        || std::env::var(crate::serve::warm::WARM_ENV).is_ok_and(|v| {
            matches!(
                v.trim().to_ascii_lowercase().as_str(),
                "1" | "true" | "yes" | "on"
            )
        })
}

/// The idle timeout of a warm process this call starts: `VLLOC_WARM_IDLE` (1 to 86400), else
/// the default.
pub(super) fn warm_idle() -> u64 {
    let Ok(text) = std::env::var(crate::serve::warm::IDLE_ENV) else {
        return crate::serve::warm::IDLE_S;
    };
    match text.trim().parse::<u64>() {
        Ok(s) if (1..=crate::serve::warm::MAX_IDLE_S).contains(&s) => s,
        _ => {
            eprintln!(
                "vlloc: warning: {}={text:?} is not 1 to {} seconds; using {}",
                crate::serve::warm::IDLE_ENV,
                crate::serve::warm::MAX_IDLE_S,
                crate::serve::warm::IDLE_S
            );
            crate::serve::warm::IDLE_S
        }
    }
}

/// The engine's request for `args` and its turns.
fn request_of(args: &LocateArgs, turns: Vec<String>) -> LocateRequest {
    let turns_len = turns.len();
    LocateRequest {
        turns,
        scan: args.scan.clone(),
        top: args.top.unwrap_or(5),
        rerank: args.rerank.unwrap_or(RerankMode::None),
        temperature: args.temperature.unwrap_or(1.0),
        pooling: args.pooling,
        negation: NegationMode::Read,
        suggest: args.suggest.unwrap_or(0),
        answers: args.answers.clone(),
        asked: asked_of(args, turns_len),
    }
}

/// Prints an answer as `locate` does, in-process, warm or served: the engine's warnings, the
/// cut parts and the views without vectors on stderr, then the JSON or the table (with a
/// scan column when `across_scans`). An answer without a single result is an error on every
/// path, a served one too.
fn print_answer(
    out: &mut impl Write,
    args: &LocateArgs,
    doc: &LocateJson,
    warnings: &[String],
    views_without_vectors: usize,
    across_scans: bool,
) -> Result<()> {
    for warning in warnings {
        eprintln!("vlloc: warning: {warning}");
    }
    warn_truncated(&doc.turns);
    if views_without_vectors > 0 {
        eprintln!(
            "vlloc: note: {views_without_vectors} view(s) have no vector and cannot be answers (`vlloc info --index` lists them)",
        );
    }
    if doc.results.is_empty() {
        bail!("no view of the index has a vector to rank");
    }
    if args.output.json {
        serde_json::to_writer(&mut *out, doc)?;
        writeln!(out)?;
    } else {
        print_table(out, doc, across_scans)?;
    }
    Ok(())
}

/// Runs `vlloc locate`.
pub fn run(args: LocateArgs) -> Result<()> {
    if let (Some(server), Some(session)) = (&args.server, &args.session) {
        return run_session(server, session, &args);
    }
    if let Some(server) = &args.server {
        return run_remote(server, &args);
    }
    if warm_asked(&args) && args.map.is_none() && args.target.is_none() {
        let request = request_of(&args, turns_of(&args)?);
        let start = crate::serve::warm::client::Start {
            threads: args.threads.count,
            idle_s: warm_idle(),
        };
        let wire = crate::serve::warm::to_wire(&request, args.approx);
        if let Some(answer) = crate::serve::warm::client::locate(
            &args.index.dir,
            args.model.dir.as_deref(),
            wire,
            &start,
        ) {
            let mut out = std::io::stdout().lock();
            return print_answer(
                &mut out,
                &args,
                &answer.locate,
                &answer.warnings,
                answer.views_without_vectors,
                args.scan.is_none(),
            );
        }
    }
    let scans = args.scan.clone().map(|s| vec![s]);
    let locator = Locator::open(
        &args.index.dir,
        scans.as_deref(),
        args.model.dir.as_deref(),
        args.threads.get(),
    )?
    .with_approx(args.approx);
    let target = match (&args.target, &args.scan) {
        (Some(t), Some(s)) => Some(
            locator.snapshot.scans[s]
                .scan
                .view_index(t)
                .with_context(|| format!("--target {t}: no such view in scan {s}"))?,
        ),
        _ => None,
    };
    let request = request_of(&args, turns_of(&args)?);
    let result = locator.locate(&request)?;
    let mut out = std::io::stdout().lock();
    let doc = LocateJson::new(&request, &result);
    print_answer(
        &mut out,
        &args,
        &doc,
        &result.warnings,
        result.views_without_vectors,
        args.scan.is_none(),
    )?;
    let mut note = None;
    if let (Some(scan), Some(t)) = (&args.scan, target) {
        let slice = &locator.snapshot.scans[scan];
        let rank = result
            .order
            .iter()
            .position(|&v| v == t)
            .map_or("-".to_string(), |r| (r + 1).to_string());
        let dist = slice
            .distances
            .get(result.order[0], t)
            .map_or("unreachable".to_string(), |d| format!("{d:.2} m"));
        let line = format!("target rank {rank}, best guess {dist} from it (graph distance)");
        if !args.output.json {
            writeln!(
                out,
                "target {}: rank {rank}, best guess {dist} away",
                slice.scan.views[t].id
            )?;
        }
        note = Some(line);
    }
    if let (Some(path), Some(scan)) = (&args.map, &args.scan) {
        let slice = &locator.snapshot.scans[scan];
        let mut file = std::io::BufWriter::new(
            std::fs::File::create(path)
                .with_context(|| format!("cannot write {}", path.display()))?,
        );
        write_scan_map(&slice.scan, &request, &result, target, note, &mut file)
            .with_context(|| format!("cannot write {}", path.display()))?;
        file.flush()?;
    }
    // The process ends with this answer and its memory goes back with it: tearing the session
    // down first (freeing the packed weights, unmapping the model) only makes the caller wait.
    std::mem::forget(locator);
    Ok(())
}

/// The map of `--map` (and of `vlloc serve`'s page): `scan` under the answer `result` to
/// `request`, its top guesses numbered (`--top`, 1 to 10), `target` starred.
pub(crate) fn write_scan_map(
    scan: &vlloc::dataset::Scan,
    request: &LocateRequest,
    result: &LocateResult,
    target: Option<usize>,
    note: Option<String>,
    out: &mut impl Write,
) -> std::io::Result<()> {
    let spec = MapSpec {
        scan,
        probabilities: &result.probabilities,
        ranked: &result.order,
        numbered: request.top.clamp(1, 10),
        target,
        title: &request.description(),
        note,
        region_mass: &region_mass(scan, result),
    };
    write_map(&spec, out)
}

/// `--server`: the same output, answered by a running `vlloc serve`.
fn run_remote(server: &str, args: &LocateArgs) -> Result<()> {
    let mut turns = turns_of(args)?;
    let (text, turns) = if turns.len() == 1 {
        (turns.pop(), None)
    } else {
        (None, Some(turns))
    };
    let body = LocateBody {
        text,
        turns,
        scan: args.scan.clone(),
        top: Some(args.top.unwrap_or(5)),
        rerank: Some(
            args.rerank
                .as_ref()
                .unwrap_or(&RerankMode::None)
                .to_string(),
        ),
        temperature: Some(args.temperature.unwrap_or(1.0)),
        approx: args.approx.then_some(true),
        suggest: args.suggest.filter(|&n| n > 0),
        asked: args.asked.clone(),
        answers: (!args.answers.is_empty()).then(|| args.answers.clone()),
    };
    let answer = post_locate(server, &body)?;
    // serve's document carries neither the engine's warnings nor the count of views without
    // vectors; the cut parts are in its turns.
    let mut out = std::io::stdout().lock();
    print_answer(&mut out, args, &answer.locate, &[], 0, args.scan.is_none())
}

/// `--asked`: the question the last of `turns` turns replies to.
fn asked_of(args: &LocateArgs, turns: usize) -> Vec<Option<String>> {
    args.asked
        .as_deref()
        .map_or_else(Vec::new, |category| asked_before_last(turns, category))
}

/// `--server URL --session ID|new`: the turns said in a session of the server, the answer
/// to all of its turns printed as `--server` prints one.
fn run_session(server: &str, session: &str, args: &LocateArgs) -> Result<()> {
    let turns = if args.turns.is_empty() && args.turns_file.is_none() {
        Vec::new()
    } else {
        turns_of(args)?
    };
    let id = if session == "new" {
        let Some(scan) = &args.scan else {
            bail!("--session new needs --scan: a conversation is about one building");
        };
        let body = SessionBody {
            scan: scan.clone(),
            top: args.top,
            rerank: args.rerank.map(|r| r.to_string()),
            temperature: args.temperature,
            suggest: args.suggest,
        };
        let created = create_session(server, &body)?;
        eprintln!("vlloc: session {}", created.id);
        if turns.is_empty() {
            let mut out = std::io::stdout().lock();
            if args.output.json {
                serde_json::to_writer(&mut out, &created)?;
                writeln!(out)?;
            } else {
                writeln!(out, "{}", created.id)?;
            }
            return Ok(());
        }
        created.id
    } else {
        let given = [
            ("--scan", args.scan.is_some()),
            ("--top", args.top.is_some()),
            ("--rerank", args.rerank.is_some()),
            ("--temperature", args.temperature.is_some()),
            ("--suggest", args.suggest.is_some()),
        ];
        if let Some((flag, _)) = given.iter().find(|(_, given)| *given) {
            bail!(
                "{flag} is a setting of the session, fixed when it was started (--session new \
                 {flag} ...): leave it out to continue session {session}"
            );
        }
        if turns.is_empty() {
            bail!("--session {session}: say the next turn (TURN or --turns FILE)");
        }
        session.to_string()
    };
    let mut answer = None;
    for turn in &turns {
        answer = Some(post_turn(server, &id, turn)?);
    }
    let Some(answer) = answer else {
        return Ok(());
    };
    let mut out = std::io::stdout().lock();
    print_answer(&mut out, args, &answer.locate, &[], 0, false)
}

/// The most bytes `--turns FILE` may have: [`MAX_TURNS`] turns of the longest accepted
/// length, four UTF-8 bytes a character, and their line breaks.
const MAX_TURNS_FILE_BYTES: u64 = (MAX_TURNS * (MAX_TEXT_CHARS * 4 + 2)) as u64;

/// The turns: the positional arguments, or `--turns FILE`.
fn turns_of(args: &LocateArgs) -> Result<Vec<String>> {
    match &args.turns_file {
        Some(path) => read_turns(path),
        None => Ok(args.turns.clone()),
    }
}

/// Reads a turns file: one turn a line (a trailing `\r` dropped), empty lines skipped. A
/// line that is not UTF-8 or has only whitespace is an error naming the file and line.
fn read_turns(path: &Path) -> Result<Vec<String>> {
    let file = std::fs::File::open(path)
        .with_context(|| format!("--turns {}: cannot open", path.display()))?;
    let Some(bytes) = read_at_most(file, MAX_TURNS_FILE_BYTES)
        .with_context(|| format!("--turns {}: cannot read", path.display()))?
    else {
        bail!(
            "--turns {}: over {MAX_TURNS_FILE_BYTES} bytes ({MAX_TURNS} turns of at most \
             {MAX_TEXT_CHARS} characters)",
            path.display()
        );
    };
    let mut turns = Vec::new();
    for (n, line) in bytes.split(|&b| b == b'\n').enumerate() {
        let line = line.strip_suffix(b"\r").unwrap_or(line);
        if line.is_empty() {
            continue;
        }
        let text = std::str::from_utf8(line).map_err(|e| {
            anyhow::anyhow!(
                "--turns {}: line {}: not valid UTF-8 (at byte {} of the line)",
                path.display(),
                n + 1,
                e.valid_up_to()
            )
        })?;
        if text.trim().is_empty() {
            bail!(
                "--turns {}: line {}: the turn is only whitespace (remove the line or say \
                 something)",
                path.display(),
                n + 1
            );
        }
        if turns.len() == MAX_TURNS {
            bail!("--turns {}: more than {MAX_TURNS} turns", path.display());
        }
        turns.push(text.to_string());
    }
    if turns.is_empty() {
        bail!("--turns {}: the file has no turns", path.display());
    }
    Ok(turns)
}

/// `CATEGORY=yes|no` of `--answer`.
fn parse_answer(text: &str) -> Result<Answer, String> {
    let (category, said) = text
        .rsplit_once('=')
        .ok_or_else(|| format!("{text:?}: expected CATEGORY=yes or CATEGORY=no"))?;
    let yes = match said.trim().to_lowercase().as_str() {
        "yes" | "y" | "true" => true,
        "no" | "n" | "false" => false,
        other => return Err(format!("{text:?}: the answer is yes or no, not {other:?}")),
    };
    if category.trim().is_empty() {
        return Err(format!("{text:?}: no category before the ="));
    }
    Ok(Answer {
        category: category.trim().to_string(),
        yes,
    })
}

/// Warns for each part the encoder still had to cut: a clause (or word) longer than the
/// context on its own. A long turn that splits into parts that fit is not cut at all.
fn warn_truncated(turns: &[vlloc::wire::TurnJson]) {
    for t in turns.iter().filter(|t| t.truncated) {
        eprintln!(
            "vlloc: warning: a part of turn {} is {} tokens even on its own, over the model's \
             context, and was cut: {:?}",
            t.part_of + 1,
            t.tokens,
            t.text
        );
    }
}

/// The probability mass of each region of `scan` (indexed like `scan.regions`), for the map.
fn region_mass(scan: &vlloc::dataset::Scan, result: &LocateResult) -> Vec<f64> {
    let mut mass = vec![0.0; scan.regions.len()];
    for room in &result.rooms {
        if let Some(i) = scan
            .regions
            .iter()
            .position(|r| Some(r.index) == room.region)
        {
            mass[i] += room.probability;
        }
    }
    mass
}

/// A room in words: "level 0 bathroom 0.41", or the view for a view without a region.
fn room_words(room: &RoomJson, with_scan: bool) -> String {
    let scan = match (&room.scan, with_scan) {
        (Some(s), true) => format!("scan {s} "),
        _ => String::new(),
    };
    let level = room.level.map_or(String::new(), |l| format!("level {l} "));
    let name = match &room.room_type {
        Some(t) => t.clone(),
        None => format!("view {} (no room)", room.best_view),
    };
    format!("{scan}{level}{name} {:.2}", room.probability)
}

/// The rooms line under the table: the top room, or every room within half of its mass
/// when the answer is ambiguous ("2 bathrooms match: level 0 bathroom 0.41, ...").
fn rooms_line(doc: &LocateJson, with_scan: bool) -> Option<String> {
    let top = doc.rooms.first()?;
    if !doc.ambiguous {
        return Some(format!(
            "room: {} (best view {})",
            room_words(top, with_scan),
            top.best_view
        ));
    }
    let close: Vec<&RoomJson> = doc
        .rooms
        .iter()
        .take_while(|r| r.probability >= 0.5 * top.probability)
        .collect();
    let kind = match &top.room_type {
        Some(t) if close.iter().all(|r| r.room_type.as_ref() == Some(t)) => {
            if t.ends_with('s') {
                t.clone()
            } else {
                format!("{t}s")
            }
        }
        _ => "rooms".to_string(),
    };
    let named: Vec<String> = close.iter().map(|r| room_words(r, with_scan)).collect();
    Some(format!(
        "{} {kind} match: {}",
        close.len(),
        named.join(", ")
    ))
}

/// How the query was read, when that is not simply the turns as given: what counts for and
/// what against ("read as: for \"a hall.\"; against \"a window\""), so that a person sees a
/// negation was understood.
fn reading_line(doc: &LocateJson) -> Option<String> {
    let as_given = doc.turns.len() == doc.text.lines().count()
        && doc
            .turns
            .iter()
            .all(|t| t.evidence == "for" && t.split == "whole");
    if as_given {
        return None;
    }
    let parts: Vec<String> = doc
        .turns
        .iter()
        .map(|t| format!("{} {:?}", t.evidence, t.text))
        .collect();
    Some(format!("read as: {}", parts.join("; ")))
}

fn print_table(out: &mut impl Write, doc: &LocateJson, with_scan: bool) -> std::io::Result<()> {
    if let Some(line) = reading_line(doc) {
        writeln!(out, "{line}")?;
    }
    let hits = &doc.results;
    let scan_col = if with_scan {
        format!("{:<13}", "scan")
    } else {
        String::new()
    };
    writeln!(
        out,
        "{:>4}  {scan_col}{:<32}  {:<14} {:>24}  {:>7}  {:>11}",
        "rank", "view", "region", "position (m)", "score", "probability"
    )?;
    for h in hits {
        let scan = if with_scan {
            format!("{:<13}", h.scan.as_deref().unwrap_or("-"))
        } else {
            String::new()
        };
        let [x, y, z] = h.position;
        writeln!(
            out,
            "{:>4}  {scan}{:<32}  {:<14} {:>24}  {:>7.4}  {:>11.4}",
            h.rank,
            h.view,
            h.region.as_deref().unwrap_or("-"),
            format!("({x:.2}, {y:.2}, {z:.2})"),
            h.score,
            h.probability
        )?;
    }
    if let Some(line) = rooms_line(doc, with_scan) {
        writeln!(out, "{line}")?;
    }
    for s in &doc.suggestions {
        writeln!(
            out,
            "ask: {} ({:.2} bits; yes {:.0} %)",
            s.question,
            s.gain_bits,
            100.0 * s.p_yes
        )?;
    }
    Ok(())
}
