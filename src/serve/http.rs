//! The HTTP/1.1 side of `vlloc serve`: accepting connections, reading requests within bounds,
//! writing responses. Request heads are parsed by `httparse`; everything a client can make the
//! server hold is bounded here, because a loopback server is still reachable from every web
//! page open in a local browser:
//!
//! - a request head is at most [`Limits::max_head`] bytes and a body at most
//!   [`Limits::max_body`]; a larger declared body is refused with 413 before any of it is read
//!   (and the connection closed), chunked bodies with 411 (a length is required);
//! - a request must arrive whole within [`Limits::request_timeout`] from its first byte, and a
//!   kept-alive connection may idle for [`Limits::idle_timeout`]: a client that sends one byte
//!   a second holds one connection thread for seconds, never the server;
//! - at most [`Limits::max_connections`] connections are served at once (each on its own
//!   thread); one more gets 503 and is closed;
//! - a response must be taken whole within [`Limits::request_timeout`] too: a client that
//!   reads a large answer (a map, a panorama) a window at a time is cut off then, though each
//!   write made progress.
//!
//! A response is written from one buffer on a socket with `TCP_NODELAY`, and requests are
//! acknowledged at once (`TCP_QUICKACK`), so a kept-alive exchange never waits on Nagle's
//! algorithm and a delayed ACK, on either side.
use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use crate::serve::slots::Held;

/// The largest refused body that is still read (and dropped) before the 413 goes out.
const DRAIN_LIMIT: usize = 1 << 20;

/// What a connection may cost the server.
#[derive(Debug, Clone)]
pub struct Limits {
    /// Largest request head (request line and headers), bytes.
    pub max_head: usize,
    /// Largest request body, bytes.
    pub max_body: usize,
    /// Time for a whole request (head and body) to arrive, from its first byte, and for its
    /// whole response to be taken.
    pub request_timeout: Duration,
    /// Time a kept-alive connection may wait for its next request.
    pub idle_timeout: Duration,
    /// Connections served at once.
    pub max_connections: usize,
}

impl Default for Limits {
    fn default() -> Limits {
        Limits {
            max_head: 16 * 1024,
            max_body: 64 * 1024,
            request_timeout: Duration::from_secs(10),
            idle_timeout: Duration::from_secs(5),
            max_connections: 64,
        }
    }
}

/// A request, read whole.
#[derive(Debug)]
pub struct Request {
    /// `GET`, `POST`, ...
    pub method: String,
    /// The path, without the query string.
    pub path: String,
    /// Header names lower-cased, values trimmed, in order.
    pub headers: Vec<(String, String)>,
    /// The body.
    pub body: Vec<u8>,
}

impl Request {
    /// The first value of header `name` (lower case).
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_str())
    }
}

/// A response: a status and a JSON (or other) body.
#[derive(Debug)]
pub struct Response {
    /// HTTP status.
    pub status: u16,
    /// The Content-Type header.
    pub content_type: &'static str,
    /// The body.
    pub body: Vec<u8>,
    /// Further headers (e.g. the page's Content-Security-Policy).
    pub headers: Vec<(&'static str, &'static str)>,
}

impl Response {
    /// A JSON response.
    pub fn json(status: u16, body: String) -> Response {
        Response::bytes(status, "application/json", body.into_bytes())
    }

    /// A response of any type.
    pub fn bytes(status: u16, content_type: &'static str, body: Vec<u8>) -> Response {
        Response {
            status,
            content_type,
            body,
            headers: Vec::new(),
        }
    }

    /// The same response with one more header.
    pub fn with_header(mut self, name: &'static str, value: &'static str) -> Response {
        self.headers.push((name, value));
        self
    }

    /// An error answer: `{"error": message}`, the body of every error of `vlloc serve`.
    pub fn error(status: u16, message: &str) -> Response {
        let body = serde_json::to_string(&vlloc::wire::ErrorJson {
            error: message.to_string(),
        })
        .unwrap_or_default();
        Response::json(status, body)
    }
}

/// Why no request could be read from a connection.
enum ReadError {
    /// The client closed the connection (or never sent a byte before the idle timeout).
    Closed,
    /// The request is refused: answer this, then close.
    Refuse(u16, String),
}

