//! Runs every library fuzz target for `VLLOC_FUZZ_SECONDS` (default 10) after replaying its
//! corpus: part of `cargo test --workspace`. `make fuzz` runs them longer. docs/fuzzing.md.
use vlloc_fuzz::alloc::LimitedAlloc;
use vlloc_fuzz::{Settings, Target, fuzz, targets};

#[global_allocator]
static ALLOC: LimitedAlloc = LimitedAlloc;

fn check(target: &Target) {
    match fuzz(target, &Settings::from_env()) {
        // The numbers of the run; shown with --nocapture (`make fuzz`).
        Ok(report) => eprintln!("{report}"),
        Err(crash) => panic!("{crash}"),
    }
}

#[test]
fn every_target_is_run_here() {
    let names: Vec<_> = targets::ALL.iter().map(|t| t.name).collect();
    let this_file = include_str!("fuzz.rs");
    for name in names {
        let upper = name.to_ascii_uppercase();
        assert!(
            this_file.contains(&format!("check(&targets::{upper})")),
            "{name} has no test here"
        );
    }
}

#[test]
fn connectivity() {
    check(&targets::CONNECTIVITY);
}

#[test]
fn house() {
    check(&targets::HOUSE);
}

#[test]
fn panorama_to_region() {
    check(&targets::PANORAMA_TO_REGION);
}

#[test]
fn queries() {
    check(&targets::QUERIES);
}

#[test]
fn vector_header() {
    check(&targets::VECTOR_HEADER);
}

#[test]
fn hnsw_manifest() {
    check(&targets::HNSW_MANIFEST);
}

#[test]
fn way() {
    check(&targets::WAY);
}

#[test]
fn utterance() {
    check(&targets::UTTERANCE);
}

#[test]
fn calibration() {
    check(&targets::CALIBRATION);
}

#[test]
fn scan_record() {
    check(&targets::SCAN_RECORD);
}
