//! The client side: `locate --warm` (and `embed --text --warm`) asks the warm process for its
//! index, starting one when none runs, and answers in-process whenever the warm path cannot
//! answer.
//!
//! **One call.** Connect to `<key>.sock` (only a socket file of this user with mode 0600,
//! and only a peer of this user); send the request with the identity expected. A located
//! answer is printed as `locate` prints its own. Otherwise:
//! - no socket, or a socket nobody listens on (a process that died): start one (below);
//! - a process of another build or protocol ([`WarmReply::Mismatch`]): ask it to stop, then
//!   start one; a stale one ([`WarmReply::Stale`]) has exited by itself: start one;
//! - a socket that must not be used (another user's, looser mode, not a socket): a warning,
//!   and the answer in-process; the file is left alone;
//! - an error reply, a timeout or a broken connection: the answer in-process, which also says
//!   in `locate`'s own words what was wrong with the request.
//!
//! **Starting.** Under an exclusive `flock` of `<key>.lock`: connect once more (another call
//! may just have started one), remove a socket file nobody listens on, start `vlloc serve
//! --warm` detached (its own process group, standard input and output `/dev/null`, standard
//! error `<key>.log`) and wait until it answers, at most [`START_WAIT`] (loading the model
//! takes what a one-shot `locate` takes, so waiting costs the first call about nothing and
//! spares the machine a second load). Calls that find the lock taken wait for the socket
//! for as long. A process that exits before answering, or a wait that runs out, leaves the
//! call to answer in-process.
use std::io::ErrorKind;
use std::os::unix::fs::OpenOptionsExt;
use std::os::unix::net::UnixStream;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use super::frame;
use super::runtime::{self, Paths, SocketFile};
use vlloc::store::index_dir::CATALOG_FILE;
use vlloc::wire::{
    MAX_WARM_EMBED, WarmEmbedding, WarmIdentity, WarmLocate, WarmLocated, WarmOp, WarmReply,
    WarmRequest, WarmStatus,
};

/// How long a call waits for a warm process to start.
pub const START_WAIT: Duration = Duration::from_secs(60);
/// How long a locate may take in the warm process before the call answers in-process.
pub const LOCATE_TIMEOUT: Duration = Duration::from_secs(120);
/// How long status and stop may take.
const QUICK_TIMEOUT: Duration = Duration::from_secs(5);
/// How often a waiting call looks again.
const POLL: Duration = Duration::from_millis(10);

/// The warm process a call wants: its files and identity.
pub struct Target {
    /// The index, canonical.
    pub index: PathBuf,
    /// `--model`, canonical.
    pub model: Option<PathBuf>,
    /// Its files.
    pub paths: Paths,
    identity: WarmIdentity,
}

impl Target {
    /// The warm process for `index` and `model` of this build (Err: no warm path, and why).
    pub fn new(index: &Path, model: Option<&Path>) -> Result<Target, String> {
        let index = std::fs::canonicalize(index)
            .map_err(|e| format!("{}: cannot open: {e}", index.display()))?;
        let model = model
            .map(|m| {
                std::fs::canonicalize(m).map_err(|e| format!("{}: cannot open: {e}", m.display()))
            })
            .transpose()?;
        let dir = runtime::runtime_dir()?;
        let paths = Paths::new(&dir, &index, model.as_deref())?;
        let build = super::build().ok_or("cannot read the vlloc executable's metadata")?;
        let identity = super::identity(build, &index, model.as_deref());
        Ok(Target {
            index,
            model,
            paths,
            identity,
        })
    }
}

/// Why a connection gave no usable process.
enum NoConnection {
    /// No socket, or nobody listening on it.
    NotRunning,
    /// A socket that must not be used.
    Refused(String),
    /// Something else failed.
    Failed(String),
}

