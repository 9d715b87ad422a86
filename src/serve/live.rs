//! A [`Locator`] kept warm over an index that may be re-committed underneath: the encoder is
//! loaded once, its text vectors are kept ([`TextCache`]), and a newer committed generation is
//! picked up between requests. `vlloc serve` and the warm process of `locate --warm`
//! ([`crate::serve::warm`]) share it.
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use vlloc::locate::Locator;
use vlloc::model::text_cache::TextCache;
use vlloc::store::index_dir::IndexReader;

/// The current locator of an index, reloaded when a new generation is committed.
pub struct Live {
    index: PathBuf,
    reader: Mutex<IndexReader>,
    locator: RwLock<Locator>,
    /// When the live generation was last read, and how often it is read at most: serve
    /// polls every 250 ms; the warm process on every request (a one-shot `locate` always
    /// answers from the live generation, and the warm one must answer the same).
    last_check: Mutex<Option<Instant>>,
    every: Duration,
    /// Who logs the reloads ("vlloc serve").
    name: &'static str,
}

impl Live {
    /// Opens the index and its text model (`model`: None, the index's), keeping at most
    /// `text_cache` text vectors.
    pub fn open(
        index: &Path,
        model: Option<&Path>,
        threads: usize,
        text_cache: usize,
        every: Duration,
        name: &'static str,
    ) -> anyhow::Result<Live> {
        // A process answering many queries keeps their text vectors (at most `text_cache`):
        // a description asked again costs no encode.
        let cache = Arc::new(TextCache::new(text_cache));
        let locator = Locator::open(index, None, model, threads)?.with_text_cache(cache);
        let reader = IndexReader::open(index)?;
        Ok(Live {
            index: index.to_path_buf(),
            reader: Mutex::new(reader),
            locator: RwLock::new(locator),
            last_check: Mutex::new(Some(Instant::now())),
            every,
            name,
        })
    }

    /// The current locator, reloading the snapshot if a newer generation was committed (a
    /// generation that cannot be read is logged and the current one kept).
    pub fn current(&self) -> Locator {
        let due = {
            let mut last = self.last_check.lock().unwrap_or_else(|p| p.into_inner());
            let due = last.is_none_or(|t| t.elapsed() >= self.every);
            if due {
                *last = Some(Instant::now());
            }
            due
        };
        if due {
            let current = self
                .locator
                .read()
                .unwrap_or_else(|p| p.into_inner())
                .snapshot
                .generation;
            let reader = self.reader.lock().unwrap_or_else(|p| p.into_inner());
            if let Ok(Some(live)) = reader.live_generation()
                && live != current
            {
                match reader.snapshot(None) {
                    Ok(snapshot) => {
                        let mut guard = self.locator.write().unwrap_or_else(|p| p.into_inner());
                        let next = guard.with_snapshot(snapshot);
                        eprintln!(
                            "{}: now answering from generation {} of {}",
                            self.name,
                            next.snapshot.generation,
                            self.index.display()
                        );
                        *guard = next;
                    }
                    Err(e) => eprintln!(
                        "{}: keeping generation {current}: cannot read generation {live}: {e}",
                        self.name
                    ),
                }
            }
        }
        self.locator
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }
}
