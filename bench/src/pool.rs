//! The batches every client sends: a small pool of deterministic, policy-like action chunks
//! (smooth trajectories plus per-sample noise), written once to a raw f32 file that the Rust
//! and the Python clients both read, so every path measures the very same data.

use std::path::Path;

use anyhow::{Context, Result, ensure};
use rand::{RngExt, SeedableRng};

use crate::configs::BenchConfig;

/// Batches in a pool; query q of episode e sends batch `(q + e) % POOL_LEN`.
pub const POOL_LEN: usize = 8;

/// `POOL_LEN` batches `[B, h, |A|]` of `config`, concatenated.
pub fn generate(config: &BenchConfig, seed: u64) -> Vec<f32> {
    let (b, h, a) = (config.batch, config.horizon, config.action_dim);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(POOL_LEN * b * h * a);
    for q in 0..POOL_LEN {
        for _sample in 0..b {
            for t in 0..h {
                for c in 0..a {
                    // Consecutive queries overlap in time by k steps, like a receding horizon.
                    let time = (q * config.exec + t) as f32 * 0.1;
                    let base = (time + 0.7 * c as f32).sin();
                    out.push(base + 0.05 * (rng.random::<f32>() - 0.5));
                }
            }
        }
    }
    out
}

/// Writes a pool as little-endian f32.
pub fn write(path: &Path, pool: &[f32]) -> Result<()> {
    let bytes: Vec<u8> = pool.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// Reads a pool written by [`write`] and checks it holds `POOL_LEN` batches of `config`.
pub fn read(path: &Path, config: &BenchConfig) -> Result<Vec<f32>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let want = POOL_LEN * config.payload_len() * 4;
    ensure!(bytes.len() == want, "{} has {} bytes, expected {want}", path.display(), bytes.len());
    Ok(bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pool_round_trips_and_is_deterministic() {
        let config = BenchConfig::by_name("close_box").unwrap();
        let pool = generate(&config, 3);
        assert_eq!(pool.len(), POOL_LEN * config.payload_len());
        assert_eq!(pool, generate(&config, 3));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pool.f32");
        write(&path, &pool).unwrap();
        assert_eq!(read(&path, &config).unwrap(), pool);
        let other = BenchConfig::by_name("pusht").unwrap();
        assert!(read(&path, &other).is_err());
    }
}