/// Connects to the target's socket after checking the file, and checks the peer.
fn connect(socket: &Path) -> Result<UnixStream, NoConnection> {
    match runtime::check_socket(socket) {
        SocketFile::Absent => return Err(NoConnection::NotRunning),
        SocketFile::Refused(why) => return Err(NoConnection::Refused(why)),
        SocketFile::Usable => {}
    }
    let stream = match UnixStream::connect(socket) {
        Ok(s) => s,
        Err(e) if matches!(e.kind(), ErrorKind::ConnectionRefused | ErrorKind::NotFound) => {
            return Err(NoConnection::NotRunning);
        }
        Err(e) => return Err(NoConnection::Failed(format!("{}: {e}", socket.display()))),
    };
    match runtime::peer(&stream) {
        Ok((uid, _)) if uid == runtime::uid() => Ok(stream),
        Ok((uid, pid)) => Err(NoConnection::Refused(format!(
            "{}: answered by process {pid} of uid {uid}, not yours",
            socket.display()
        ))),
        Err(e) => Err(NoConnection::Failed(format!(
            "{}: cannot read the peer's credentials: {e}",
            socket.display()
        ))),
    }
}

/// Sends one request and reads its reply.
fn exchange(
    mut stream: UnixStream,
    request: &WarmRequest,
    timeout: Duration,
) -> std::io::Result<WarmReply> {
    stream.set_write_timeout(Some(QUICK_TIMEOUT))?;
    stream.set_read_timeout(Some(timeout))?;
    frame::write(&mut stream, request)?;
    frame::read(&mut stream, frame::MAX_REPLY)?
        .ok_or_else(|| std::io::Error::new(ErrorKind::UnexpectedEof, "closed without an answer"))
}

/// How one attempt ended.
enum Attempt {
    /// A located or embedded answer.
    Answered(WarmReply),
    /// No process to use: start one.
    Start,
    /// Answer in-process (with a warning to print, if any).
    InProcess(Option<String>),
}

fn attempt(target: &Target, request: &WarmRequest) -> Attempt {
    let stream = match connect(&target.paths.socket) {
        Ok(s) => s,
        Err(NoConnection::NotRunning) => return Attempt::Start,
        Err(NoConnection::Refused(why)) => {
            return Attempt::InProcess(Some(format!("not using the warm socket: {why}")));
        }
        Err(NoConnection::Failed(why)) => return Attempt::InProcess(Some(why)),
    };
    match exchange(stream, request, LOCATE_TIMEOUT) {
        Ok(reply @ (WarmReply::Located(_) | WarmReply::Embedded(_))) => Attempt::Answered(reply),
        Ok(WarmReply::Mismatch(_)) => {
            stop_and_wait(&target.paths.socket);
            Attempt::Start
        }
        Ok(WarmReply::Stale(_)) => {
            wait_gone(&target.paths.socket, QUICK_TIMEOUT);
            Attempt::Start
        }
        // The request's own fault: the in-process answer says it in locate's words.
        Ok(WarmReply::Error(_)) => Attempt::InProcess(None),
        Ok(other) => Attempt::InProcess(Some(format!("unexpected answer {other:?}"))),
        Err(e) if e.kind() == ErrorKind::WouldBlock || e.kind() == ErrorKind::TimedOut => {
            Attempt::InProcess(Some(format!(
                "the warm process did not answer within {} s",
                LOCATE_TIMEOUT.as_secs()
            )))
        }
        // A process that exited between connect and answer (idle, stopped): in-process.
        Err(_) => Attempt::InProcess(None),
    }
}

/// What the warm process starts with, when a call starts one.
pub struct Start {
    /// `--threads`, when the call was given it.
    pub threads: Option<usize>,
    /// Its idle timeout, seconds.
    pub idle_s: u64,
}

/// Answers `request` through the warm process for `index` and `model`, starting one if
/// needed; None: answer in-process (any warning already printed).
pub fn locate(
    index: &Path,
    model: Option<&Path>,
    request: WarmLocate,
    start: &Start,
) -> Option<WarmLocated> {
    let target = target_or_warn(index, model)?;
    match ask(&target, WarmOp::Locate(request), start)? {
        WarmReply::Located(answer) => Some(*answer),
        _ => None,
    }
}

