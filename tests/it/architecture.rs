//! The layering that docs/architecture.md describes, checked on the source: the library's
//! modules import one another without a circle, none of them imports the binary's modules
//! (they cannot: `cli`, `serve` and `bench` belong to the binary crate), and the engine uses
//! no argument parsing, error-chain crate, HTTP server or printing. `cargo test --test it
//! architecture -- --nocapture` prints the module graph.
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use crate::util::paths_under;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn rust_files(dir: &Path) -> Vec<PathBuf> {
    paths_under(dir)
        .into_iter()
        .filter(|p| p.is_file() && p.extension().is_some_and(|e| e == "rs"))
        .collect()
}

/// The source without comments (line comments and doc comments; the engine has no block
/// comments), so that a doc link to another module is not an import.
fn code_of(path: &Path) -> String {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| match l.find("//") {
            Some(i) if !l[..i].contains('"') => &l[..i],
            _ => l,
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// The library's top-level modules, as lib.rs declares them (`pub mod x;`, and the dataset
/// crate re-exported as `dataset`).
fn library_modules() -> Vec<String> {
    code_of(&root().join("src/lib.rs"))
        .lines()
        .filter_map(|l| {
            let l = l.trim();
            l.strip_prefix("pub mod ")
                .or_else(|| l.strip_prefix("pub use vlloc_dataset as "))
        })
        .map(|m| m.trim_end_matches(';').to_string())
        .collect()
}

/// The top-level module a file of src/ belongs to (`src/store/vectors.rs` -> `store`).
fn module_of(path: &Path) -> Option<String> {
    let rel = path.strip_prefix(root().join("src")).ok()?;
    let first = rel.components().next()?.as_os_str().to_string_lossy();
    Some(first.trim_end_matches(".rs").to_string())
}

/// Which top-level library modules each library module refers to (`crate::x` in code).
fn import_graph() -> BTreeMap<String, BTreeSet<String>> {
    let modules = library_modules();
    let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for m in &modules {
        graph.entry(m.clone()).or_default();
    }
    for file in rust_files(&root().join("src")) {
        let Some(from) = module_of(&file).filter(|m| modules.contains(m)) else {
            continue;
        };
        let code = code_of(&file);
        for (i, _) in code.match_indices("crate::") {
            let to: String = code[i + 7..]
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect();
            // `crate::dataset` is the re-exported dataset crate, a leaf.
            if to != from && modules.contains(&to) {
                graph.entry(from.clone()).or_default().insert(to);
            }
        }
    }
    graph
}

/// A circle in the graph, if there is one.
fn find_cycle(graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        node: &str,
        graph: &BTreeMap<String, BTreeSet<String>>,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(start) = path.iter().position(|p| p == node) {
            let mut cycle = path[start..].to_vec();
            cycle.push(node.to_string());
            return Some(cycle);
        }
        if done.contains(node) {
            return None;
        }
        path.push(node.to_string());
        for next in graph.get(node).into_iter().flatten() {
            if let Some(c) = visit(next, graph, path, done) {
                return Some(c);
            }
        }
        path.pop();
        done.insert(node.to_string());
        None
    }
    let mut done = BTreeSet::new();
    graph
        .keys()
        .find_map(|n| visit(n, graph, &mut Vec::new(), &mut done))
}

#[test]
fn library_modules_import_each_other_without_a_circle() {
    let graph = import_graph();
    eprintln!("library module graph (module -> modules it imports):");
    for (from, to) in &graph {
        let to: Vec<&str> = to.iter().map(String::as_str).collect();
        eprintln!("  {from:<11} -> {}", to.join(", "));
    }
    assert!(
        graph.len() >= 10,
        "lib.rs declares the engine modules: {graph:?}"
    );
    assert_eq!(find_cycle(&graph), None, "an import circle");
    // A circle is found when there is one.
    let mut with_cycle = graph.clone();
    with_cycle
        .entry("graph".into())
        .or_default()
        .insert("locate".into());
    assert!(find_cycle(&with_cycle).is_some());
}

#[test]
fn the_library_never_names_the_binary_or_its_crates() {
    let lib = code_of(&root().join("src/lib.rs"));
    for front in ["cli", "serve", "bench"] {
        assert!(
            !lib.contains(&format!("mod {front}")),
            "lib.rs declares {front}: it belongs to the binary (src/main.rs)"
        );
    }
    let main = code_of(&root().join("src/main.rs"));
    for front in ["cli", "serve", "bench"] {
        assert!(
            main.contains(&format!("mod {front};")),
            "main.rs declares {front}"
        );
    }
    // What only the binary may use: argument parsing, error chains, progress bars, the HTTP
    // server, and printing (warnings travel in return values; the CLI prints them).
    let forbidden = [
        "clap",
        "anyhow",
        "indicatif",
        "httparse",
        "socket2",
        "println!",
        "eprintln!",
        "print!(",
        "eprint!(",
        "std::process::exit",
    ];
    let binary_only: BTreeSet<String> = ["cli", "serve", "bench", "main"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let mut found = Vec::new();
    for file in rust_files(&root().join("src")) {
        let module = module_of(&file).unwrap_or_default();
        // Unit-test files (`#[cfg(test)] mod tests;`) may print diagnostics.
        if binary_only.contains(&module) || file.ends_with("tests.rs") {
            continue;
        }
        let code = code_of(&file);
        // Unit tests may print diagnostics; only the library's own code is held to this.
        let code = code.split("#[cfg(test)]").next().unwrap_or("");
        // The crash-test hook announces itself on stderr; it is compiled only with the
        // `failpoints` feature that the crash tests turn on.
        let allowed: &[&str] = if file.ends_with("store/failpoint.rs") {
            &["eprintln!"]
        } else {
            &[]
        };
        for word in forbidden {
            let used = code.match_indices(word).any(|(i, _)| {
                let before = code[..i].chars().next_back();
                !before.is_some_and(|c| c.is_alphanumeric() || c == '_')
            });
            if used && !allowed.contains(&word) {
                found.push(format!("{}: {word}", file.display()));
            }
        }
    }
    assert!(
        found.is_empty(),
        "the library uses binary-only things:\n{}",
        found.join("\n")
    );
}

#[test]
fn member_crates_stand_below_the_engine() {
    // The dataset readers and the synthetic world never depend on the engine; the engine
    // depends on the readers; only the root package's binary uses the synthetic world.
    for (crate_dir, may_not) in [
        (
            "crates/dataset",
            &["vlloc ", "vlloc=", "vlloc.", "vlloc-synth"][..],
        ),
        ("crates/synth", &["vlloc ", "vlloc=", "vlloc."][..]),
    ] {
        let manifest = std::fs::read_to_string(root().join(crate_dir).join("Cargo.toml")).unwrap();
        let deps = manifest
            .split("[dependencies]")
            .nth(1)
            .unwrap_or("")
            .split("\n[")
            .next()
            .unwrap_or("");
        for dep in may_not {
            assert!(
                !deps.lines().any(|l| l.trim_start().starts_with(dep)),
                "{crate_dir} depends on {dep}"
            );
        }
    }
    let engine_uses_synth = rust_files(&root().join("src"))
        .into_iter()
        .filter(|f| {
            let m = module_of(f).unwrap_or_default();
            !["cli", "serve", "bench", "main"].contains(&m.as_str())
        })
        .any(|f| code_of(&f).contains("vlloc_synth"));
    assert!(
        !engine_uses_synth,
        "an engine module uses the synthetic world"
    );
}
