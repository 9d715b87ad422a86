//! The fuzz targets of the engine's and the dataset crate's parsers: one function per format,
//! from bytes to the real parser, checking the invariants the parser documents. The HTTP
//! request head and the `POST /locate` body are parsed in the binary, so their targets are
//! in `src/serve/` (tests there use this crate's driver).
use std::collections::HashSet;
use std::path::Path;

use vlloc::graph::DistMatrix;
use vlloc::search::hnsw::check_manifest;
use vlloc::store::vectors::{FORMAT_VERSION, HEADER_LEN, Header, MAGIC};
use vlloc_dataset::connectivity::{navigable_edges, parse_connectivity};
use vlloc_dataset::house::{House, parse_house, parse_panorama_to_region};
use vlloc_dataset::queries::parse_queries;
use vlloc_dataset::way::parse_way;
use vlloc_dataset::{Scan, ScanObject, region_name};

use crate::driver::{Outcome, Target};

/// Every library target, in the order `cargo test` runs them.
pub const ALL: &[Target] = &[
    CONNECTIVITY,
    HOUSE,
    PANORAMA_TO_REGION,
    QUERIES,
    VECTOR_HEADER,
    HNSW_MANIFEST,
    WAY,
    UTTERANCE,
    CALIBRATION,
    SCAN_RECORD,
];

/// Punctuation, literals and numbers every JSON target gets.
macro_rules! json_tokens {
    ($($extra:literal),* $(,)?) => {
        &[
            b"{", b"}", b"[", b"]", b",", b":", b"\"", b"\"\"", b"null", b"true", b"false",
            b"0", b"-1", b"1e999", b"NaN", b"Infinity", b"\\u0000", b"\\ud800", b"\\\"", b" ",
            b"\n", $($extra),*
        ]
    };
}

/// `connectivity/<scan>_connectivity.json`, through to the scan and its distances.
pub const CONNECTIVITY: Target = Target {
    name: "connectivity",
    run: connectivity,
    tokens: json_tokens!(
        b"\"image_id\"",
        b"\"pose\"",
        b"\"included\"",
        b"\"visible\"",
        b"\"unobstructed\"",
        b"\"height\"",
        b"[1,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1]",
    ),
    max_len: 64 << 10,
};

/// `house_segmentations/<scan>.house`.
pub const HOUSE: Target = Target {
    name: "house",
    run: house,
    tokens: &[
        b"ASCII 1.1\n",
        b"\nH ",
        b"\nL ",
        b"\nR ",
        b"\nP ",
        b"\nO ",
        b"\nC ",
        b"  1 0 0  0 1 0 ",
        b" 1e-310 ",
        b" 1e300 ",
        b" - ",
        b" -1 ",
        b" 0 ",
        b" k ",
        b" a ",
        b" nan ",
        b" 1e999 ",
        b"#",
        b"\n",
        b"\t",
    ],
    max_len: 64 << 10,
};

/// `house_segmentations/panorama_to_region.txt`.
pub const PANORAMA_TO_REGION: Target = Target {
    name: "panorama_to_region",
    run: panorama_to_region,
    tokens: &[
        b" -1 ", b" 0 ", b" k ", b" - ", b" q ", b"\n", b"\r\n", b"\t",
    ],
    max_len: 64 << 10,
};

/// `vlloc eval` query files (JSON Lines).
pub const QUERIES: Target = Target {
    name: "queries",
    run: queries,
    tokens: json_tokens!(b"\"scan\"", b"\"view\"", b"\"text\"", b"\"id\"", b"\r\n"),
    max_len: 64 << 10,
};

/// WAY/LED data files, `{split}_data.json` (`vlloc eval --format way`).
pub const WAY: Target = Target {
    name: "way",
    run: way,
    tokens: json_tokens!(
        b"\"episodeId\"",
        b"\"scanName\"",
        b"\"dialogArray\"",
        b"\"finalLocation\"",
        b"\"viewPoint\"",
        b"\"floor\"",
        b"\"navPath\"",
        b"\"   \"",
        b"\"a/b\"",
        b"9223372036854775808",
    ),
    max_len: 64 << 10,
};