/// Accepts connections on `listener` until the process ends, each served on its own thread
/// by `handle`.
pub fn run<H>(listener: TcpListener, limits: Limits, handle: H)
where
    H: Fn(&Request) -> Response + Send + Sync + 'static,
{
    let handle = Arc::new(handle);
    let active = Arc::new(AtomicUsize::new(0));
    for stream in listener.incoming() {
        let Ok(mut stream) = stream else {
            continue;
        };
        if active.load(Ordering::Acquire) >= limits.max_connections {
            let _ = write_response(
                &mut stream,
                &Response::error(503, "too many connections"),
                true,
                Duration::from_secs(1),
            );
            continue;
        }
        active.fetch_add(1, Ordering::AcqRel);
        let (handle, count, limits) = (Arc::clone(&handle), Arc::clone(&active), limits.clone());
        let spawned = std::thread::Builder::new()
            .name("vlloc-serve-connection".into())
            .spawn(move || {
                let _open = Held::taken(&count);
                serve_connection(stream, &limits, handle.as_ref());
            });
        if spawned.is_err() {
            active.fetch_sub(1, Ordering::AcqRel);
        }
    }
}

fn serve_connection(mut stream: TcpStream, limits: &Limits, handle: &dyn Fn(&Request) -> Response) {
    let _ = stream.set_nodelay(true);
    let within = limits.request_timeout;
    let mut pending: Vec<u8> = Vec::new();
    loop {
        match read_request(&mut stream, &mut pending, limits) {
            Ok((request, keep_alive)) => {
                let response = handle(&request);
                if write_response(&mut stream, &response, !keep_alive, within).is_err()
                    || !keep_alive
                {
                    return;
                }
            }
            Err(ReadError::Closed) => return,
            Err(ReadError::Refuse(status, message)) => {
                let _ = write_response(
                    &mut stream,
                    &Response::error(status, &message),
                    true,
                    within,
                );
                return;
            }
        }
    }
}

/// One read into `buf` of at most `room` bytes, waiting no later than `deadline`.
fn read_some(
    stream: &mut TcpStream,
    buf: &mut Vec<u8>,
    room: usize,
    deadline: Instant,
) -> Result<(), ReadError> {
    let too_slow = || ReadError::Refuse(408, "the request took too long to arrive".into());
    let mut chunk = [0u8; 8192];
    let room = room.clamp(1, chunk.len());
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(too_slow());
        }
        let _ = stream.set_read_timeout(Some(left));
        acknowledge_at_once(stream);
        match stream.read(&mut chunk[..room]) {
            Ok(0) => return Err(ReadError::Closed),
            Ok(n) => {
                buf.extend_from_slice(&chunk[..n]);
                return Ok(());
            }
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                return Err(too_slow());
            }
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(_) => return Err(ReadError::Closed),
        }
    }
}

/// Turns the delayed ACK off for what arrives next (Linux's `TCP_QUICKACK`, which the
/// kernel itself turns back off, hence before every read). A client that writes a request's
/// head and body in two writes with Nagle's algorithm on holds the body until the head is
/// acknowledged; delayed, that is about 40 ms per kept-alive request (measured by
/// `vlloc bench --sections serve`).
fn acknowledge_at_once(stream: &TcpStream) {
    #[cfg(any(target_os = "linux", target_os = "android"))]
    let _ = socket2::SockRef::from(stream).set_tcp_quickack(true);
    #[cfg(not(any(target_os = "linux", target_os = "android")))]
    let _ = stream;
}

/// Reads into `buf` until it holds `want` bytes (never more) or the deadline passes.
fn fill(
    stream: &mut TcpStream,
    buf: &mut Vec<u8>,
    want: usize,
    deadline: Instant,
) -> Result<(), ReadError> {
    while buf.len() < want {
        read_some(stream, buf, want - buf.len(), deadline)?;
    }
    Ok(())
}

