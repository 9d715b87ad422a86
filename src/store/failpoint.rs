//! Crash-test hooks. With `VLLOC_FAILPOINT=NAME` (or `NAME:N`, the N-th time it is reached)
//! the process announces `vlloc: failpoint NAME reached` on stderr and then waits forever,
//! so a test can SIGKILL it at exactly that point. Without the variable a hook costs one
//! cached lookup. Compiled in only with the `failpoints` feature (the crash tests enable
//! it); otherwise [`hit`] is an empty function.
#[cfg(feature = "failpoints")]
use std::collections::HashMap;
#[cfg(feature = "failpoints")]
use std::sync::{Mutex, OnceLock};

#[cfg(feature = "failpoints")]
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

/// Marks a point where a crash test may stop the process (a no-op without the feature).
#[cfg(not(feature = "failpoints"))]
#[inline(always)]
pub fn hit(_name: &str) {}

/// Marks a point where a crash test may stop the process.
#[cfg(feature = "failpoints")]
#[allow(clippy::print_stderr)] // the crash tests wait for this line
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
