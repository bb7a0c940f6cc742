//! One small in-memory cache for the service's read paths (decoded maps, loaded models,
//! recordings' ground colors): `lru`'s cache behind a mutex, keyed by id. Values are cheap to
//! clone handles (`Arc`s or small copies); a miss is computed outside the lock, so two misses
//! of one key may both compute it, which is cheaper than making every other key wait.

use std::num::NonZeroUsize;
use std::sync::{Mutex, MutexGuard};

pub struct SharedLru<V> {
    entries: Mutex<lru::LruCache<String, V>>,
}

impl<V> std::fmt::Debug for SharedLru<V> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SharedLru")
            .field("len", &self.entries.lock().map_or(0, |e| e.len()))
            .finish()
    }
}

impl<V: Clone> SharedLru<V> {
    /// A cache of at most `capacity` entries (at least one).
    pub fn new(capacity: usize) -> Self {
        let capacity = NonZeroUsize::new(capacity).unwrap_or(NonZeroUsize::MIN);
        Self {
            entries: Mutex::new(lru::LruCache::new(capacity)),
        }
    }

    fn lock(&self) -> MutexGuard<'_, lru::LruCache<String, V>> {
        // A panic while holding the lock leaves a cache that is still consistent.
        self.entries.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The cached value, now the most recently used.
    pub fn get(&self, key: &str) -> Option<V> {
        self.lock().get(key).cloned()
    }

    /// Caches `value` under `key`, evicting the least recently used entry when full.
    pub fn put(&self, key: &str, value: V) {
        self.lock().put(key.to_string(), value);
    }

    /// The cached value, or `load`'s (cached when it succeeds).
    pub fn get_or_try_load<E>(
        &self,
        key: &str,
        load: impl FnOnce() -> Result<V, E>,
    ) -> Result<V, E> {
        if let Some(value) = self.get(key) {
            return Ok(value);
        }
        let value = load()?;
        self.put(key, value.clone());
        Ok(value)
    }

    /// Cached keys, most recently used first.
    pub fn keys(&self) -> Vec<String> {
        self.lock().iter().map(|(k, _)| k.clone()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn evicts_the_least_recently_used_entry() {
        let cache = SharedLru::new(2);
        cache.put("a", 1);
        cache.put("b", 2);
        assert_eq!(cache.get("a"), Some(1));
        cache.put("c", 3);
        assert_eq!(cache.get("b"), None);
        assert_eq!(cache.keys(), vec!["c".to_string(), "a".to_string()]);
        let loaded: Result<i32, ()> = cache.get_or_try_load("d", || Ok(4));
        assert_eq!(loaded, Ok(4));
        assert_eq!(cache.get("d"), Some(4));
        let failed: Result<i32, &str> = cache.get_or_try_load("e", || Err("no"));
        assert_eq!(failed, Err("no"));
        assert_eq!(cache.get("e"), None);
        assert_eq!(SharedLru::<i32>::new(0).keys().len(), 0);
    }
}