/// `embed --text --warm`: the tokens and vector of each of `texts`, in order, encoded by the
/// warm process for `index` and `model` (in requests of [`MAX_WARM_EMBED`] descriptions);
/// None: encode in-process.
pub fn embed(
    index: &Path,
    model: Option<&Path>,
    texts: &[String],
    start: &Start,
) -> Option<Vec<WarmEmbedding>> {
    let target = target_or_warn(index, model)?;
    let mut all = Vec::with_capacity(texts.len());
    for chunk in embed_chunks(texts) {
        match ask(&target, WarmOp::Embed(chunk.to_vec()), start)? {
            WarmReply::Embedded(rows) if rows.len() == chunk.len() => all.extend(rows),
            _ => return None,
        }
    }
    Some(all)
}

/// `texts` in order, cut into requests the warm process reads: whole batches of 32 (the
/// batches `vlloc embed` encodes, so that the vectors are the same), at most
/// [`MAX_WARM_EMBED`] descriptions, and within a request frame as JSON (256 long descriptions
/// of multi-byte characters are over one, which the process would refuse unread; 32 of the
/// longest, escaped six bytes a character, still fit).
fn embed_chunks(texts: &[String]) -> Vec<&[String]> {
    const BATCH: usize = MAX_WARM_EMBED / 8;
    const BUDGET: usize = frame::MAX_REQUEST - (64 << 10);
    let json_bytes = |batch: &[String]| -> usize {
        batch
            .iter()
            .map(|t| serde_json::to_string(t).map_or(BUDGET, |s| s.len() + 1))
            .sum()
    };
    let mut chunks = Vec::new();
    let (mut start, mut end, mut bytes) = (0, 0, 0);
    for batch in texts.chunks(BATCH) {
        let size = json_bytes(batch);
        if end > start && (end - start + batch.len() > MAX_WARM_EMBED || bytes + size > BUDGET) {
            chunks.push(&texts[start..end]);
            (start, bytes) = (end, 0);
        }
        end += batch.len();
        bytes += size;
    }
    if start < texts.len() {
        chunks.push(&texts[start..]);
    }
    chunks
}

/// The target, or None with a warning; silently None for what is not an index, so that the
/// in-process answer says what is wrong with it in its own words.
fn target_or_warn(index: &Path, model: Option<&Path>) -> Option<Target> {
    if !index.join(CATALOG_FILE).is_file() || model.is_some_and(|m| !m.is_dir()) {
        return None;
    }
    Target::new(index, model)
        .map_err(|why| eprintln!("vlloc: warning: --warm: {why}; answering in-process"))
        .ok()
}

/// Sends `op` to the target's process, starting one if needed: its located or embedded
/// reply, or None (answer in-process; any warning already printed).
fn ask(target: &Target, op: WarmOp, start: &Start) -> Option<WarmReply> {
    let request = WarmRequest {
        expect: Some(target.identity.clone()),
        op,
    };
    // A start, then the answer; the third attempt is for a process replaced in between.
    for _ in 0..3 {
        match attempt(target, &request) {
            Attempt::Answered(reply) => return Some(reply),
            Attempt::InProcess(warning) => {
                if let Some(w) = warning {
                    eprintln!("vlloc: warning: --warm: {w}; answering in-process");
                }
                return None;
            }
            Attempt::Start => {
                if !start_or_wait(target, start) {
                    return None;
                }
            }
        }
    }
    None
}

