//! `vlloc bench --serve`: one short measurement (a probe) at a time, on request.
//!
//! On a shared VM the speed drifts by 20-40 % over minutes, more than the difference between
//! two programs that run the same ONNX Runtime build; whole-section runs minutes apart cannot
//! tell them apart. `tools/bench_paired.py` keeps vlloc and each Python baseline loaded and
//! asks them in turn for the same probe, so the two figures of a pair are taken seconds
//! apart and their ratio is little moved by the drift.
//!
//! Protocol: one probe name per line on stdin; one JSON object per line on stdout,
//! `{"probe", "value", "unit", "runs"}` or `{"probe", "error"}`. The first request of a probe
//! builds what it needs (encoders, stores) and is a warm-up like any other call. The sizes
//! are [`PROBE_SIZES`]'s, which `tools/bench_python.py --serve` repeats.
//!
//! The command-line probes (`locate/cold`, `locate/warm-cli`, `locate/server`) time whole
//! `vlloc locate` processes from spawn to exit, over the locate probes' index: one-shot, through
//! the warm process of `locate --warm` (started by the probe's first call, in a runtime
//! directory of the probe's own, and stopped when the probes end), and through a `vlloc serve`
//! child on a free loopback port. Only `locate/cold` has a Python counterpart (a fresh
//! interpreter per query); the other two are compared with it, and with each other, by
//! `tools/bench_paired.py`.
use std::collections::HashMap;
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde::Serialize;

use super::{
    BenchOptions, DESCRIPTIONS, all_scans_times, bench_index, bench_queries,
    build_index_of_random_vectors, fake_model, index_data, index_pipeline_rate, locate_request,
    median, ms, random_pixels, text_times, top_k_times, vision_rate_of, write_random_store,
};
use vlloc::locate::Locator;
use vlloc::model::{EncoderOptions, ModelDir, TextEncoder, VisionEncoder};
use vlloc::rerank::RerankMode;
use vlloc::store::index_dir::Snapshot;
use vlloc::store::vectors::{Dtype, VectorFile};

/// Every probe, with what one call measures. `tools/bench_python.py` uses the same names
/// and sizes.
pub const PROBE_SIZES: [(&str, &str); 12] = [
    (
        "text/p50",
        "median ms of 64 encodes, the 8 DESCRIPTIONS 8 times",
    ),
    ("vision/batch1", "median images/s of 16 batches of 1"),
    ("vision/batch8", "median images/s of 2 batches of 8"),
    ("vision/batch32", "median images/s of 2 batches of 32"),
    (
        "index/pipeline",
        "views/s of one index run over the index section's 1024x512 JPEGs, batch 8",
    ),
    (
        "search/10k",
        "median queries/s of 256 exact top-10 queries over the 10,000-view index",
    ),
    (
        "search/1M",
        "median queries/s of 5 exact top-10 queries over 1,000,000 f32 rows (200,000 with --quick)",
    ),
    (
        "locate/warm-scan",
        "median ms of 12 warm locates in the largest scan, expected-distance rerank",
    ),
    (
        "locate/warm-all",
        "median ms of 12 warm locates across all scans",
    ),
    (
        "locate/cold",
        "median ms of 3 one-shot `vlloc locate --scan` processes in the largest scan, spawn to exit",
    ),
    (
        "locate/warm-cli",
        "median ms of 8 `vlloc locate --warm --scan` processes, its warm process running",
    ),
    (
        "locate/server",
        "median ms of 8 `vlloc locate --server URL --scan` processes, a `vlloc serve` running",
    ),
];

/// Seconds the probes' warm process may idle (more than a round of every probe takes).
const WARM_IDLE_S: &str = "900";

/// One answer.
#[derive(Debug, Serialize)]
struct Answer<'a> {
    probe: &'a str,
    #[serde(skip_serializing_if = "Option::is_none")]
    value: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    unit: Option<&'static str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    runs: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    error: Option<String>,
}

/// What the probes have built so far, kept for the next call.
struct Probes<'a> {
    opts: &'a BenchOptions,
    model: Option<ModelDir>,
    tmp: tempfile::TempDir,
    text: Option<TextEncoder>,
    /// One session for every batch size, as the Python baseline has.
    vision: Option<VisionEncoder>,
    pixels: HashMap<usize, Vec<f32>>,
    small: Option<(Snapshot, Vec<Vec<f32>>)>,
    big: Option<(VectorFile, Vec<Vec<f32>>)>,
    index_data: Option<PathBuf>,
    /// The locate probes' index and its largest scan.
    index: Option<(PathBuf, String)>,
    locator: Option<Locator>,
    /// `locate --warm`'s runtime directory, once its warm process has been asked for.
    warm_runtime: Option<PathBuf>,
    /// The `vlloc serve` child of `locate/server` and its URL.
    server: Option<(Child, String)>,
}