/// Reads one request. `pending` holds bytes already read past the previous request
/// (pipelining) and keeps those past this one. Returns the request and whether the
/// connection stays open after the response.
fn read_request(
    stream: &mut TcpStream,
    pending: &mut Vec<u8>,
    limits: &Limits,
) -> Result<(Request, bool), ReadError> {
    // Wait for the first byte with the idle timeout, then give the request its own deadline.
    if pending.is_empty() {
        let idle = Instant::now() + limits.idle_timeout;
        match fill(stream, pending, 1, idle) {
            Ok(()) => {}
            Err(ReadError::Refuse(..)) => return Err(ReadError::Closed),
            Err(e) => return Err(e),
        }
    }
    let deadline = Instant::now() + limits.request_timeout;
    let head_len = loop {
        if let Some(end) = find_head_end(pending) {
            break end;
        }
        if pending.len() >= limits.max_head {
            return Err(ReadError::Refuse(
                431,
                format!("request head over {} bytes", limits.max_head),
            ));
        }
        read_some(stream, pending, limits.max_head - pending.len(), deadline)?;
    };
    let head = parse_head(&pending[..head_len])?;
    if head.length > limits.max_body {
        // A body of reasonable size is read and dropped first, so that the client finishes
        // sending and reads the answer; beyond that the connection is simply closed.
        if head.length <= DRAIN_LIMIT {
            fill(stream, pending, head_len + head.length, deadline)?;
        }
        return Err(ReadError::Refuse(
            413,
            format!("request body over {} bytes", limits.max_body),
        ));
    }
    let Head {
        method,
        path,
        headers,
        length,
        keep_alive,
    } = head;
    fill(stream, pending, head_len + length, deadline)?;
    let body = pending[head_len..head_len + length].to_vec();
    pending.drain(..head_len + length);
    Ok((
        Request {
            method,
            path,
            headers,
            body,
        },
        keep_alive,
    ))
}

/// A parsed request head: what [`read_request`] needs to read the body and answer.
#[derive(Debug)]
struct Head {
    method: String,
    /// The path, without the query string.
    path: String,
    /// Header names lower-cased, values trimmed, in order.
    headers: Vec<(String, String)>,
    /// The body's length (Content-Length; 0 without one).
    length: usize,
    /// Whether the connection stays open after the response.
    keep_alive: bool,
}

/// Parses a request head (request line and headers, through the blank line), without I/O.
fn parse_head(bytes: &[u8]) -> Result<Head, ReadError> {
    let mut headers = [httparse::EMPTY_HEADER; 64];
    let mut parsed = httparse::Request::new(&mut headers);
    match parsed.parse(bytes) {
        Ok(httparse::Status::Complete(_)) => {}
        Ok(httparse::Status::Partial) | Err(_) => {
            return Err(ReadError::Refuse(400, "malformed request head".into()));
        }
    }
    let method = parsed.method.unwrap_or_default().to_string();
    let target = parsed.path.unwrap_or_default();
    let path = target.split('?').next().unwrap_or_default().to_string();
    let http10 = parsed.version == Some(0);
    let headers: Vec<(String, String)> = parsed
        .headers
        .iter()
        .map(|h| {
            (
                h.name.to_ascii_lowercase(),
                String::from_utf8_lossy(h.value).trim().to_string(),
            )
        })
        .collect();
    let header = |name: &str| {
        headers
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_str())
    };
    if header("transfer-encoding").is_some() {
        return Err(ReadError::Refuse(
            411,
            "chunked bodies are not accepted: send Content-Length".into(),
        ));
    }
    let length = match header("content-length") {
        None => 0,
        Some(v) => v
            .parse::<usize>()
            .map_err(|_| ReadError::Refuse(400, format!("Content-Length {v:?} is not a number")))?,
    };
    let connection = header("connection").map(str::to_ascii_lowercase);
    let keep_alive = match connection.as_deref() {
        Some(c) if c.contains("close") => false,
        Some(c) if c.contains("keep-alive") => true,
        _ => !http10,
    };
    Ok(Head {
        method,
        path,
        headers,
        length,
        keep_alive,
    })
}

/// The length of the head (through the blank line) if `buf` holds all of it.
fn find_head_end(buf: &[u8]) -> Option<usize> {
    buf.windows(4).position(|w| w == b"\r\n\r\n").map(|i| i + 4)
}

fn reason(status: u16) -> &'static str {
    match status {
        200 => "OK",
        201 => "Created",
        204 => "No Content",
        400 => "Bad Request",
        403 => "Forbidden",
        404 => "Not Found",
        405 => "Method Not Allowed",
        408 => "Request Timeout",
        409 => "Conflict",
        410 => "Gone",
        411 => "Length Required",
        413 => "Content Too Large",
        415 => "Unsupported Media Type",
        421 => "Misdirected Request",
        431 => "Request Header Fields Too Large",
        500 => "Internal Server Error",
        503 => "Service Unavailable",
        _ => "",
    }
}