/// Starts the warm process under the lock, or waits for the call that holds it to; true when
/// a process answers on the socket.
fn start_or_wait(target: &Target, start: &Start) -> bool {
    let lock = match std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .mode(0o600)
        .open(&target.paths.lock)
    {
        Ok(f) => f,
        Err(e) => {
            eprintln!(
                "vlloc: warning: --warm: {}: cannot open: {e}; answering in-process",
                target.paths.lock.display()
            );
            return false;
        }
    };
    let deadline = Instant::now() + START_WAIT;
    loop {
        match lock.try_lock() {
            Ok(()) => return spawn_and_wait(target, start, deadline),
            Err(std::fs::TryLockError::WouldBlock) => {
                // Another call is starting it: wait for the socket.
                if listening(&target.paths.socket) {
                    return true;
                }
                if Instant::now() >= deadline {
                    return false;
                }
                std::thread::sleep(POLL);
            }
            Err(std::fs::TryLockError::Error(e)) => {
                eprintln!(
                    "vlloc: warning: --warm: {}: cannot lock: {e}; answering in-process",
                    target.paths.lock.display()
                );
                return false;
            }
        }
    }
}

/// Whether a usable process listens on `socket`.
fn listening(socket: &Path) -> bool {
    connect(socket).is_ok()
}

/// With the lock held: starts the process unless one answers already, and waits for it.
fn spawn_and_wait(target: &Target, start: &Start, deadline: Instant) -> bool {
    let socket = &target.paths.socket;
    match connect(socket) {
        Ok(_) => return true,
        Err(NoConnection::NotRunning) => {
            // A socket file nobody listens on is a dead process's: ours to remove.
            if runtime::check_socket(socket) == SocketFile::Usable {
                let _ = std::fs::remove_file(socket);
            }
        }
        Err(NoConnection::Refused(why) | NoConnection::Failed(why)) => {
            eprintln!("vlloc: warning: --warm: {why}; answering in-process");
            return false;
        }
    }
    let log = match std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(&target.paths.log)
    {
        Ok(f) => f,
        Err(e) => {
            eprintln!(
                "vlloc: warning: --warm: {}: cannot write: {e}; answering in-process",
                target.paths.log.display()
            );
            return false;
        }
    };
    let Ok(exe) = std::env::current_exe() else {
        return false;
    };
    let mut command = Command::new(exe);
    command
        .args(["serve", "--warm", "--index"])
        .arg(&target.index)
        .arg("--idle")
        .arg(start.idle_s.to_string());
    if let Some(model) = &target.model {
        command.arg("--model").arg(model);
    }
    if let Some(threads) = start.threads {
        command.arg("--threads").arg(threads.to_string());
    }
    // Detached: it outlives this call, and a Ctrl-C at the terminal is not for it.
    command
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log)
        .process_group(0)
        .env_remove(super::WARM_ENV);
    let mut child = match command.spawn() {
        Ok(c) => c,
        Err(e) => {
            eprintln!(
                "vlloc: warning: --warm: cannot start vlloc serve --warm: {e}; answering in-process"
            );
            return false;
        }
    };
    eprintln!(
        "vlloc: started a warm process (pid {}) for {}; it exits after {} s idle \
         (`vlloc serve --status` / `--stop`)",
        child.id(),
        target.index.display(),
        start.idle_s
    );
    loop {
        if listening(socket) {
            return true;
        }
        if let Ok(Some(_)) = child.try_wait() {
            eprintln!(
                "vlloc: warning: --warm: the warm process exited before answering (see {}); \
                 answering in-process",
                target.paths.log.display()
            );
            return false;
        }
        if Instant::now() >= deadline {
            eprintln!(
                "vlloc: warning: --warm: the warm process did not start within {} s; \
                 answering in-process",
                START_WAIT.as_secs()
            );
            return false;
        }
        std::thread::sleep(POLL);
    }
}

/// Asks the process on `socket` to stop (whatever its identity: it is this user's) and
/// waits for its socket to go.
fn stop_and_wait(socket: &Path) -> bool {
    let Ok(stream) = connect(socket) else {
        return true;
    };
    let request = WarmRequest {
        expect: None,
        op: WarmOp::Stop,
    };
    let _ = exchange(stream, &request, QUICK_TIMEOUT);
    wait_gone(socket, QUICK_TIMEOUT)
}