/// Answers probes read from `input` until it ends.
pub fn serve(
    opts: &BenchOptions,
    input: impl BufRead,
    mut output: impl Write,
) -> anyhow::Result<()> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.threads.max(1))
        .build()?;
    let mut probes = Probes {
        opts,
        model: opts.model.as_deref().map(ModelDir::open).transpose()?,
        tmp: tempfile::tempdir()?,
        text: None,
        vision: None,
        pixels: HashMap::new(),
        small: None,
        big: None,
        index_data: None,
        index: None,
        locator: None,
        warm_runtime: None,
        server: None,
    };
    for line in input.lines() {
        let line = line?;
        let probe = line.trim();
        if probe.is_empty() {
            continue;
        }
        let answer = match pool.install(|| probes.measure(probe)) {
            Ok((value, unit, runs)) => Answer {
                probe,
                value: Some(value),
                unit: Some(unit),
                runs: Some(runs),
                error: None,
            },
            Err(e) => Answer {
                probe,
                value: None,
                unit: None,
                runs: None,
                error: Some(format!("{e:#}")),
            },
        };
        serde_json::to_writer(&mut output, &answer)?;
        writeln!(output)?;
        output.flush()?;
    }
    Ok(())
}

impl Probes<'_> {
    fn model(&self) -> anyhow::Result<&ModelDir> {
        self.model
            .as_ref()
            .ok_or_else(|| anyhow::anyhow!("this probe needs --model DIR"))
    }

    fn encoder_options(&self, max_batch: usize) -> EncoderOptions {
        EncoderOptions {
            intra_threads: self.opts.threads,
            max_batch,
            ..EncoderOptions::default()
        }
    }

    /// (value, unit, timed runs) of one call of `probe`.
    fn measure(&mut self, probe: &str) -> anyhow::Result<(f64, &'static str, usize)> {
        match probe {
            "text/p50" => {
                if self.text.is_none() {
                    let enc = self.model()?.text_encoder(&self.encoder_options(1))?;
                    self.text = Some(enc);
                }
                let enc = self.text.as_ref().expect("built above");
                Ok((median(text_times(enc, 64)?), "ms", 64))
            }
            "vision/batch1" | "vision/batch8" | "vision/batch32" => {
                let batch: usize = probe["vision/batch".len()..].parse()?;
                if self.vision.is_none() {
                    let enc = self.model()?.vision_encoder(&self.encoder_options(32))?;
                    self.vision = Some(enc);
                }
                let enc = self.vision.as_ref().expect("built above");
                let pixels = self
                    .pixels
                    .entry(batch)
                    .or_insert_with(|| random_pixels(enc, batch));
                let runs = (16 / batch).max(2);
                Ok((vision_rate_of(enc, pixels, batch, runs)?, "images/s", runs))
            }
            "index/pipeline" => {
                let views = if self.opts.quick { 24 } else { 64 };
                if self.index_data.is_none() {
                    self.index_data = Some(index_data(self.tmp.path(), views)?);
                }
                let data = self.index_data.as_ref().expect("built above");
                let rate = index_pipeline_rate(
                    self.tmp.path(),
                    self.model()?,
                    data,
                    8,
                    self.opts.threads,
                )?;
                Ok((rate, "views/s", 1))
            }
            "search/10k" => {
                if self.small.is_none() {
                    let dim = self.model.as_ref().map_or(512, |m| m.dim());
                    let dir = build_index_of_random_vectors(
                        self.tmp.path(),
                        dim,
                        fake_model(dim),
                        10_000,
                        None,
                        self.opts.layout.as_deref(),
                    )?;
                    let snap = vlloc::store::index_dir::IndexReader::open(&dir)?.snapshot(None)?;
                    self.small = Some((snap, bench_queries(dim)));
                }
                let (snap, queries) = self.small.as_ref().expect("built above");
                Ok((
                    1e3 / median(all_scans_times(snap, queries, 256)),
                    "queries/s",
                    256,
                ))
            }
            "search/1M" => {
                let dim = self.model.as_ref().map_or(512, |m| m.dim());
                if self.big.is_none() {
                    let rows = if self.opts.quick { 200_000 } else { 1_000_000 };
                    let path = self.tmp.path().join("probe-big-f32.vec");
                    let file = write_random_store(&path, rows, dim, Dtype::F32)?;
                    self.big = Some((file, bench_queries(dim)));
                }
                let (file, queries) = self.big.as_ref().expect("built above");
                Ok((
                    1e3 / median(top_k_times(file, &queries[..5])),
                    "queries/s",
                    5,
                ))
            }
            "locate/warm-scan" | "locate/warm-all" => {
                let (dir, largest) = self.index()?;
                if self.locator.is_none() {
                    let model = self.model()?.path();
                    let locator = Locator::open(&dir, None, Some(model), self.opts.threads)?;
                    self.locator = Some(locator);
                }
                let locator = self.locator.as_ref().expect("built above");
                let (scan, rerank) = if probe == "locate/warm-scan" {
                    (Some(largest.clone()), RerankMode::ExpectedDistance)
                } else {
                    (None, RerankMode::None)
                };
                let mut times = Vec::new();
                for i in 0..12 {
                    let req = locate_request(i, scan.clone(), rerank);
                    let t = Instant::now();
                    locator.locate(&req)?;
                    times.push(ms(t));
                }
                Ok((median(times), "ms", 12))
            }
            "locate/cold" | "locate/warm-cli" | "locate/server" => {
                let runs = if probe == "locate/cold" { 3 } else { 8 };
                Ok((median(self.cli_locates(probe, runs)?), "ms", runs))
            }
            other => anyhow::bail!(
                "unknown probe {other:?}: expected one of {}",
                PROBE_SIZES.map(|p| p.0).join(", ")
            ),
        }
    }
    /// The locate probes' index (built on first use) and its largest scan.
    fn index(&mut self) -> anyhow::Result<(PathBuf, String)> {
        if self.index.is_none() {
            let built = bench_index(self.tmp.path(), self.model()?, self.opts)?;
            self.index = Some(built);
        }
        Ok(self.index.clone().expect("built above"))
    }

    /// Spawn-to-exit ms of `runs` `vlloc locate --scan` processes of `probe`'s kind.
    fn cli_locates(&mut self, probe: &str, runs: usize) -> anyhow::Result<Vec<f64>> {
        let (dir, largest) = self.index()?;
        let model = self.model()?.path().to_path_buf();
        let threads = self.opts.threads.to_string();
        let answered_before = match probe {
            "locate/warm-cli" => Some(self.warm_answered(&dir, &model)?),
            _ => None,
        };
        let url = match probe {
            "locate/server" => Some(self.server_url(&dir, &model)?),
            _ => None,
        };
        let mut times = Vec::with_capacity(runs);
        for i in 0..runs {
            let mut cmd = Command::new(&self.opts.exe);
            cmd.arg("locate").env_remove(crate::serve::warm::WARM_ENV);
            match &url {
                Some(url) => cmd.args(["--server", url]),
                None => cmd
                    .arg("--index")
                    .arg(&dir)
                    .arg("--model")
                    .arg(&model)
                    .args(["--threads", &threads]),
            };
            if answered_before.is_some() {
                self.warm_env(&mut cmd).arg("--warm");
            }
            cmd.args(["--scan", &largest, DESCRIPTIONS[i % DESCRIPTIONS.len()]])
                .stdin(Stdio::null())
                .stdout(Stdio::null());
            let t = Instant::now();
            let status = cmd.status()?;
            times.push(ms(t));
            anyhow::ensure!(status.success(), "{probe}: vlloc locate failed ({status})");
        }
        if let Some(before) = answered_before {
            // A warm call that fell back to in-process says nothing: count the warm answers.
            let answered = self.warm_answered(&dir, &model)?;
            anyhow::ensure!(
                answered >= before + runs as u64,
                "{probe}: the warm process answered {} of {runs} calls (the rest fell back to \
                 in-process)",
                answered.saturating_sub(before)
            );
        }
        Ok(times)
    }

    /// The environment of the probes' `locate --warm` and `serve --status/--stop` calls.
    fn warm_env<'c>(&mut self, cmd: &'c mut Command) -> &'c mut Command {
        let dir = self
            .warm_runtime
            .get_or_insert_with(|| self.tmp.path().join("run"));
        // No text cache: the probes ask the same descriptions again, and each must cost its
        // encode, as the one-shot script's does.
        cmd.env(crate::serve::warm::runtime::RUNTIME_ENV, dir)
            .env(crate::serve::warm::IDLE_ENV, WARM_IDLE_S)
            .env(crate::serve::TEXT_CACHE_ENV, "0")
    }

    /// How many requests the warm process for `dir` has answered (0 with none running).
    fn warm_answered(&mut self, dir: &Path, model: &Path) -> anyhow::Result<u64> {
        let mut cmd = Command::new(&self.opts.exe);
        self.warm_env(&mut cmd)
            .args(["serve", "--status", "--index"])
            .arg(dir)
            .arg("--model")
            .arg(model)
            .stdin(Stdio::null());
        let out = cmd.output()?;
        anyhow::ensure!(
            out.status.success(),
            "vlloc serve --status failed: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        );
        let text = String::from_utf8_lossy(&out.stdout);
        if text.starts_with("no warm process") {
            return Ok(0);
        }
        text.split(", ")
            .find_map(|part| part.strip_suffix(" answered"))
            .and_then(|n| n.parse().ok())
            .ok_or_else(|| anyhow::anyhow!("vlloc serve --status: no answered count in {text:?}"))
    }

    /// The URL of the probes' `vlloc serve` child, started on first use on a free port.
    fn server_url(&mut self, dir: &Path, model: &Path) -> anyhow::Result<String> {
        if let Some((_, url)) = &self.server {
            return Ok(url.clone());
        }
        let mut child = Command::new(&self.opts.exe)
            .args(["serve", "--listen", "127.0.0.1:0", "--index"])
            .arg(dir)
            .arg("--model")
            .arg(model)
            .args(["--threads", &self.opts.threads.to_string()])
            .args(["--text-cache", "0"])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()?;
        let mut lines = std::io::BufReader::new(child.stderr.take().expect("piped")).lines();
        let mut url = None;
        for line in lines.by_ref() {
            let line = line?;
            if let Some(rest) = line.split("listening on ").nth(1) {
                url = rest.split_whitespace().next().map(str::to_string);
                break;
            }
            eprintln!("{line}");
        }
        let Some(url) = url else {
            let status = child.wait()?;
            anyhow::bail!("vlloc serve exited ({status}) without saying where it listens");
        };
        // Its stderr from here on, passed through so that the pipe never fills.
        std::thread::spawn(move || {
            for line in lines.map_while(Result::ok) {
                eprintln!("{line}");
            }
        });
        self.server = Some((child, url.clone()));
        Ok(url)
    }
}

