//! A bound on the computations that run at once: the requests beyond it wait here for a slot,
//! not on the CPU (serve's `--workers`, the warm process's fixed count); and [`Held`], one of
//! a count of connections or requests, given back however its holder ends.
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Condvar, Mutex};

/// One of an atomic count (open connections, requests in flight), given back when dropped:
/// a thread that panics in the engine still gives it back, so the count never creeps up to
/// its bound or keeps an idle process from exiting.
pub struct Held<'a>(&'a AtomicUsize);

impl<'a> Held<'a> {
    /// Takes one of `count`.
    pub fn take(count: &'a AtomicUsize) -> Held<'a> {
        count.fetch_add(1, Ordering::SeqCst);
        Held(count)
    }

    /// Holds one of `count` that the caller already took (checking the bound as it did).
    pub fn taken(count: &'a AtomicUsize) -> Held<'a> {
        Held(count)
    }
}

impl Drop for Held<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// At most `limit` computations at once.
pub struct Slots {
    running: Mutex<usize>,
    freed: Condvar,
    limit: usize,
}

impl Slots {
    /// Room for `limit` computations at once (at least one).
    pub fn new(limit: usize) -> Slots {
        Slots {
            running: Mutex::new(0),
            freed: Condvar::new(),
            limit: limit.max(1),
        }
    }

    /// Runs `work` once fewer than the limit of computations are running.
    pub fn run<T>(&self, work: impl FnOnce() -> T) -> T {
        let mut running = self.running.lock().unwrap_or_else(|p| p.into_inner());
        while *running >= self.limit {
            running = self.freed.wait(running).unwrap_or_else(|p| p.into_inner());
        }
        *running += 1;
        drop(running);
        /// Gives the slot back even if `work` panics.
        struct Slot<'a>(&'a Slots);
        impl Drop for Slot<'_> {
            fn drop(&mut self) {
                *self.0.running.lock().unwrap_or_else(|p| p.into_inner()) -= 1;
                self.0.freed.notify_one();
            }
        }
        let _slot = Slot(self);
        work()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_held_count_is_given_back_when_its_holder_panics() {
        let count = AtomicUsize::new(0);
        let held = Held::take(&count);
        assert_eq!(count.load(Ordering::SeqCst), 1);
        drop(held);
        let panicked = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            let _held = Held::take(&count);
            panic!("the engine failed");
        }));
        assert!(panicked.is_err());
        assert_eq!(count.load(Ordering::SeqCst), 0);
        count.fetch_add(1, Ordering::SeqCst);
        drop(Held::taken(&count));
        assert_eq!(count.load(Ordering::SeqCst), 0);
    }

    #[test]
    fn no_more_than_the_limit_run_at_once_and_a_panic_gives_its_slot_back() {
        let slots = Slots::new(2);
        let (now, most) = (AtomicUsize::new(0), AtomicUsize::new(0));
        std::thread::scope(|s| {
            for _ in 0..6 {
                s.spawn(|| {
                    slots.run(|| {
                        let n = now.fetch_add(1, Ordering::SeqCst) + 1;
                        most.fetch_max(n, Ordering::SeqCst);
                        std::thread::sleep(std::time::Duration::from_millis(20));
                        now.fetch_sub(1, Ordering::SeqCst);
                    })
                });
            }
        });
        assert_eq!(most.load(Ordering::SeqCst), 2);
        let panicked = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            slots.run(|| panic!("work failed"))
        }));
        assert!(panicked.is_err());
        assert_eq!(slots.run(|| 7), 7, "the slot came back");
        assert_eq!(*slots.running.lock().unwrap(), 0);
    }
}