/// Waits (at most `limit`) until nobody answers on `socket`.
fn wait_gone(socket: &Path, limit: Duration) -> bool {
    let deadline = Instant::now() + limit;
    while listening(socket) {
        if Instant::now() >= deadline {
            return false;
        }
        std::thread::sleep(POLL);
    }
    true
}

/// What `serve --status` found.
pub enum Found {
    /// A process answers.
    Running(WarmStatus),
    /// No socket file.
    None,
    /// A socket file nobody listens on.
    Dead,
    /// A socket file that is not used, and why.
    Refused(String),
}

/// The warm process of `target`, as `serve --status` reports it.
pub fn status(target: &Target) -> Result<Found, String> {
    let stream = match connect(&target.paths.socket) {
        Ok(s) => s,
        Err(NoConnection::NotRunning) => {
            return Ok(match runtime::check_socket(&target.paths.socket) {
                SocketFile::Absent => Found::None,
                _ => Found::Dead,
            });
        }
        Err(NoConnection::Refused(why)) => return Ok(Found::Refused(why)),
        Err(NoConnection::Failed(why)) => return Err(why),
    };
    let request = WarmRequest {
        expect: None,
        op: WarmOp::Status,
    };
    match exchange(stream, &request, QUICK_TIMEOUT) {
        Ok(WarmReply::Status(s)) => Ok(Found::Running(s)),
        Ok(other) => Err(format!("unexpected answer {other:?}")),
        Err(e) => Err(format!("{}: {e}", target.paths.socket.display())),
    }
}

/// `serve --stop`: stops the warm process of `target` (removing a dead socket file); what it
/// stopped.
pub fn stop(target: &Target) -> Result<Found, String> {
    let found = status(target)?;
    match &found {
        Found::Running(_) => {
            if !stop_and_wait(&target.paths.socket) {
                return Err(format!(
                    "{}: the warm process did not stop within {} s",
                    target.paths.socket.display(),
                    QUICK_TIMEOUT.as_secs()
                ));
            }
        }
        Found::Dead => {
            // Under the start lock, so that a process being started is not cut off.
            let lock = std::fs::OpenOptions::new()
                .write(true)
                .create(true)
                .truncate(false)
                .mode(0o600)
                .open(&target.paths.lock);
            if let Ok(lock) = &lock
                && lock.try_lock().is_ok()
                && !listening(&target.paths.socket)
            {
                let _ = std::fs::remove_file(&target.paths.socket);
            }
        }
        Found::None | Found::Refused(_) => {}
    }
    Ok(found)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embed_requests_stay_within_a_frame_and_keep_every_text_in_order() {
        // 256 of the longest descriptions, in two-byte characters that JSON keeps as they are,
        // and a batch in control characters it escapes six bytes each.
        let mut texts = vec!["é".repeat(4096); MAX_WARM_EMBED];
        texts.extend(std::iter::repeat_n("\u{1}".repeat(4096), 32));
        texts.extend((0..300).map(|i| format!("a kitchen {i}")));
        let chunks = embed_chunks(&texts);
        for chunk in &chunks {
            assert!(!chunk.is_empty() && chunk.len() <= MAX_WARM_EMBED);
            let request = WarmRequest {
                expect: None,
                op: WarmOp::Embed(chunk.to_vec()),
            };
            let bytes = serde_json::to_vec(&request).unwrap().len();
            assert!(bytes <= frame::MAX_REQUEST, "{bytes} bytes");
        }
        assert_eq!(chunks.concat(), texts);
        // Every cut falls between the batches of 32 that `vlloc embed` encodes.
        let mut at = 0;
        for chunk in &chunks[..chunks.len() - 1] {
            at += chunk.len();
            assert_eq!(at % 32, 0, "{at}");
        }
        assert!(chunks.len() > 2, "the long ones are split");
        assert!(embed_chunks(&[]).is_empty());
        let short: Vec<String> = (0..600).map(|i| i.to_string()).collect();
        let counts: Vec<usize> = embed_chunks(&short).iter().map(|c| c.len()).collect();
        assert_eq!(counts, [256, 256, 88]);
    }
}