/// Writes the whole response in one call.
/// Writes `response` within `within` in all.
fn write_response(
    stream: &mut TcpStream,
    response: &Response,
    close: bool,
    within: Duration,
) -> std::io::Result<()> {
    let extra: String = response
        .headers
        .iter()
        .map(|(name, value)| format!("{name}: {value}\r\n"))
        .collect();
    // A 204 has no body, and so neither a type nor a length (RFC 9110, 8.6).
    let framing = if response.status == 204 {
        String::new()
    } else {
        format!(
            "Content-Type: {}\r\nContent-Length: {}\r\n",
            response.content_type,
            response.body.len()
        )
    };
    let head = format!(
        "HTTP/1.1 {} {}\r\n{framing}Cache-Control: no-store\r\nX-Content-Type-Options: nosniff\r\n{extra}{}\r\n",
        response.status,
        reason(response.status),
        if close { "Connection: close\r\n" } else { "" }
    );
    let mut out = Vec::with_capacity(head.len() + response.body.len());
    out.extend_from_slice(head.as_bytes());
    out.extend_from_slice(&response.body);
    write_within(stream, &out, within)
}

/// Writes all of `bytes` by `within` from now. A socket's write timeout bounds each write
/// alone, and a slow reader lets every write through a little: the deadline is for them all.
fn write_within(stream: &mut TcpStream, bytes: &[u8], within: Duration) -> std::io::Result<()> {
    let deadline = Instant::now() + within;
    let mut rest = bytes;
    while !rest.is_empty() {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(std::io::Error::new(
                ErrorKind::TimedOut,
                "the client took the answer too slowly",
            ));
        }
        stream.set_write_timeout(Some(left))?;
        match stream.write(rest) {
            Ok(0) => return Err(ErrorKind::WriteZero.into()),
            Ok(n) => rest = &rest[n..],
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

/// Whether a request's Host header names this loopback server (DNS rebinding: a page of
/// evil.example whose name resolves to 127.0.0.1 sends `Host: evil.example`).
pub fn host_is_local(host: Option<&str>, addr: SocketAddr) -> bool {
    let Some(host) = host else {
        return false;
    };
    // `name`, `name:port`, `[v6]` or `[v6]:port`.
    let (name, port) = match host.strip_prefix('[').and_then(|rest| rest.split_once(']')) {
        Some((inside, after)) => (format!("[{inside}]"), after.strip_prefix(':')),
        None => match host.rsplit_once(':') {
            Some((n, p)) => (n.to_string(), Some(p)),
            None => (host.to_string(), None),
        },
    };
    let port_ok = port.is_none_or(|p| p == addr.port().to_string());
    port_ok && matches!(name.as_str(), "localhost" | "127.0.0.1" | "[::1]")
}

/// Whether a Host header names this server by an IP address literal and its port (`--allow-remote`:
/// a machine elsewhere reaches the server by its address; DNS rebinding needs a name, so an
/// address literal is still not a page elsewhere).
pub fn host_is_address(host: Option<&str>, addr: SocketAddr) -> bool {
    host.and_then(|h| h.parse::<SocketAddr>().ok())
        .is_some_and(|a| a.port() == addr.port())
}

/// Whether a request's Origin (if any) is this server's own: browsers send it on every
/// cross-origin POST, so a page elsewhere cannot post to the server.
pub fn origin_is_local(origin: Option<&str>, addr: SocketAddr) -> bool {
    match origin {
        None => true,
        Some(o) => o
            .strip_prefix("http://")
            .is_some_and(|host| host_is_local(Some(host), addr)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_client_that_takes_a_large_answer_too_slowly_is_cut_off() {
        const BODY: usize = 32 << 20;
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let limits = Limits {
            request_timeout: Duration::from_millis(500),
            ..Limits::default()
        };
        std::thread::spawn(move || {
            run(listener, limits, |_| {
                Response::bytes(200, "application/octet-stream", vec![7; BODY])
            })
        });
        // Reads 16 KiB every 20 ms (each of the server's writes gets through) for `slowly`,
        // then the rest as fast as it comes: the bytes it got in all.
        let get = |slowly: Duration| {
            let mut s = TcpStream::connect(addr).unwrap();
            s.write_all(b"GET / HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
                .unwrap();
            let started = Instant::now();
            let mut got = Vec::new();
            let mut chunk = [0u8; 16 << 10];
            while started.elapsed() < slowly {
                match s.read(&mut chunk) {
                    Ok(0) | Err(_) => return got.len(),
                    Ok(n) => got.extend_from_slice(&chunk[..n]),
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = s.read_to_end(&mut got);
            got.len()
        };
        assert!(
            get(Duration::ZERO) > BODY,
            "a client that reads takes it all"
        );
        let slow = get(Duration::from_secs(2));
        assert!(slow < BODY, "{slow} bytes: not cut off");
    }

    #[test]
    fn local_hosts_and_origins() {
        let addr: SocketAddr = "127.0.0.1:7878".parse().unwrap();
        for ok in [
            "127.0.0.1:7878",
            "localhost:7878",
            "[::1]:7878",
            "localhost",
            "[::1]",
        ] {
            assert!(host_is_local(Some(ok), addr), "{ok}");
        }
        for bad in [
            "evil.example:7878",
            "127.0.0.1:80",
            "localhost.evil:7878",
            "",
        ] {
            assert!(!host_is_local(Some(bad), addr), "{bad}");
        }
        assert!(!host_is_local(None, addr));
        assert!(origin_is_local(None, addr));
        assert!(origin_is_local(Some("http://localhost:7878"), addr));
        assert!(!origin_is_local(Some("http://evil.example"), addr));
        assert!(!origin_is_local(Some("null"), addr));
    }

    #[test]
    fn the_head_ends_at_the_blank_line() {
        assert_eq!(
            find_head_end(b"GET / HTTP/1.1\r\nHost: x\r\n\r\nbody"),
            Some(27)
        );
        assert_eq!(find_head_end(b"GET / HTTP/1.1\r\nHost: x\r\n"), None);
    }
}

/// The fuzz target of request heads (the driver is `vlloc-fuzz`'s, see docs/fuzzing.md).
#[cfg(test)]
mod fuzz {
    use super::*;
    use vlloc_fuzz::{Outcome, Settings, Target};

    const HTTP_HEAD: Target = Target {
        name: "http_head",
        run: http_head,
        tokens: &[
            b"GET ",
            b"POST ",
            b" HTTP/1.1\r\n",
            b" HTTP/1.0\r\n",
            b"\r\n",
            b"\r\n\r\n",
            b"\n",
            b": ",
            b"Host: 127.0.0.1:7878\r\n",
            b"Host: [::1]:7878\r\n",
            b"Content-Length: ",
            b"Transfer-Encoding: chunked\r\n",
            b"Connection: close\r\n",
            b"Connection: keep-alive\r\n",
            b"Origin: http://localhost:7878\r\n",
            b"Content-Type: application/json\r\n",
            b"?",
            b"%00",
            b"\xff",
        ],
        max_len: 16 << 10,
    };

    /// The head as `read_request` cuts it (through the first blank line), then the checks
    /// `handle` makes on its headers.
    fn http_head(data: &[u8]) -> Outcome {
        let Some(end) = find_head_end(data) else {
            return Err("no blank line: read_request waits for more".into());
        };
        let addr: SocketAddr = "127.0.0.1:7878".parse().unwrap();
        let head = match parse_head(&data[..end]) {
            Ok(head) => head,
            Err(ReadError::Refuse(status, message)) => {
                assert!(matches!(status, 400 | 411), "status {status}: {message}");
                return Err(message);
            }
            Err(ReadError::Closed) => panic!("parsing a head never closes the connection"),
        };
        assert!(!head.path.contains('?'), "the query string is cut off");
        for (name, value) in &head.headers {
            assert_eq!(*name, name.to_ascii_lowercase());
            assert_eq!(value, value.trim());
        }
        let header = |name: &str| {
            head.headers
                .iter()
                .find(|(n, _)| n == name)
                .map(|(_, v)| v.as_str())
        };
        assert!(header("transfer-encoding").is_none());
        if let Some(host) = header("host")
            && host_is_local(Some(host), addr)
        {
            let local = ["localhost", "127.0.0.1", "[::1]"];
            assert!(
                local.iter().any(|l| host.starts_with(l)),
                "{host:?} taken as local"
            );
        }
        if let Some(origin) = header("origin")
            && origin_is_local(Some(origin), addr)
        {
            assert!(origin.starts_with("http://"), "{origin:?} taken as local");
        }
        Ok(())
    }

    #[test]
    fn fuzz_http_head() {
        match vlloc_fuzz::fuzz(&HTTP_HEAD, &Settings::from_env()) {
            Ok(report) => eprintln!("{report}"),
            Err(crash) => panic!("{crash}"),
        }
    }
}