impl Drop for Probes<'_> {
    /// Stops what the command-line probes started: the `vlloc serve` child and the warm process.
    fn drop(&mut self) {
        if let Some((mut child, _)) = self.server.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
        if self.warm_runtime.is_some()
            && let Some((dir, _)) = self.index.clone()
            && let Some(model) = self.model.as_ref().map(|m| m.path().to_path_buf())
        {
            let mut cmd = Command::new(&self.opts.exe);
            self.warm_env(&mut cmd)
                .args(["serve", "--stop", "--index"])
                .arg(&dir)
                .arg("--model")
                .arg(&model)
                .stdin(Stdio::null())
                .stdout(Stdio::null());
            let _ = cmd.status();
            // Leave the temporary directory to a process that has exited.
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn probes_answer_one_json_line_each_and_errors_do_not_stop_the_server() {
        let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-clip");
        let opts = |model: Option<PathBuf>| BenchOptions {
            model,
            sections: Vec::new(),
            threads: 1,
            quick: true,
            exe: PathBuf::new(),
            layout: None,
        };
        let answers = |opts: &BenchOptions, input: &[u8]| -> Vec<serde_json::Value> {
            let mut out = Vec::new();
            serve(opts, input, &mut out).unwrap();
            String::from_utf8(out)
                .unwrap()
                .lines()
                .map(|l| serde_json::from_str(l).unwrap())
                .collect()
        };
        let lines = answers(
            &opts(Some(fixture)),
            b"text/p50\nno/such\n\nvision/batch1\ntext/p50\n",
        );
        assert_eq!(lines.len(), 4, "{lines:?}");
        for (i, unit, runs) in [(0, "ms", 64), (2, "images/s", 16), (3, "ms", 64)] {
            assert_eq!(lines[i]["unit"], unit, "{lines:?}");
            assert!(lines[i]["value"].as_f64().unwrap() > 0.0);
            assert_eq!(lines[i]["runs"], runs);
        }
        assert!(
            lines[1]["error"]
                .as_str()
                .unwrap()
                .contains("unknown probe")
        );
        let lines = answers(&opts(None), b"text/p50\n");
        assert!(lines[0]["error"].as_str().unwrap().contains("--model"));
    }
}
