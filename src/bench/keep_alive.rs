//! `vlloc bench` section `serve`: the latency a client of `vlloc serve` sees on a kept-alive
//! connection, over a real loopback socket, beside the work the server reports for the same
//! request (`timings.total_ms`).
//!
//! The difference, the transport's share, is what this section is for: a server that writes a
//! response in two pieces, or a client that sends its head and body in two writes with Nagle's
//! algorithm on, stalls each kept-alive request for the peer's delayed ACK (about 40 ms on
//! Linux) while the server did 1 ms of work. Clients differ here, so several are measured:
//! vlloc's own (`ureq`, as `locate --server` uses), a raw client writing each request in one
//! write, a raw client writing head and body separately with Nagle on (the naive client), and
//! curl reusing one connection for all its transfers (where curl is installed); each for a
//! small, a medium and a large answer (top 5, top 50, every view of the largest scan), and
//! vlloc's client with several connections at once.
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::Path;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use vlloc::model::ModelDir;
use vlloc::wire::{Answer, LocateBody};

use super::{BenchOptions, DESCRIPTIONS, Latency, Row, median, ms};

/// Kept-alive requests per client and answer size (after two warm-up requests).
fn requests(opts: &BenchOptions) -> usize {
    if opts.quick { 12 } else { 40 }
}

/// Runs the section on the index `dir` (model `model`, largest scan `scan`).
pub fn serve_bench(
    dir: &Path,
    model: &ModelDir,
    scan: &str,
    opts: &BenchOptions,
) -> anyhow::Result<Vec<Row>> {
    let addr = start_server(dir, model.path(), opts.threads)?;
    let n = requests(opts);
    let mut rows = Vec::new();
    for (size, top) in [("top 5", 5), ("top 50", 50), ("all views", 0)] {
        let body = |i: usize| LocateBody {
            text: Some(DESCRIPTIONS[i % DESCRIPTIONS.len()].into()),
            scan: Some(scan.into()),
            top: Some(top),
            ..LocateBody::default()
        };
        // Each client connects right before its requests: the server closes a connection
        // idle for 5 s, as it would be while another client is measured.
        let clients: [(&str, ClientKind); 3] = [
            ("vlloc's client (ureq)", ClientKind::Ureq),
            ("raw, one write", ClientKind::Raw { two_writes: false }),
            (
                "raw, head and body in two writes, Nagle on",
                ClientKind::Raw { two_writes: true },
            ),
        ];
        for (label, kind) in clients {
            let mut client = kind.connect(addr)?;
            let runs = timed(client.as_mut(), n, &body)?;
            rows.push(row(&format!("keep-alive {label}, {size}"), &runs));
        }
        if let Some(runs) = curl_runs(addr, n, &body)? {
            rows.push(row(&format!("keep-alive curl, {size}"), &runs));
        }
    }
    rows.push(concurrent(addr, scan, 4, n)?);
    Ok(rows)
}

/// One request's figures: the client's round trip, the server's work, the answer's size.
struct Run {
    round_trip_ms: f64,
    server_ms: f64,
    bytes: usize,
}

fn row(name: &str, runs: &[Run]) -> Row {
    let trip = Latency::of(runs.iter().map(|r| r.round_trip_ms).collect());
    let overhead = Latency::of(runs.iter().map(|r| r.round_trip_ms - r.server_ms).collect());
    let server = median(runs.iter().map(|r| r.server_ms).collect());
    let bytes = median(runs.iter().map(|r| r.bytes as f64).collect());
    Row {
        section: "serve",
        name: format!("{name}: round trip less server work (p50)"),
        value: overhead.p50_ms,
        unit: "ms",
        detail: format!(
            "overhead p90 {:.2} p99 {:.2} ms; round trip p50 {:.2} p90 {:.2} ms; server work p50 {server:.2} ms; {bytes:.0}-byte answers; {} requests on one connection",
            overhead.p90_ms, overhead.p99_ms, trip.p50_ms, trip.p90_ms, trip.runs
        ),
    }
}

/// Two warm-up requests, then `n` timed ones.
fn timed(
    client: &mut dyn Client,
    n: usize,
    body: &dyn Fn(usize) -> LocateBody,
) -> anyhow::Result<Vec<Run>> {
    let mut runs = Vec::with_capacity(n);
    for i in 0..n + 2 {
        let request = serde_json::to_vec(&body(i))?;
        let t = Instant::now();
        let answer = client.post(&request)?;
        let round_trip_ms = ms(t);
        let parsed: Answer = serde_json::from_slice(&answer)
            .map_err(|e| anyhow::anyhow!("serve's answer does not parse: {e}"))?;
        if i >= 2 {
            runs.push(Run {
                round_trip_ms,
                server_ms: parsed.timings.total_ms,
                bytes: answer.len(),
            });
        }
    }
    Ok(runs)
}