/// What a person says, read for negation and split to fit the context
/// (`conversation::evidence::read_turns`, which every query goes through).
pub const UTTERANCE: Target = Target {
    name: "utterance",
    run: utterance,
    tokens: &[
        b"no ",
        b"not ",
        b"n't ",
        b"there is no ",
        b"I can't see ",
        b"without ",
        b"neither ",
        b" nor ",
        b"nothing ",
        b"nobody ",
        b"not only ",
        b" but ",
        b"no doubt ",
        b"I'm not sure ",
        b", ",
        b". ",
        b"; ",
        b"\n",
        b"a window",
        b"the kitchen",
        b"any chairs",
        b"it",
        b"one",
        b" and ",
        b" or ",
        b"Nope",
        b"isnt ",
        b"\xe2\x80\x99",
        b"\xc2\xa0",
        b"\xcc\x81",
        b"\x0c",
    ],
    max_len: 16 << 10,
};

/// A model's `calibration.json` (read from the model directory by locate, eval and serve).
pub const CALIBRATION: Target = Target {
    name: "calibration",
    run: calibration,
    tokens: json_tokens!(
        b"\"format\"",
        b"\"model_fingerprint\"",
        b"\"turn_temperature\"",
        b"\"visibility\"",
        b"\"shared\"",
        b"\"categories\"",
        b"\"a\"",
        b"\"b\"",
        b"\"fitted_on\"",
        b"1e308",
        b"2.5",
    ),
    max_len: 64 << 10,
};

/// A scan's record in a bundle manifest (`vlloc index --bundle`, from another machine of a
/// Ray job), through to the scan `vlloc merge` stores.
pub const SCAN_RECORD: Target = Target {
    name: "scan_record",
    run: scan_record,
    tokens: json_tokens!(
        b"\"views\"",
        b"\"edges\"",
        b"\"regions\"",
        b"\"objects\"",
        b"\"sight\"",
        b"\"axes\"",
        b"\"half_extents\"",
        b"\"region\"",
        b"[0,1]",
        b"[[1,0,0],[0,1,0]]",
        b"0.7071067811865476",
        b"1e-310",
        b"1e300",
    ),
    max_len: 64 << 10,
};

/// The 128-byte header of a vector segment file, checked against the file's length.
pub const VECTOR_HEADER: Target = Target {
    name: "vector_header",
    run: vector_header,
    tokens: &[b"VLLOCVEC", b"\x01\0\0\0", b"\0\0\0\0", b"\xff\xff\xff\xff"],
    max_len: 4 << 10,
};

/// `hnsw/g<N>/manifest.json`, as far as [`vlloc::search::hnsw`] checks it before reading
/// the graph's dump files.
pub const HNSW_MANIFEST: Target = Target {
    name: "hnsw_manifest",
    run: hnsw_manifest,
    tokens: json_tokens!(
        b"\"format\"",
        b"\"generation\"",
        b"\"model\"",
        b"\"dim\"",
        b"\"rows\"",
        b"\"params\"",
        b"\"max_nb_connection\"",
        b"\"ef_construction\"",
        b"\"ef_search\"",
        b"\"build_seconds\"",
        b"\"files\"",
        b"\"scans\"",
        b"\"scan\"",
        b"\"segment\"",
        b"\"checksum\"",
        b"\"views\"",
        b"4294967295",
    ),
    max_len: 64 << 10,
};

/// Parsers take text; the readers refuse bytes that are not UTF-8 before parsing, so the
/// fuzzer replaces them instead and the parser still sees every input.
fn text(data: &[u8]) -> std::borrow::Cow<'_, str> {
    String::from_utf8_lossy(data)
}

