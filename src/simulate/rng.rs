//! Seeded randomness for the simulator: one ChaCha stream per purpose, and a stateless hash for
//! per-pixel noise, so that output depends only on the seed and never on thread scheduling.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// SplitMix64 finaliser: a cheap bijective mixer of 64-bit values.
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// FNV-1a of a purpose name, so that streams are keyed by readable names.
fn fnv1a(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// The seed of stream `(purpose, index)` under the run's seed.
pub fn sub_seed(seed: u64, purpose: &str, index: u64) -> u64 {
    mix64(mix64(seed ^ fnv1a(purpose)).wrapping_add(index))
}

/// A ChaCha stream for one purpose (e.g. `"world"`, `"drive"`, `"frame"` with the frame index).
pub fn stream(seed: u64, purpose: &str, index: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(sub_seed(seed, purpose, index))
}

/// A 32-bit integer hash of lattice coordinates and a salt, for value noise and pixel noise.
#[inline]
pub fn hash2(x: i32, y: i32, salt: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x8DA6_B343)
        ^ (y as u32).wrapping_mul(0xD816_3841)
        ^ salt.wrapping_mul(0xCB1A_B31F);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2C1B_3C6D);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297A_2D39);
    h ^ (h >> 15)
}

/// `hash2` mapped to [0, 1).
#[inline]
pub fn hash2_unit(x: i32, y: i32, salt: u32) -> f32 {
    (hash2(x, y, salt) >> 8) as f32 * (1.0 / 16_777_216.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn streams_differ_by_purpose_and_index_and_repeat_by_seed() {
        let a: u64 = stream(1, "drive", 0).random();
        assert_eq!(a, stream(1, "drive", 0).random::<u64>());
        assert_ne!(a, stream(1, "drive", 1).random::<u64>());
        assert_ne!(a, stream(1, "sound", 0).random::<u64>());
        assert_ne!(a, stream(2, "drive", 0).random::<u64>());
    }

    #[test]
    fn pixel_hash_is_roughly_uniform() {
        let n = 20_000;
        let mean: f32 = (0..n).map(|i| hash2_unit(i, 7, 3)).sum::<f32>() / n as f32;
        assert!((mean - 0.5).abs() < 0.01, "{mean}");
    }
}
