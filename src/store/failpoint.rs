//! Crash-test hooks. With `VLLOC_FAILPOINT=NAME` (or `NAME:N`, the N-th time it is reached)
//! the process announces `vlloc: failpoint NAME reached` on stderr and then waits forever,
//! so a test can SIGKILL it at exactly that point. Without the variable a hook costs one
//! cached lookup.
use std::collections::HashMap;
use std::sync::{Mutex, OnceLock};

fn target() -> Option<&'static (String, usize)> {
    static TARGET: OnceLock<Option<(String, usize)>> = OnceLock::new();
    TARGET
        .get_or_init(|| {
            let v = std::env::var("VLLOC_FAILPOINT").ok()?;
            let (name, n) = match v.rsplit_once(':') {
                Some((name, n)) => (name.to_string(), n.parse().ok()?),
                None => (v, 1),
            };
            Some((name, n))
        })
        .as_ref()
}

/// Marks a point where a crash test may stop the process.
pub fn hit(name: &str) {
    let Some((wanted, nth)) = target() else {
        return;
    };
    if wanted != name {
        return;
    }
    static COUNTS: Mutex<Option<HashMap<String, usize>>> = Mutex::new(None);
    let count = {
        let mut counts = COUNTS.lock().unwrap_or_else(|p| p.into_inner());
        let c = counts
            .get_or_insert_with(HashMap::new)
            .entry(name.to_string())
            .or_insert(0);
        *c += 1;
        *c
    };
    if count == *nth {
        eprintln!("vlloc: failpoint {name} reached");
        loop {
            std::thread::sleep(std::time::Duration::from_secs(3600));
        }
    }
}
