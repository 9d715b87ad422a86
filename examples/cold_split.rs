//! Where a one-shot `vlloc locate --scan` spends its time, stage by stage (a measurement aid for
//! docs/benchmarks.md, "Cold start"; the stages are timed one after another in one process):
//!
//! ```sh
//! cargo run --release --example cold_split -- INDEX SCAN "description"
//! ```
use std::time::Instant;
use vlloc::locate::{LocateRequest, Locator, open_index_model};
use vlloc::model::{EncoderOptions, runtime};
use vlloc::store::index_dir::IndexReader;

fn main() {
    let t_main = Instant::now();
    let args: Vec<String> = std::env::args().collect();
    let (index, scan, text) = (
        std::path::Path::new(&args[1]),
        args[2].clone(),
        args[3].clone(),
    );
    let mut last = Instant::now();
    let mut lap = |what: &str| {
        let now = Instant::now();
        eprintln!("{what:28} {:8.1} ms", (now - last).as_secs_f64() * 1e3);
        last = now;
    };
    let reader = IndexReader::open(index).unwrap();
    let snapshot = reader.snapshot(Some(std::slice::from_ref(&scan))).unwrap();
    lap("open index + snapshot");
    let model = open_index_model(&snapshot, index, None).unwrap();
    lap("open model dir (stat check)");
    let tok = model.tokenizer().unwrap();
    lap("tokenizer load");
    let _env = runtime::environment().unwrap();
    lap("ORT find+init");
    let enc0 = model
        .text_encoder(&EncoderOptions {
            cache: vlloc::model::SessionCache::Off,
            ..EncoderOptions::default()
        })
        .unwrap();
    lap("text encoder, no cache");
    drop(enc0);
    let enc = model.text_encoder(&EncoderOptions::default()).unwrap();
    lap("text encoder (tok+session)");
    eprintln!("cache: {:?}", enc.cache_status());
    let _ = enc.encode(&text).unwrap();
    lap("first encode");
    let _ = enc.encode(&text).unwrap();
    lap("second encode");
    drop((tok, enc));
    let locator = Locator::open(index, Some(std::slice::from_ref(&scan)), None, 2).unwrap();
    lap("Locator::open again (warm)");
    let mut req = LocateRequest::new(text);
    req.scan = Some(scan);
    let r = locator.locate(&req).unwrap();
    lap("locate");
    eprintln!("locate timings: {:?}", r.timings);
    eprintln!("main total {:.1} ms", t_main.elapsed().as_secs_f64() * 1e3);
}
