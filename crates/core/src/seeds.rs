//! Independent RNG seeds derived from one seed: the SplitMix64 finaliser, the
//! one definition the trainer, the baselines and the studies use.
//!
//! Each derivation is fixed (the shipped models' runs and the result pages'
//! numbers depend on it); a new stream takes a new counter, never a new mixer.

/// The SplitMix64 output function: a bijection of `u64` that spreads every
/// input bit over the output.
pub fn splitmix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The golden-ratio increment of SplitMix64.
const GOLDEN_GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

/// An independent seed for item `counter` of the stream of `seed` (the
/// trainer's batches and noise, the baselines' draws, evaluation streams).
pub fn mix_seed(seed: u64, counter: u64) -> u64 {
    splitmix64(seed ^ counter.wrapping_mul(GOLDEN_GAMMA).wrapping_add(0x632B_E59B_D9B4_E019))
}

/// An independent seed for item `index` of stream `stream` of `seed`, for
/// studies that draw several kinds of items per seed (the tracking study).
pub fn sub_seed(seed: u64, stream: u64, index: u64) -> u64 {
    splitmix64(seed ^ stream.wrapping_mul(GOLDEN_GAMMA) ^ index.wrapping_mul(0xD1B5_4A32_D192_ED03))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The derivations are frozen: the shipped runs and the result pages'
    /// numbers were drawn with them.
    #[test]
    fn derivations_are_frozen() {
        assert_eq!(mix_seed(0, 0), 0x6db6_ca64_564d_aeaa);
        assert_eq!(mix_seed(1, 2), 0xfa42_7cf8_b0e7_a1c0);
        assert_eq!(mix_seed(2019, 10_000), 0x53aa_a3e9_71e3_d6f9);
        assert_eq!(sub_seed(1, 2, 3), 0x4ffd_e32f_18bc_9a36);
        assert_eq!(sub_seed(2019, 10_000, 7), 0x6ded_f387_6a77_7562);
    }

    #[test]
    fn streams_differ() {
        assert_ne!(mix_seed(1, 0), mix_seed(1, 1));
        assert_ne!(mix_seed(1, 0), mix_seed(2, 0));
        assert_ne!(sub_seed(1, 0, 1), sub_seed(1, 1, 0));
    }
}