/// A refusal must name the file (every reader's error does).
fn named(path: &Path, message: String) -> Outcome {
    assert!(
        message.contains(&path.display().to_string()),
        "the error does not name the file: {message}"
    );
    Err(message)
}

fn connectivity(data: &[u8]) -> Outcome {
    let path = Path::new("fuzz/scan_connectivity.json");
    let records = match parse_connectivity(&text(data), path) {
        Ok(records) => records,
        Err(e) => return named(path, e.to_string()),
    };
    let n = records.len();
    let mut ids = HashSet::new();
    for (i, r) in records.iter().enumerate() {
        assert!(ids.insert(r.image_id.as_str()), "duplicate id accepted");
        assert!(
            !r.image_id.is_empty()
                && r.image_id
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-'),
            "view id {:?} accepted",
            r.image_id
        );
        assert!(r.pose.iter().all(|x| x.is_finite()), "non-finite pose");
        assert!(r.height.is_none_or(f64::is_finite), "non-finite height");
        assert_eq!(r.unobstructed.len(), n, "unobstructed of record {i}");
        assert!(
            r.visible.is_empty() || r.visible.len() == n,
            "visible of {i}"
        );
        for (j, other) in records.iter().enumerate() {
            assert_eq!(
                r.unobstructed[j], other.unobstructed[i],
                "asymmetric {i} {j}"
            );
        }
    }
    for (i, j, length) in navigable_edges(&records) {
        assert!(i < j && j < n && records[i].included && records[j].included);
        assert!(records[i].unobstructed[j]);
        // Far apart finite poses may overflow to an infinite length, never to NaN.
        assert!(length >= 0.0, "edge {i}-{j} has length {length}");
    }
    // What `vlloc index` does next with the records: the scan and its graph distances.
    let scan = Scan::from_records("fuzz", &records, None);
    assert_eq!(
        scan.views.len(),
        records.iter().filter(|r| r.included).count()
    );
    let distances = DistMatrix::shortest_paths(scan.views.len(), &scan.edges);
    for a in 0..scan.views.len() {
        assert_eq!(distances.get(a, a), Some(0.0));
    }
    Ok(())
}

/// What every [`House`] promises: unique regions, and references that resolve.
fn check_house(house: &House, levels_known: bool) {
    let mut regions = HashSet::new();
    for r in &house.regions {
        assert!(regions.insert(r.index), "region {} twice", r.index);
        assert!(
            r.code == '-' || region_name(r.code).is_some(),
            "code {:?}",
            r.code
        );
        assert!(r.position.iter().chain(&r.bbox).all(|x| x.is_finite()));
        if levels_known && let Some(level) = r.level {
            assert!(
                house.levels.iter().any(|l| l.index == level),
                "level {level}"
            );
        }
    }
    for p in &house.panoramas {
        assert!(p.position.iter().all(|x| x.is_finite()));
        if let Some(region) = p.region {
            assert!(region >= 0 && regions.contains(&region), "region {region}");
        }
    }
    for o in &house.objects {
        assert!(o.position.iter().all(|x| x.is_finite()), "{o:?}");
        assert!(o.axes.is_none() || o.half_extents.is_some(), "{o:?}");
        // What the parser gives, verify and the bundle reader accept.
        let stored = ScanObject {
            region: None,
            name: None,
            mpcat40: None,
            position: o.position,
            half_extents: o.half_extents,
            axes: o.axes,
        };
        for check in ScanObject::BOX_CHECKS {
            assert_eq!(check(&stored), None, "{o:?}");
        }
    }
}

fn house(data: &[u8]) -> Outcome {
    let path = Path::new("fuzz/scan.house");
    match parse_house(&text(data), path) {
        Ok(house) => {
            check_house(&house, true);
            Ok(())
        }
        Err(e) => named(path, e.to_string()),
    }
}

