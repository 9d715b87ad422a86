//! Panics of third-party code that vlloc turns into errors.
//!
//! Some libraries panic on input they reject: the `onig` regex engine inside `tokenizers`
//! panics when a `tokenizer.json` pattern exceeds its backtracking limit on a text. Such a
//! call runs through [`catch`], which returns the panic's message as an error instead of
//! unwinding through the caller. While it runs, [`is_catching`] is true on that thread, so a
//! program's panic hook can leave the message unprinted (the error says it instead): the
//! binary's hook does, and prints every other panic as usual.
use std::cell::Cell;
use std::panic::{AssertUnwindSafe, catch_unwind};

thread_local! {
    static CATCHING: Cell<bool> = const { Cell::new(false) };
}

/// Runs `f`, turning a panic in it into `Err(message)`. Only for calls into code that
/// mutates nothing the caller keeps (the reason `AssertUnwindSafe` is sound here).
pub fn catch<T>(f: impl FnOnce() -> T) -> Result<T, String> {
    let outer = CATCHING.with(|c| c.replace(true));
    let result = catch_unwind(AssertUnwindSafe(f));
    CATCHING.with(|c| c.set(outer));
    result.map_err(|payload| {
        payload
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "a panic without a message".into())
    })
}

/// Whether the current thread is inside [`catch`] (for panic hooks).
pub fn is_catching() -> bool {
    CATCHING.with(Cell::get)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_panic_becomes_its_message_and_the_flag_is_scoped() {
        assert!(!is_catching());
        assert_eq!(catch(|| 7), Ok(7));
        let caught = catch(|| {
            assert!(is_catching());
            panic!("retry-limit-in-match over {}", 1)
        });
        assert_eq!(caught, Err("retry-limit-in-match over 1".into()));
        assert!(!is_catching());
    }
}
