//! The table of `vlloc serve`'s sessions: values reached by a random id, forgotten after an
//! idle timeout, and bounded in number (when the table is full, a new session evicts the
//! one used longest ago), so that what clients can make the server keep is bounded too.
//!
//! An id is 128 random bits in hex from the thread's cryptographically secure generator
//! (`rand::rng()`, reseeded from the OS): knowing one session's id tells nothing of another.
//! Each value sits behind its own mutex, so that the work of one session (its turns) is
//! serialised while other sessions and the table go on; the table's own lock is only held
//! to look up, add or remove. Expired sessions are swept whenever the table is used.
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// A session's value, shared with the requests using it.
pub type Shared<T> = Arc<Mutex<T>>;

struct Entry<T> {
    value: Shared<T>,
    last_used: Instant,
}

/// Sessions by id.
pub struct Table<T> {
    entries: Mutex<HashMap<String, Entry<T>>>,
    idle: Duration,
    max: usize,
}

impl<T> Table<T> {
    /// A table whose sessions expire after `idle` unused and that holds at most `max`.
    pub fn new(idle: Duration, max: usize) -> Table<T> {
        Table {
            entries: Mutex::new(HashMap::new()),
            idle,
            max: max.max(1),
        }
    }

    /// How long a session may stay unused.
    pub fn idle(&self) -> Duration {
        self.idle
    }

    /// The most sessions kept.
    pub fn max(&self) -> usize {
        self.max
    }

    /// Sessions kept now (expired ones not counted).
    pub fn len(&self, now: Instant) -> usize {
        let mut entries = self.lock();
        self.sweep(&mut entries, now);
        entries.len()
    }

    /// Adds the value `make` builds from its new id (used now), evicting the session used
    /// longest ago if the table is full.
    pub fn insert(&self, now: Instant, make: impl FnOnce(&str) -> T) -> (String, Shared<T>) {
        let mut entries = self.lock();
        self.sweep(&mut entries, now);
        while entries.len() >= self.max {
            let oldest = entries
                .iter()
                .min_by_key(|(_, e)| e.last_used)
                .map(|(id, _)| id.clone());
            match oldest {
                Some(id) => entries.remove(&id),
                None => break,
            };
        }
        let id = loop {
            let id = format!("{:032x}", rand::random::<u128>());
            if !entries.contains_key(&id) {
                break id;
            }
        };
        let value = Arc::new(Mutex::new(make(&id)));
        let entry = Entry {
            value: Arc::clone(&value),
            last_used: now,
        };
        entries.insert(id.clone(), entry);
        (id, value)
    }

    /// The session `id`, marked used now; None when there is none (or it expired).
    pub fn get(&self, id: &str, now: Instant) -> Option<Shared<T>> {
        let mut entries = self.lock();
        self.sweep(&mut entries, now);
        let entry = entries.get_mut(id)?;
        entry.last_used = now;
        Some(Arc::clone(&entry.value))
    }

    /// Forgets the session `id`; whether there was one.
    pub fn remove(&self, id: &str, now: Instant) -> bool {
        let mut entries = self.lock();
        self.sweep(&mut entries, now);
        entries.remove(id).is_some()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, Entry<T>>> {
        self.entries.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Forgets every session unused for longer than the idle timeout.
    fn sweep(&self, entries: &mut HashMap<String, Entry<T>>, now: Instant) {
        entries.retain(|_, e| now.saturating_duration_since(e.last_used) <= self.idle);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_128_random_bits_in_hex() {
        let table = Table::new(Duration::from_secs(60), 10);
        let now = Instant::now();
        let (a, _) = table.insert(now, |_| ());
        let (b, _) = table.insert(now, |_| ());
        assert_eq!(a.len(), 32);
        assert!(a.bytes().all(|c| c.is_ascii_hexdigit()), "{a}");
        assert_ne!(a, b);
    }

    #[test]
    fn a_session_expires_after_the_idle_timeout_and_use_keeps_it() {
        let idle = Duration::from_secs(10);
        let table = Table::new(idle, 10);
        let t0 = Instant::now();
        let (kept, _) = table.insert(t0, |id| id.to_string());
        let (left, _) = table.insert(t0, |id| id.to_string());
        let later = t0 + Duration::from_secs(8);
        assert!(table.get(&kept, later).is_some());
        let past = t0 + Duration::from_secs(15);
        assert!(table.get(&left, past).is_none(), "idle 15 s of 10");
        assert!(table.get(&kept, past).is_some(), "used at 8 s, idle 7 s");
        assert_eq!(table.len(past), 1);
        assert!(table.remove(&kept, past));
        assert!(!table.remove(&kept, past));
    }

    #[test]
    fn a_full_table_evicts_the_session_used_longest_ago() {
        let table = Table::new(Duration::from_secs(60), 2);
        let t0 = Instant::now();
        let at = |s| t0 + Duration::from_secs(s);
        let (first, _) = table.insert(at(0), |_| 1);
        let (second, _) = table.insert(at(1), |_| 2);
        // The first is used after the second: the second is now the oldest by use.
        assert!(table.get(&first, at(2)).is_some());
        let (third, value) = table.insert(at(3), |_| 3);
        assert_eq!(*value.lock().unwrap(), 3);
        assert_eq!(table.len(at(3)), 2);
        assert!(table.get(&second, at(4)).is_none(), "evicted");
        assert!(table.get(&first, at(4)).is_some());
        assert!(table.get(&third, at(4)).is_some());
    }
}
