//! Helpers shared by the STAC integration tests.

use sentinel_core::stac::StacDistances;

/// `n` deterministic floats in two modes (+-1, alternating every 7 values), moved by `shift`
/// and spread uniformly by `spread`.
pub fn data(n: usize, seed: u64, shift: f32, spread: f32) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|i| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let u = (s >> 40) as f32 / (1u64 << 24) as f32 - 0.5;
            let mode = if (i / 7).is_multiple_of(2) { 1.0 } else { -1.0 };
            mode + shift + spread * u
        })
        .collect()
}

/// The bits of every distance and scale, for exact comparisons.
pub fn bits(d: &StacDistances) -> [u64; 5] {
    [d.mmd, d.kl_forward, d.kl_reverse, d.gamma, d.bandwidth].map(f64::to_bits)
}