/// `clients` connections of vlloc's client at once, each sending `n` requests in turn.
fn concurrent(addr: SocketAddr, scan: &str, clients: usize, n: usize) -> anyhow::Result<Row> {
    let started = Instant::now();
    let all: Vec<Vec<Run>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..clients)
            .map(|c| {
                s.spawn(move || {
                    let mut client = UreqClient::new(addr);
                    timed(&mut client, n, &|i| LocateBody {
                        text: Some(DESCRIPTIONS[(i + c) % DESCRIPTIONS.len()].into()),
                        scan: Some(scan.into()),
                        top: Some(5),
                        ..LocateBody::default()
                    })
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a client panicked")))
            })
            .collect::<anyhow::Result<_>>()
    })?;
    let seconds = started.elapsed().as_secs_f64();
    let runs: Vec<Run> = all.into_iter().flatten().collect();
    let requests = runs.len();
    let mut row = row(
        &format!("keep-alive vlloc's client, top 5, {clients} connections at once"),
        &runs,
    );
    row.detail = format!(
        "{}; {:.1} requests/s in all (server work includes the wait for a worker)",
        row.detail.replace(
            " on one connection",
            &format!(" over {clients} connections")
        ),
        (requests + 2 * clients) as f64 / seconds
    );
    Ok(row)
}

/// Starts `vlloc serve` on a free loopback port in this process and returns its address once
/// it listens. The server thread ends with the process.
fn start_server(dir: &Path, model: &Path, threads: usize) -> anyhow::Result<SocketAddr> {
    let (sent, listening) = mpsc::channel();
    let (dir, model) = (dir.to_path_buf(), model.to_path_buf());
    std::thread::Builder::new()
        .name("vlloc-bench-serve".into())
        .spawn(move || {
            let failed = sent.clone();
            let listen = SocketAddr::from(([127, 0, 0, 1], 0));
            let options = crate::serve::Options {
                index: &dir,
                model: Some(&model),
                data: None,
                listen,
                allow_remote: false,
                threads,
                workers: 4,
                session_idle: Duration::from_secs(crate::serve::SESSION_IDLE_S),
                max_sessions: crate::serve::MAX_SESSIONS,
                // The probes ask the same descriptions again: each must cost its encode.
                text_cache: 0,
            };
            let result = crate::serve::serve(options, |addr| {
                let _ = sent.send(Ok(addr));
            });
            if let Err(e) = result {
                let _ = failed.send(Err(e));
            }
        })?;
    listening
        .recv_timeout(Duration::from_secs(120))
        .map_err(|_| anyhow::anyhow!("vlloc serve did not start within 120 s"))?
}

/// The clients measured.
#[derive(Clone, Copy)]
enum ClientKind {
    Ureq,
    Raw { two_writes: bool },
}

impl ClientKind {
    fn connect(self, addr: SocketAddr) -> anyhow::Result<Box<dyn Client>> {
        Ok(match self {
            ClientKind::Ureq => Box::new(UreqClient::new(addr)),
            ClientKind::Raw { two_writes } => Box::new(RawClient::connect(addr, two_writes)?),
        })
    }
}

/// An HTTP client that keeps its connection.
trait Client {
    /// POSTs `body` to /locate and returns the answer's body.
    fn post(&mut self, body: &[u8]) -> anyhow::Result<Vec<u8>>;
}

/// `ureq` with one agent, which keeps its connection alive as `locate --server`'s does.
struct UreqClient {
    agent: ureq::Agent,
    url: String,
}

impl UreqClient {
    fn new(addr: SocketAddr) -> UreqClient {
        let agent = ureq::Agent::config_builder()
            .http_status_as_error(true)
            .timeout_global(Some(Duration::from_secs(60)))
            .build()
            .into();
        UreqClient {
            agent,
            url: format!("http://{addr}/locate"),
        }
    }
}

impl Client for UreqClient {
    fn post(&mut self, body: &[u8]) -> anyhow::Result<Vec<u8>> {
        let mut response = self
            .agent
            .post(&self.url)
            .content_type("application/json")
            .send(body)?;
        Ok(response.body_mut().read_to_vec()?)
    }
}

