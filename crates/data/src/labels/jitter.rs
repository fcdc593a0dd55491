//! The counter-based hash behind every random draw of the labels and the sampler.
//!
//! A draw depends only on `(seed, stream, epoch, counter)`, never on the order in which draws
//! happen, so labels regenerate bit-identically on any thread count and a sampler resumes
//! from two integers. `scripts/bench_labels_reference.py` implements the same function.

/// SplitMix64's finaliser: a bijective 64-bit mix.
pub fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Independent draw streams sharing one seed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u64)]
pub enum Stream {
    /// The boundary jitter `Δ` of a decision sample.
    BoundaryJitter = 0,
    /// The mixed sampler's choice of pool.
    SamplerPool = 1,
    /// The mixed sampler's choice inside a pool.
    SamplerIndex = 2,
    /// A sample's chunk under `ChunkSource::Mixed`.
    ChunkSource = 3,
    /// A sample's camera shifts (`loader::Augmentation::image_shift`).
    ImageShift = 4,
    /// A sample's state noise (`loader::Augmentation::state_noise`).
    StateNoise = 5,
}

/// 64 random bits for `(seed, stream, epoch, counter)`.
pub fn counter_hash(seed: u64, stream: Stream, epoch: u64, counter: u64) -> u64 {
    splitmix64(splitmix64(splitmix64(seed ^ ((stream as u64) << 56)) ^ epoch) ^ counter)
}

/// Maps 64 random bits to `0..n` without modulo bias worth measuring (Lemire's multiply-high).
pub fn below(bits: u64, n: u64) -> u64 {
    ((u128::from(bits) * u128::from(n)) >> 64) as u64
}

/// The boundary jitter `Δ ∈ {-k, …, k}` of a sample in an epoch.
pub fn boundary_delta(seed: u64, epoch: u64, sample_id: u64, k: i64) -> i64 {
    let k = k.max(0);
    let bits = counter_hash(seed, Stream::BoundaryJitter, epoch, sample_id);
    below(bits, (2 * k + 1) as u64) as i64 - k
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix_matches_reference_values() {
        // First outputs of the reference SplitMix64 generator seeded with 0.
        assert_eq!(splitmix64(0), 0xE220_A839_7B1D_CDAF);
        assert_eq!(splitmix64(0x9E37_79B9_7F4A_7C15), 0x6E78_9E6A_A1B9_65F4);
    }

    #[test]
    fn deltas_cover_the_range_uniformly() {
        let mut counts = [0usize; 5];
        for id in 0..50_000 {
            let d = boundary_delta(7, 0, id, 2);
            counts[(d + 2) as usize] += 1;
        }
        for c in counts {
            assert!((9_500..10_500).contains(&c), "{counts:?}");
        }
    }

    #[test]
    fn deltas_depend_on_seed_and_epoch() {
        let a: Vec<i64> = (0..64).map(|i| boundary_delta(7, 0, i, 2)).collect();
        let b: Vec<i64> = (0..64).map(|i| boundary_delta(7, 1, i, 2)).collect();
        let c: Vec<i64> = (0..64).map(|i| boundary_delta(8, 0, i, 2)).collect();
        assert_ne!(a, b);
        assert_ne!(a, c);
        assert_eq!(a, (0..64).map(|i| boundary_delta(7, 0, i, 2)).collect::<Vec<_>>());
        assert!((0..64).all(|i| boundary_delta(7, 0, i, 0) == 0));
    }
}