fn panorama_to_region(data: &[u8]) -> Outcome {
    let path = Path::new("fuzz/panorama_to_region.txt");
    match parse_panorama_to_region(&text(data), path) {
        Ok(house) => {
            check_house(&house, false);
            assert!(house.levels.is_empty());
            Ok(())
        }
        Err(e) => named(path, e.to_string()),
    }
}

fn queries(data: &[u8]) -> Outcome {
    let path = Path::new("fuzz/queries.jsonl");
    match parse_queries(&text(data), path) {
        Ok(queries) => {
            let mut ids = HashSet::new();
            for q in &queries {
                assert!(ids.insert(q.id.as_str()), "duplicate query id {:?}", q.id);
            }
            Ok(())
        }
        Err(e) => named(path, e.to_string()),
    }
}

fn utterance(data: &[u8]) -> Outcome {
    use vlloc::conversation::evidence::{NegationMode, Polarity, read_turns};
    let text = text(data).into_owned();
    // Up to three turns, split where the input has a form feed.
    let turns: Vec<String> = text.split('\u{c}').take(3).map(str::to_string).collect();
    let words = |t: &str| t.split_whitespace().count() + 2;
    // Read as said unprompted, and as replies to "Do you see a mirror?".
    let replies = vec![Some("mirror".to_string()); turns.len()];
    for (mode, asked) in [
        NegationMode::Read,
        NegationMode::Drop,
        NegationMode::Literal,
    ]
    .into_iter()
    .flat_map(|m| [(m, &[][..]), (m, &replies[..])])
    {
        let read = read_turns(&turns, asked, mode, 12, words);
        if !asked.is_empty() {
            assert!(
                read.unasked_answers.is_empty(),
                "every turn was asked: {read:?}"
            );
        }
        for e in &read.evidence {
            assert!(
                e.turn < turns.len(),
                "a piece of a turn that does not exist"
            );
            assert!(!e.part.text.trim().is_empty(), "an empty piece: {read:?}");
            if e.polarity == Polarity::For && !e.part.clause_exceeds_context {
                assert!(words(&e.part.text) <= 12, "a piece over the context: {e:?}");
            }
            if mode != NegationMode::Read {
                assert_ne!(
                    e.polarity,
                    Polarity::Against,
                    "{mode:?} kept evidence against"
                );
            }
            if mode == NegationMode::Literal || asked.is_empty() {
                assert_ne!(e.polarity, Polarity::Present, "a yes nobody was asked for");
            }
        }
        if mode == NegationMode::Literal {
            assert!(read.unasked_answers.is_empty());
        }
    }
    // A turn without a negation word is one piece for, unchanged, when it fits.
    let plain = "a bed and a lamp by the window".to_string();
    let read = read_turns(
        std::slice::from_ref(&plain),
        &[],
        NegationMode::Read,
        77,
        words,
    );
    assert_eq!(read.evidence.len(), 1);
    assert_eq!(read.evidence[0].part.text, plain);
    Ok(())
}

fn calibration(data: &[u8]) -> Outcome {
    use vlloc::conversation::calibration::{Calibration, Placement};
    let Ok(c) = serde_json::from_slice::<Calibration>(data) else {
        return Ok(());
    };
    if c.check().is_ok() {
        // Every curve of an accepted calibration gives a probability and a finite ln(1 − q)
        // at every cosine.
        for visibility in std::iter::once(&c.visibility).chain(&c.annotated) {
            for s in [-1.0, 0.0, 0.3, 1.0] {
                for phrase in ["a window", "windows", "", "the kitchen"] {
                    let curve = visibility.curve(phrase);
                    let near_and_far = [0.0, 3.0, 1e9].map(Placement::inside);
                    for at in [Placement::OUTSIDE].into_iter().chain(near_and_far) {
                        let q = curve.probability(s, at);
                        assert!((0.0..=1.0).contains(&q), "q {q} for {phrase:?}");
                        for ln in [curve.log_absent(s, at), curve.log_present(s, at)] {
                            // Finite: an accepted curve never makes a view impossible.
                            assert!(ln.is_finite() && ln <= 0.0, "ln {ln} for {phrase:?}");
                        }
                    }
                }
            }
        }
    }
    Ok(())
}

