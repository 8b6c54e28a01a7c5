//! Seed derivation: independent, reproducible seeds for every (stream, index) pair.

/// SplitMix64's finaliser: a bijective mix whose outputs look independent for nearby inputs.
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seed of item `index` of `stream` under a base `seed`, e.g. episode `index` of
/// environment `stream` in a `VecEnv`. Same inputs, same seed, on every platform.
pub fn derive_seed(seed: u64, stream: u64, index: u64) -> u64 {
    mix64(mix64(mix64(seed) ^ stream) ^ index)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distinct_for_nearby_inputs() {
        let mut seen = std::collections::HashSet::new();
        for stream in 0..16 {
            for index in 0..64 {
                assert!(seen.insert(derive_seed(7, stream, index)));
            }
        }
        assert_ne!(derive_seed(0, 0, 0), derive_seed(1, 0, 0));
        assert_eq!(derive_seed(3, 4, 5), derive_seed(3, 4, 5));
    }
}
