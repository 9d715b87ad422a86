//! `vlloc serve` on loopback: same answers as `locate`, clear 4xx errors, reload on commit.
use std::path::Path;

use std::time::{Duration, Instant};

use crate::util::{SMALL_SCANS, image_dataset, index_tiny, run_ok, tempdir, tiny_model, vlloc};

fn start(index: &str) -> crate::util::Served {
    crate::util::serve(&["--index", index])
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(60)))
        .build()
        .into()
}

fn post(url: &str, body: &str) -> (u16, serde_json::Value) {
    let mut r = agent()
        .post(&format!("{url}/locate"))
        .header("Content-Type", "application/json")
        .send(body)
        .unwrap();
    let status = r.status().as_u16();
    let text = r.body_mut().read_to_string().unwrap();
    (status, serde_json::from_str(&text).unwrap())
}

fn health(url: &str) -> serde_json::Value {
    let mut r = agent().get(&format!("{url}/health")).call().unwrap();
    serde_json::from_str(&r.body_mut().read_to_string().unwrap()).unwrap()
}

#[test]
fn serve_answers_like_locate_rejects_bad_requests_and_reloads() {
    let dir = tempdir();
    let data = image_dataset(&dir.path().join("data"), &SMALL_SCANS, 4);
    let idx = dir.path().join("index");
    let (d, i, m) = (data.to_str().unwrap(), idx.to_str().unwrap(), tiny_model());
    let m = m.to_str().unwrap();
    run_ok(&[
        "index",
        "--data",
        d,
        "--scans",
        "gZ6f7yhEvPG,YmJkqBEsHnH",
        "--model",
        m,
        "--index",
        i,
        "-q",
    ]);
    let server = start(i);
    let text = "a living room with a big grey sofa and a plant";
    for args in [
        vec!["--scan", "gZ6f7yhEvPG"],
        vec![
            "--scan",
            "YmJkqBEsHnH",
            "--rerank",
            "expected-distance",
            "--top",
            "0",
        ],
        vec![],
    ] {
        let mut local = vec!["locate", "--index", i, "--json"];
        local.extend(&args);
        local.push(text);
        let mut remote = vec!["locate", "--server", &server.url, "--json"];
        remote.extend(&args);
        remote.push(text);
        assert_eq!(run_ok(&remote), run_ok(&local), "{args:?}");
    }
    let (status, answer) = post(
        &server.url,
        &format!(r#"{{"text": "{text}", "scan": "gZ6f7yhEvPG", "top": 2}}"#),
    );
    assert_eq!(status, 200);
    assert_eq!(answer["results"].as_array().unwrap().len(), 2);
    for stage in ["encode_ms", "search_ms", "rerank_ms", "total_ms"] {
        assert!(answer["timings"][stage].as_f64().unwrap() >= 0.0, "{stage}");
    }

    let cases = [
        (r#"{"text": "x", "index": "/etc"}"#, 400, "unknown field"),
        (r#"{"text": 5}"#, 400, "invalid request"),
        ("not json", 400, "invalid request"),
        (r#"{"text": "x", "scan": "NOPE"}"#, 404, "not in the index"),
        (
            r#"{"text": "x", "scan": "gZ6f7yhEvPG", "rerank": "sideways"}"#,
            400,
            "rerank",
        ),
        (
            r#"{"text": "x", "rerank": "within:3"}"#,
            400,
            "needs --scan",
        ),
        (
            r#"{"text": "x", "scan": "gZ6f7yhEvPG", "temperature": -1}"#,
            400,
            "temperature",
        ),
    ];
    for (body, want, words) in cases {
        let (status, answer) = post(&server.url, body);
        let message = answer["error"].as_str().unwrap_or_default();
        assert_eq!(status, want, "{body}: {message}");
        assert!(message.contains(words), "{body}: {message}");
    }
    // A conversation: "turns" gets the CLI's fused answer, and `locate --server` sends them.
    let turns = [
        "I'm in a living room",
        "there is a grey sofa",
        "and a plant by the window",
    ];
    for args in [
        vec![
            "--scan",
            "gZ6f7yhEvPG",
            "--top",
            "0",
            "--rerank",
            "within:3",
        ],
        vec!["--top", "3"],
    ] {
        let mut body = serde_json::json!({ "turns": turns });
        for pair in args.chunks(2) {
            let key = pair[0].trim_start_matches("--");
            body[key] = match pair[1].parse::<usize>() {
                Ok(n) => n.into(),
                Err(_) => pair[1].into(),
            };
        }
        let (status, answer) = post(&server.url, &body.to_string());
        assert_eq!(status, 200, "{answer}");
        let mut local = vec!["locate", "--index", i, "--json"];
        local.extend(&args);
        local.extend(turns);
        let cli: serde_json::Value = serde_json::from_str(&run_ok(&local)).unwrap();
        for field in ["scan", "text", "results", "turns", "rooms", "ambiguous"] {
            assert_eq!(answer[field], cli[field], "{args:?}: {field}");
        }
        assert_eq!(answer["turns"].as_array().unwrap().len(), 3);
        let mut remote = vec!["locate", "--server", &server.url, "--json"];
        remote.extend(&args);
        remote.extend(turns);
        assert_eq!(run_ok(&remote), run_ok(&local), "{args:?}");
    }
    let many = serde_json::json!({ "turns": vec!["a bed"; 33] }).to_string();
    let turn_cases = [
        (r#"{"text": "x", "turns": ["y"]}"#, "exactly one"),
        (r#"{"scan": "gZ6f7yhEvPG"}"#, "exactly one"),
        (r#"{"turns": []}"#, "no turns"),
        (many.as_str(), "over the limit of 32"),
        (r#"{"turns": ["a bed", " "]}"#, "turn 2 of 2 is empty"),
    ];
    for (body, words) in turn_cases {
        let (status, answer) = post(&server.url, body);
        let message = answer["error"].as_str().unwrap_or_default();
        assert_eq!(status, 400, "{body}: {message}");
        assert!(message.contains(words), "{body}: {message}");
    }
    let long_turn = format!(r#"{{"turns": ["a bed", "{}"]}}"#, "word ".repeat(1000));
    assert_eq!(post(&server.url, &long_turn).0, 413);
    let huge = format!(r#"{{"text": "{}"}}"#, "a".repeat(100_000));
    assert_eq!(post(&server.url, &huge).0, 413);
    let long = format!(r#"{{"text": "{}"}}"#, "word ".repeat(1000));
    assert_eq!(post(&server.url, &long).0, 413);
    let r = agent()
        .get(&format!("{}/nowhere", server.url))
        .call()
        .unwrap();
    assert_eq!(r.status().as_u16(), 404);
    let r = agent()
        .get(&format!("{}/locate", server.url))
        .call()
        .unwrap();
    assert_eq!(r.status().as_u16(), 405);

    // A new generation is picked up without a restart.
    assert_eq!(health(&server.url)["scans"], 2);
    run_ok(&[
        "index",
        "--data",
        d,
        "--scans",
        "GdvgFV5R1Z5",
        "--model",
        m,
        "--index",
        i,
        "-q",
    ]);
    let deadline = Instant::now() + Duration::from_secs(20);
    while health(&server.url)["scans"] != 3 {
        assert!(
            Instant::now() < deadline,
            "the server did not pick up generation 2"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let (status, _) = post(
        &server.url,
        &format!(r#"{{"text": "{text}", "scan": "GdvgFV5R1Z5"}}"#),
    );
    assert_eq!(status, 200);
}

#[test]
fn serve_refuses_non_loopback_addresses() {
    let out = vlloc()
        .args(["serve", "--index", "nowhere", "--listen", "0.0.0.0:0"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("loopback only"), "{stderr}");
    assert!(stderr.contains("--allow-remote"), "{stderr}");
}

/// Every route, the page's included, refuses another Host (421) and another Origin (403);
/// the page and its files carry the Content-Security-Policy; POSTs must be JSON.
#[test]
fn every_route_refuses_foreign_hosts_and_origins_and_the_page_has_a_csp() {
    let dir = tempdir();
    let server = serve_one_small_scan(dir.path());
    let host = server.url.trim_start_matches("http://").to_string();
    let port = host.rsplit(':').next().unwrap().to_string();
    let scan = SMALL_SCANS[0];
    let body = format!(r#"{{"text": "a kitchen", "scan": "{scan}"}}"#);
    let request = |method: &str, path: &str, headers: &str| {
        let body = if method == "POST" { body.as_str() } else { "" };
        let raw = format!(
            "{method} {path} HTTP/1.1\r\n{headers}Content-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
            body.len()
        );
        raw_request(&server.url, raw.as_bytes())
    };
    let view = {
        let (status, text) = request("POST", "/locate", &format!("Host: {host}\r\n"));
        assert_eq!(status, 200, "{text}");
        let json: serde_json::Value =
            serde_json::from_str(text.split("\r\n\r\n").nth(1).unwrap()).unwrap();
        json["results"][0]["view"].as_str().unwrap().to_string()
    };
    let routes = [
        ("GET", "/".to_string()),
        ("GET", "/app.js".to_string()),
        ("GET", "/app.css".to_string()),
        ("GET", "/favicon.svg".to_string()),
        ("GET", "/health".to_string()),
        ("GET", "/scans".to_string()),
        ("POST", "/locate".to_string()),
        ("POST", "/map".to_string()),
        ("GET", format!("/thumbnail/{scan}/{view}")),
        ("GET", format!("/panorama/{scan}/{view}")),
        ("GET", "/nowhere".to_string()),
    ];
    for (method, path) in &routes {
        let foreign_host = format!("Host: evil.example:{port}\r\n");
        assert_eq!(
            request(method, path, &foreign_host).0,
            421,
            "{method} {path}"
        );
        assert_eq!(request(method, path, "").0, 421, "{method} {path}: no Host");
        let foreign_origin = format!("Host: {host}\r\nOrigin: http://evil.example\r\n");
        assert_eq!(
            request(method, path, &foreign_origin).0,
            403,
            "{method} {path}"
        );
        let null_origin = format!("Host: {host}\r\nOrigin: null\r\n");
        assert_eq!(
            request(method, path, &null_origin).0,
            403,
            "{method} {path}"
        );
        // This server's own Origin is fine (the images: no --data, so 404).
        let own = format!("Host: {host}\r\nOrigin: http://{host}\r\n");
        let (status, text) = request(method, path, &own);
        let want = if path.starts_with("/thumbnail")
            || path.starts_with("/panorama")
            || path == "/nowhere"
        {
            404
        } else {
            200
        };
        assert_eq!(status, want, "{method} {path}: {text}");
    }
    for path in ["/", "/app.js", "/app.css"] {
        let (status, text) = request("GET", path, &format!("Host: {host}\r\n"));
        assert_eq!(status, 200);
        let csp = text
            .lines()
            .find_map(|l| l.strip_prefix("Content-Security-Policy: "))
            .unwrap_or_else(|| panic!("{path} has no Content-Security-Policy"));
        assert!(csp.contains("default-src 'self'"), "{csp}");
        assert!(
            !csp.contains("unsafe-inline") && !csp.contains("*"),
            "{csp}"
        );
    }
    // POST /map is JSON only too, and needs a scan; the images refuse unknown ids.
    let raw = format!(
        "POST /map HTTP/1.1\r\nHost: {host}\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    assert_eq!(raw_request(&server.url, raw.as_bytes()).0, 415);
    let no_scan = r#"{"text": "a kitchen"}"#;
    let raw = format!(
        "POST /map HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{no_scan}",
        no_scan.len()
    );
    let (status, text) = raw_request(&server.url, raw.as_bytes());
    assert_eq!(status, 400, "{text}");
    // POST /map carries /locate's own answer for the same body: the page locates once.
    let (_, located) = post(&server.url, &body);
    let mut map = agent()
        .post(&format!("{}/map", server.url))
        .header("Content-Type", "application/json")
        .send(&body)
        .unwrap();
    let map: serde_json::Value =
        serde_json::from_str(&map.body_mut().read_to_string().unwrap()).unwrap();
    assert_eq!(map["answer"]["results"], located["results"]);
    assert_eq!(map["answer"]["rooms"], located["rooms"]);
    for path in [
        format!("/thumbnail/{scan}/..%2F..%2Fetc%2Fpasswd"),
        "/thumbnail/NOPE/x".to_string(),
        format!("/thumbnail/{scan}"),
        format!("/panorama/{scan}/%ff"),
    ] {
        let (status, text) = request("GET", &path, &format!("Host: {host}\r\n"));
        assert!(matches!(status, 400 | 404), "{path}: {text}");
    }
    let (status, _) = request("DELETE", "/", &format!("Host: {host}\r\n"));
    assert_eq!(status, 405);
}

/// Sends `raw` on a fresh connection and returns the status of the answer (0: none) and the
/// answer's text.
pub(crate) fn raw_request(url: &str, raw: &[u8]) -> (u16, String) {
    use std::io::{Read, Write};
    let addr = url.trim_start_matches("http://");
    let mut stream = std::net::TcpStream::connect(addr).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(30)))
        .unwrap();
    let _ = stream.write_all(raw);
    let mut answer = Vec::new();
    let _ = stream.read_to_end(&mut answer);
    let text = String::from_utf8_lossy(&answer).into_owned();
    let status = text
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    (status, text)
}

/// `vlloc serve` over a tiny-model index of one small scan built under `dir`.
fn serve_one_small_scan(dir: &Path) -> crate::util::Served {
    let data = image_dataset(&dir.join("data"), &SMALL_SCANS[..1], 4);
    let idx = dir.join("index");
    let (d, i) = (data.to_str().unwrap(), idx.to_str().unwrap());
    index_tiny(d, i);
    start(i)
}

/// One request must not kill or block the server: a huge declared body, a huge `top`, slow
/// clients, and requests that a web page elsewhere could make through a local browser (other
/// Host, other Origin, text/plain) are answered or refused, and the server keeps answering.
#[test]
fn hostile_requests_are_bounded_and_refused_and_the_server_keeps_answering() {
    let dir = tempdir();
    let server = serve_one_small_scan(dir.path());
    let host = server.url.trim_start_matches("http://").to_string();
    let post = |headers: &str, body: &str| {
        let raw = format!(
            "POST /locate HTTP/1.1\r\nHost: {host}\r\n{headers}Content-Length: {}\r\nConnection: close\r\n\r\n{body}",
            body.len()
        );
        raw_request(&server.url, raw.as_bytes())
    };
    let json = "Content-Type: application/json\r\n";
    // A declared body of a terabyte, never sent: refused before reading (it used to abort).
    let raw = format!(
        "POST /locate HTTP/1.1\r\nHost: {host}\r\n{json}Content-Length: 1000000000000\r\n\r\n"
    );
    assert_eq!(raw_request(&server.url, raw.as_bytes()).0, 413);
    // More results than views: every view, not a buffer of that size (it used to abort).
    let (status, text) = post(json, r#"{"text": "kitchen", "top": 100000000000}"#);
    assert_eq!(status, 200, "{text}");
    // What a page elsewhere can send: a "simple" text/plain request, another Origin, or
    // another Host (DNS rebinding).
    let body = r#"{"text": "kitchen"}"#;
    assert_eq!(post("Content-Type: text/plain\r\n", body).0, 415);
    assert_eq!(post("", body).0, 415);
    let (status, _) = post(&format!("{json}Origin: http://evil.example\r\n"), body);
    assert_eq!(status, 403);
    assert_eq!(
        post(&format!("{json}Origin: http://{host}\r\n"), body).0,
        200
    );
    let raw = format!(
        "GET /health HTTP/1.1\r\nHost: evil.example:{}\r\nConnection: close\r\n\r\n",
        host.rsplit(':').next().unwrap()
    );
    assert_eq!(raw_request(&server.url, raw.as_bytes()).0, 421);
    let raw =
        format!("POST /locate HTTP/1.1\r\nHost: {host}\r\nTransfer-Encoding: chunked\r\n\r\n");
    assert_eq!(raw_request(&server.url, raw.as_bytes()).0, 411);
    // Slow clients (a 60 KB body at a byte a second) hold their own connections only.
    let slow: Vec<std::net::TcpStream> = (0..8)
        .map(|_| {
            use std::io::Write;
            let mut s = std::net::TcpStream::connect(&host).unwrap();
            let head = format!(
                "POST /locate HTTP/1.1\r\nHost: {host}\r\n{json}Content-Length: 60000\r\n\r\n{{"
            );
            s.write_all(head.as_bytes()).unwrap();
            s
        })
        .collect();
    let started = Instant::now();
    assert_eq!(health(&server.url)["status"], "ok");
    let (status, _) = post(json, r#"{"text": "a kitchen", "top": 1}"#);
    assert_eq!(status, 200);
    assert!(
        started.elapsed() < Duration::from_secs(5),
        "answers waited for the slow clients: {:?}",
        started.elapsed()
    );
    drop(slow);
    // A request head that never ends is cut at its bound.
    let raw = format!(
        "GET /health HTTP/1.1\r\nHost: {host}\r\nX-Pad: {}",
        "a".repeat(20_000)
    );
    assert_eq!(raw_request(&server.url, raw.as_bytes()).0, 431);
    assert_eq!(health(&server.url)["status"], "ok");
}

/// Reads one `Content-Length` response from a kept-alive connection; returns its body.
fn read_kept_alive_response(stream: &mut std::net::TcpStream) -> String {
    use std::io::Read;
    let mut bytes = Vec::new();
    let mut byte = [0u8; 1];
    while !bytes.ends_with(b"\r\n\r\n") {
        assert_eq!(stream.read(&mut byte).unwrap(), 1, "connection closed");
        bytes.push(byte[0]);
    }
    let head = String::from_utf8(bytes).unwrap();
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    let length: usize = head
        .lines()
        .find_map(|l| l.strip_prefix("Content-Length: "))
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    let mut body = vec![0u8; length];
    stream.read_exact(&mut body).unwrap();
    String::from_utf8(body).unwrap()
}

/// Issue 20 item 8: a client that writes head and body separately with Nagle's algorithm on
/// (as many do) waited about 40 ms per kept-alive request for the server's delayed ACK. The
/// signature is every request taking 40 ms or more beyond the server's own time; it is
/// counted, not timed, so that a loaded machine's slow requests do not fail the test.
#[test]
fn kept_alive_requests_do_not_wait_for_a_delayed_ack() {
    use std::io::Write;
    let dir = tempdir();
    let server = serve_one_small_scan(dir.path());
    let host = server.url.trim_start_matches("http://").to_string();
    let mut stream = std::net::TcpStream::connect(&host).unwrap();
    stream.set_nodelay(false).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(30)))
        .unwrap();
    let requests = 16;
    let mut stalled = 0;
    for n in 0..requests + 2 {
        let body = format!(r#"{{"text": "a kitchen with {n} chairs", "top": 20}}"#);
        let head = format!(
            "POST /locate HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
            body.len()
        );
        let started = Instant::now();
        stream.write_all(head.as_bytes()).unwrap();
        stream.write_all(body.as_bytes()).unwrap();
        let answer: serde_json::Value =
            serde_json::from_str(&read_kept_alive_response(&mut stream)).unwrap();
        let round_trip_ms = started.elapsed().as_secs_f64() * 1e3;
        let server_ms = answer["timings"]["total_ms"].as_f64().unwrap();
        // The first two warm the connection (Linux acknowledges a new one's first segments at
        // once anyway).
        if n >= 2 && round_trip_ms - server_ms >= 38.0 {
            stalled += 1;
        }
    }
    assert!(
        stalled <= requests / 4,
        "{stalled} of {requests} kept-alive requests waited 38 ms or more beyond the server's work"
    );
}

/// serve keeps the text vectors of what it was asked (`--text-cache`): a description asked
/// again is a hit and answers the same; `--text-cache 0` keeps none.
#[test]
fn serve_keeps_text_vectors_and_says_so_in_health() {
    let dir = tempdir();
    let data = image_dataset(&dir.path().join("data"), &SMALL_SCANS[..1], 4);
    let idx = dir.path().join("index");
    index_tiny(data.to_str().unwrap(), idx.to_str().unwrap());
    let i = idx.to_str().unwrap();
    let body = r#"{"text": "a kitchen with a red kettle", "scan": "gZ6f7yhEvPG", "top": 0}"#;
    let cached = crate::util::serve(&["--index", i, "--text-cache", "2"]);
    let (status, first) = post(&cached.url, body);
    assert_eq!(status, 200, "{first}");
    let (_, again) = post(&cached.url, body);
    assert_eq!(first["results"], again["results"]);
    let stats = &health(&cached.url)["text_cache"];
    assert_eq!(
        (
            &stats["entries"],
            &stats["capacity"],
            &stats["hits"],
            &stats["misses"]
        ),
        (&1.into(), &2.into(), &1.into(), &1.into()),
        "{stats}"
    );
    drop(cached);
    let uncached = crate::util::serve(&["--index", i, "--text-cache", "0"]);
    post(&uncached.url, body);
    post(&uncached.url, body);
    let stats = &health(&uncached.url)["text_cache"];
    assert_eq!(
        (&stats["entries"], &stats["hits"]),
        (&0.into(), &0.into()),
        "{stats}"
    );
    let refused = crate::util::run_err(&["serve", "--index", i, "--text-cache", "99999999"]);
    assert!(refused.contains("--text-cache"), "{refused}");
}

/// An index none of whose views has a vector (the real graphs alone, without panoramas):
/// `locate` says so and fails the same way in-process, through `--server` and in a
/// session, instead of printing an empty table.
#[test]
fn locate_without_a_single_vector_fails_alike_in_process_and_through_serve() {
    let dir = tempdir();
    let idx = crate::util::index_without_vectors(dir.path());
    let i = idx.to_str().unwrap();
    let server = start(i);
    let (status, answer) = post(
        &server.url,
        &format!(r#"{{"text": "a bed", "scan": "{}"}}"#, SMALL_SCANS[0]),
    );
    assert_eq!(status, 200, "{answer}");
    assert_eq!(answer["results"], serde_json::json!([]), "{answer}");
    let scan = SMALL_SCANS[0];
    for args in [
        vec!["locate", "--index", i, "--scan", scan, "a bed"],
        vec!["locate", "--server", &server.url, "--scan", scan, "a bed"],
        vec![
            "locate",
            "--server",
            &server.url,
            "--scan",
            scan,
            "--json",
            "a bed",
        ],
        vec![
            "locate",
            "--server",
            &server.url,
            "--session",
            "new",
            "--scan",
            scan,
            "a bed",
        ],
    ] {
        let out = crate::util::run(&args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(
            stderr.contains("no view of the index has a vector to rank"),
            "{args:?}: {stderr}"
        );
        assert!(out.stdout.is_empty(), "{args:?}: {:?}", out.stdout);
    }
}
