//! Text embeddings kept by a long-lived process (`vlloc serve`, the warm process of `locate
//! --warm`), so that a description asked again, or a session's turns re-read, costs no encode.
//!
//! Keyed by the model's fingerprint and the token ids of the text: two texts that tokenize the
//! same (case, spacing, what ftfy cleans up) give the same vector, and a process that changes
//! model never answers from the old one's vectors. Least recently used entries go first once
//! the bound is reached. A cached vector is the one a fresh encode gives, bit for bit, because
//! the encoders' rows do not depend on what they were batched with (fp32: padding is masked;
//! int8: each text is encoded alone, see [`super::clip::TextEncoder`]).
use std::sync::Mutex;

use hashlink::LruCache;

/// The most entries a cache may be asked to keep (`vlloc serve --text-cache`): 1 M vectors of
/// 512 floats are 2 GiB.
pub const MAX_TEXT_CACHE_ENTRIES: usize = 1 << 20;

/// The entries kept by default: 4,096 vectors of 512 floats are 8 MiB.
pub const DEFAULT_TEXT_CACHE_ENTRIES: usize = 4096;

/// How a cache has done since it was made.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct TextCacheStats {
    /// Entries kept now.
    pub entries: usize,
    /// The most it keeps.
    pub capacity: usize,
    /// Lookups answered from the cache.
    pub hits: u64,
    /// Lookups that had to encode.
    pub misses: u64,
}

/// A bounded LRU map from (model fingerprint, token ids) to an L2-normalised text embedding.
#[derive(Debug)]
pub struct TextCache {
    inner: Mutex<Inner>,
}

#[derive(Debug)]
struct Inner {
    map: LruCache<(String, Vec<i64>), Vec<f32>>,
    capacity: usize,
    hits: u64,
    misses: u64,
}

impl TextCache {
    /// A cache of at most `capacity` vectors (capped at [`MAX_TEXT_CACHE_ENTRIES`]; 0 keeps
    /// nothing).
    pub fn new(capacity: usize) -> TextCache {
        let capacity = capacity.min(MAX_TEXT_CACHE_ENTRIES);
        TextCache {
            inner: Mutex::new(Inner {
                // LruCache needs room for one entry; a capacity of 0 is honoured in `insert`.
                map: LruCache::new(capacity.max(1)),
                capacity,
                hits: 0,
                misses: 0,
            }),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The vector of `ids` under the model `fingerprint`, if kept (counted as a hit or a miss).
    pub fn get(&self, fingerprint: &str, ids: &[i64]) -> Option<Vec<f32>> {
        let mut inner = self.lock();
        // The key is owned; building it for a lookup costs one small copy, far below an encode.
        let found = inner
            .map
            .get(&(fingerprint.to_owned(), ids.to_vec()))
            .cloned();
        match found {
            Some(_) => inner.hits += 1,
            None => inner.misses += 1,
        }
        found
    }

    /// Keeps `vector` as the embedding of `ids` under `fingerprint`, evicting the least
    /// recently used entry when full.
    pub fn insert(&self, fingerprint: &str, ids: &[i64], vector: Vec<f32>) {
        let mut inner = self.lock();
        if inner.capacity == 0 {
            return;
        }
        inner
            .map
            .insert((fingerprint.to_owned(), ids.to_vec()), vector);
    }

    /// Its size and hit counts.
    pub fn stats(&self) -> TextCacheStats {
        let inner = self.lock();
        TextCacheStats {
            entries: inner.map.len(),
            capacity: inner.capacity,
            hits: inner.hits,
            misses: inner.misses,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_vectors_per_model_and_tokens() {
        let cache = TextCache::new(8);
        assert_eq!(cache.get("m1", &[1, 2]), None);
        cache.insert("m1", &[1, 2], vec![0.6, 0.8]);
        assert_eq!(cache.get("m1", &[1, 2]), Some(vec![0.6, 0.8]));
        // Another model's vectors are never answered, nor another text's.
        assert_eq!(cache.get("m2", &[1, 2]), None);
        assert_eq!(cache.get("m1", &[1, 2, 3]), None);
        let stats = cache.stats();
        assert_eq!((stats.entries, stats.hits, stats.misses), (1, 1, 3));
    }

    #[test]
    fn evicts_the_least_recently_used_at_the_bound() {
        let cache = TextCache::new(2);
        cache.insert("m", &[1], vec![1.0]);
        cache.insert("m", &[2], vec![2.0]);
        // Using [1] makes [2] the oldest, so the third entry evicts [2].
        assert!(cache.get("m", &[1]).is_some());
        cache.insert("m", &[3], vec![3.0]);
        assert_eq!(cache.stats().entries, 2);
        assert!(cache.get("m", &[2]).is_none());
        assert!(cache.get("m", &[1]).is_some());
        assert!(cache.get("m", &[3]).is_some());
    }

    #[test]
    fn a_zero_capacity_keeps_nothing_and_huge_ones_are_capped() {
        let cache = TextCache::new(0);
        cache.insert("m", &[1], vec![1.0]);
        assert_eq!(cache.get("m", &[1]), None);
        assert_eq!(cache.stats().entries, 0);
        assert_eq!(
            TextCache::new(usize::MAX).stats().capacity,
            MAX_TEXT_CACHE_ENTRIES
        );
    }
}
