//! A monotone radix heap: the planner's priority queue.
//!
//! Dijkstra and A* with a consistent heuristic only ever push keys no smaller than the last key
//! popped, which lets a radix heap replace a binary heap: a key goes into the bucket of the
//! highest bit in which it differs from the last popped key, and a pop only sorts the smallest
//! non-empty bucket into lower ones. Non-negative `f64` keys order like their bit patterns, so
//! they are kept exactly as `u64` bits.

/// A min-queue of (key, item) with monotone keys.
#[derive(Debug)]
pub struct RadixHeap {
    last: u64,
    len: usize,
    buckets: [Vec<(u64, u32)>; 65],
}

impl Default for RadixHeap {
    fn default() -> Self {
        Self {
            last: 0,
            len: 0,
            buckets: std::array::from_fn(|_| Vec::new()),
        }
    }
}

impl RadixHeap {
    fn bucket(key: u64, last: u64) -> usize {
        64 - (key ^ last).leading_zeros() as usize
    }

    /// Pushes an item; a key below the last popped one (float rounding of a few ulps in A*'s
    /// f = g + h) is raised to it, which changes the order only among equal keys.
    pub fn push(&mut self, key: f64, item: u32) {
        let key = key.to_bits().max(self.last);
        self.buckets[Self::bucket(key, self.last)].push((key, item));
        self.len += 1;
    }

    /// Pops an item of the smallest key.
    pub fn pop(&mut self) -> Option<(f64, u32)> {
        if self.len == 0 {
            return None;
        }
        if self.buckets[0].is_empty() {
            let i = self.buckets.iter().position(|b| !b.is_empty())?;
            let taken = std::mem::take(&mut self.buckets[i]);
            self.last = taken.iter().map(|(k, _)| *k).min()?;
            for (key, item) in &taken {
                self.buckets[Self::bucket(*key, self.last)].push((*key, *item));
            }
            // Give the emptied bucket its allocation back for later pushes.
            let mut reuse = taken;
            reuse.clear();
            self.buckets[i] = reuse;
        }
        let (key, item) = self.buckets[0].pop()?;
        self.len -= 1;
        Some((f64::from_bits(key), item))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn pops_in_key_order_under_monotone_pushes() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut heap = RadixHeap::default();
        let mut reference = Vec::new();
        let mut last = 0.0;
        for step in 0..5000u32 {
            if rng.random_bool(0.6) || reference.is_empty() {
                let key = last + rng.random_range(0.0..10.0);
                heap.push(key, step);
                reference.push(key);
            } else {
                reference.sort_by(|a, b| b.total_cmp(a));
                let expected = reference.pop().unwrap();
                let (key, _) = heap.pop().unwrap();
                assert_eq!(key, expected);
                last = key;
            }
        }
        reference.sort_by(|a, b| b.total_cmp(a));
        while let Some(expected) = reference.pop() {
            assert_eq!(heap.pop().unwrap().0, expected);
        }
        assert!(heap.pop().is_none());
    }
}