fn scan_record(data: &[u8]) -> Outcome {
    use vlloc::store::bundle::ScanRecord;
    use vlloc::store::catalog::content_hash;
    let Ok(record) = serde_json::from_slice::<ScanRecord>(data) else {
        return Ok(());
    };
    let scan = record.to_scan()?;
    // What merge stores is what the bundle said: the record of the scan reads back as the
    // same scan, under the same content hash.
    let again = ScanRecord::of(&scan).to_scan().expect("its own record");
    assert_eq!(again, scan);
    assert_eq!(content_hash(&again), content_hash(&scan));
    for o in &scan.objects {
        for check in ScanObject::BOX_CHECKS {
            assert_eq!(check(o), None, "{o:?}");
        }
        assert!(o.region.is_none_or(|r| r < scan.regions.len()), "{o:?}");
    }
    let n = scan.views.len();
    assert!(scan.sight.iter().all(|&(a, b)| a < b && b < n));
    assert!(scan.edges.iter().all(|e| e.a < n && e.b < n));
    DistMatrix::shortest_paths(n, &scan.edges);
    Ok(())
}

fn way(data: &[u8]) -> Outcome {
    let path = Path::new("fuzz/valUnseen_data.json");
    match parse_way(&text(data), path) {
        Ok(queries) => {
            // Unique ids, plain scan and view names (they become file names), and only
            // non-blank turns, at least one.
            let mut ids = HashSet::new();
            for q in &queries {
                assert!(ids.insert(q.id.as_str()), "duplicate episode id {:?}", q.id);
                assert!(!q.id.trim().is_empty(), "empty episode id");
                assert!(!q.turns.is_empty(), "episode {:?} has no turns", q.id);
                assert!(
                    q.turns.iter().all(|t| !t.trim().is_empty()),
                    "episode {:?} kept a blank turn",
                    q.id
                );
                for name in [&q.scan, &q.view] {
                    let plain = |c: char| c.is_ascii_alphanumeric() || c == '_' || c == '-';
                    assert!(
                        !name.is_empty() && name.chars().all(plain),
                        "episode {:?}: {name:?} is not a plain name",
                        q.id
                    );
                }
            }
            Ok(())
        }
        Err(e) => named(path, e.to_string()),
    }
}

fn vector_header(data: &[u8]) -> Outcome {
    let path = Path::new("fuzz/vectors/s.g1.vec");
    let header = match Header::parse(data, path) {
        Ok(header) => header,
        Err(e) => return named(path, e.to_string()),
    };
    // An accepted header is what the documented layout says, and the file is exactly the
    // header and the rows it promises.
    let u32_at = |o: usize| u32::from_le_bytes(data[o..o + 4].try_into().unwrap());
    let u64_at = |o: usize| u64::from_le_bytes(data[o..o + 8].try_into().unwrap());
    assert_eq!(data[0..8], MAGIC);
    assert_eq!(u32_at(8), FORMAT_VERSION);
    assert_eq!(u32_at(12), u32::from(header.dtype.size() == 2));
    assert_eq!(u32_at(16) as usize, header.dim);
    assert_eq!(u64_at(24), header.rows as u64);
    assert_eq!(data[32..64], header.fingerprint);
    assert_eq!(u32_at(64), header.checksum);
    let body = header.rows as u128 * header.dim as u128 * header.dtype.size() as u128;
    assert_eq!(data.len() as u128, HEADER_LEN as u128 + body);
    Ok(())
}

fn hnsw_manifest(data: &[u8]) -> Outcome {
    let path = Path::new("fuzz/hnsw/g1/manifest.json");
    match check_manifest(&text(data), path) {
        Ok(()) => Ok(()),
        Err(e) => named(path, e.to_string()),
    }
}