/// HTTP/1.1 by hand over one `TcpStream`, writing each request in one write or, as a naive
/// client does, the head and the body in two (with Nagle's algorithm left on).
struct RawClient {
    stream: TcpStream,
    addr: SocketAddr,
    two_writes: bool,
    pending: Vec<u8>,
}

impl RawClient {
    fn connect(addr: SocketAddr, two_writes: bool) -> anyhow::Result<RawClient> {
        let stream = TcpStream::connect(addr)?;
        stream.set_nodelay(false)?;
        stream.set_read_timeout(Some(Duration::from_secs(60)))?;
        Ok(RawClient {
            stream,
            addr,
            two_writes,
            pending: Vec::new(),
        })
    }
}

impl Client for RawClient {
    fn post(&mut self, body: &[u8]) -> anyhow::Result<Vec<u8>> {
        let head = format!(
            "POST /locate HTTP/1.1\r\nHost: {}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
            self.addr,
            body.len()
        );
        if self.two_writes {
            self.stream.write_all(head.as_bytes())?;
            self.stream.write_all(body)?;
        } else {
            self.stream.write_all(&[head.as_bytes(), body].concat())?;
        }
        read_response(&mut self.stream, &mut self.pending)
    }
}

/// Reads one response (status 200 and a Content-Length) from `stream`; bytes read past it
/// stay in `pending` for the next one.
fn read_response(stream: &mut TcpStream, pending: &mut Vec<u8>) -> anyhow::Result<Vec<u8>> {
    let mut chunk = [0u8; 64 * 1024];
    loop {
        let mut headers = [httparse::EMPTY_HEADER; 16];
        let mut response = httparse::Response::new(&mut headers);
        if let httparse::Status::Complete(head_len) = response.parse(pending)? {
            anyhow::ensure!(
                response.code == Some(200),
                "serve answered {:?}",
                response.code
            );
            let length: usize = response
                .headers
                .iter()
                .find(|h| h.name.eq_ignore_ascii_case("content-length"))
                .and_then(|h| std::str::from_utf8(h.value).ok()?.trim().parse().ok())
                .ok_or_else(|| anyhow::anyhow!("serve's answer has no Content-Length"))?;
            while pending.len() < head_len + length {
                let got = stream.read(&mut chunk)?;
                anyhow::ensure!(got > 0, "serve closed the connection mid-answer");
                pending.extend_from_slice(&chunk[..got]);
            }
            let body = pending[head_len..head_len + length].to_vec();
            pending.drain(..head_len + length);
            return Ok(body);
        }
        let got = stream.read(&mut chunk)?;
        anyhow::ensure!(got > 0, "serve closed the connection");
        pending.extend_from_slice(&chunk[..got]);
    }
}

/// curl sending all the requests as transfers of one invocation, which reuses the
/// connection; `None` where curl is not installed. Each answer is printed with its
/// `time_total` on the line after it.
fn curl_runs(
    addr: SocketAddr,
    n: usize,
    body: &dyn Fn(usize) -> LocateBody,
) -> anyhow::Result<Option<Vec<Run>>> {
    let url = format!("http://{addr}/locate");
    let mut command = std::process::Command::new("curl");
    for i in 0..n + 2 {
        if i > 0 {
            command.arg("--next");
        }
        command
            .args(["-sS", "-w", "\n%{time_total}\n", "-H"])
            .arg("Content-Type: application/json")
            .arg("--data-binary")
            .arg(serde_json::to_string(&body(i))?)
            .arg(&url);
    }
    let output = match command.output() {
        Ok(output) => output,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e.into()),
    };
    anyhow::ensure!(
        output.status.success(),
        "curl failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let text = String::from_utf8(output.stdout)?;
    let lines: Vec<&str> = text.lines().collect();
    anyhow::ensure!(
        lines.len() == 2 * (n + 2),
        "curl printed {} lines for {} transfers",
        lines.len(),
        n + 2
    );
    let mut runs = Vec::new();
    for pair in lines.chunks(2).skip(2) {
        let answer: Answer = serde_json::from_str(pair[0])?;
        runs.push(Run {
            round_trip_ms: pair[1].trim().parse::<f64>()? * 1e3,
            server_ms: answer.timings.total_ms,
            bytes: pair[0].len(),
        });
    }
    Ok(Some(runs))
}
