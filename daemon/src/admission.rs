//! Admission by cost: at BEGIN the daemon works out what an episode will cost (the memory it
//! holds while open, the compute of its worst check) and refuses it, with the figures, when that
//! is over the `[limits]` budgets. Nothing a client asks for can then make the daemon allocate
//! beyond its budget or hold its single compute thread for long.

use crate::config::LimitsConfig;

/// Samples per register tile in the STAC kernels' transposed pack (`kernels::TILE_COLS`).
const TILE_COLS: u64 = 32;
/// Lanczos steps of the `lambda_max` estimate (`spectral::MAX_STEPS`).
const LANCZOS_STEPS: u64 = 64;
/// Multiply-adds charged per pooled pair for the kernel sums (two `exp` per entry) and the median.
const PER_PAIR: u64 = 16;

/// What one episode costs, in bytes and multiply-adds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct EpisodeCost {
    /// The STAC workspace (`StacWorkspace::new` for B samples of overlap dimension D).
    pub workspace_bytes: u64,
    /// The copy of the previous query's batch a client beyond its held requests needs.
    pub previous_copy_bytes: u64,
    /// The recording's in-memory buffers (0 when not recorded).
    pub recording_bytes: u64,
    /// Worst-case multiply-adds of one check.
    pub check_madds: u64,
}

impl EpisodeCost {
    /// Everything the episode holds in memory while it is open.
    pub fn memory_bytes(&self) -> u64 {
        self.workspace_bytes.saturating_add(self.previous_copy_bytes).saturating_add(self.recording_bytes)
    }
}

/// Bytes of a STAC workspace for batches of up to `batch` samples whose overlaps have `dim`
/// values each: the buffers `StacWorkspace::new` allocates (packs, squared distances,
/// covariance when `D <= 2B`, the median's window, the Lanczos basis, per-sample vectors).
pub fn workspace_bytes(batch: u64, dim: u64) -> u64 {
    let n = batch.saturating_mul(2);
    let (d, nn) = (dim, n.saturating_mul(n));
    let lanczos_dim = n.min(d.saturating_mul(2));
    let parts = [
        n.saturating_mul(d).saturating_mul(4), // z
        n.div_ceil(TILE_COLS).saturating_mul(TILE_COLS).saturating_mul(d).saturating_mul(4), // zt
        nn.saturating_mul(4),                  // sq_dist
        if d <= n { d.saturating_mul(d).saturating_mul(8) } else { 0 }, // cov
        if d <= n { d.div_ceil(16).saturating_mul(16).saturating_mul(n).saturating_mul(4) } else { 0 }, // zc
        n.div_ceil(16).saturating_mul(n).saturating_mul(4), // per row-block column sums
        (nn.saturating_sub(n) / 2 + 8).saturating_mul(4), // median window (u32 per pair, 8 spare)
        (lanczos_dim.min(LANCZOS_STEPS) + 2).saturating_mul(lanczos_dim).saturating_mul(8), // Lanczos
        d.saturating_mul(8),                   // mean
        n.saturating_mul(4 + 8 + 16),          // norms, own, row sums
        batch.saturating_mul(4 * 2 + 8 * 2),   // minima, cross terms
    ];
    parts.iter().fold(0u64, |a, &b| a.saturating_add(b))
}

/// Worst-case multiply-adds of one check of `batch` samples with overlaps of `dim` values:
/// the squared distances (`n^2 D / 2` for the `n = 2B` pooled samples), the `lambda_max`
/// estimate through the smaller of the `D x D` covariance and the `n x n` Gram (64 Lanczos
/// steps), and the kernel sums and median (charged 16 per pair).
pub fn check_madds(batch: u64, dim: u64) -> u64 {
    let n = batch.saturating_mul(2);
    let nn = n.saturating_mul(n);
    let distances = nn.saturating_mul(dim) / 2;
    let spectral = if dim <= n {
        n.saturating_mul(dim).saturating_mul(dim) / 2 + LANCZOS_STEPS.saturating_mul(dim).saturating_mul(dim)
    } else {
        LANCZOS_STEPS.saturating_mul(nn)
    };
    distances.saturating_add(spectral).saturating_add(nn.saturating_mul(PER_PAIR))
}

/// The cost of an episode of `batch` samples of `h x action_dim` chunks with overlaps of `dim`
/// values, whose recording (if any) keeps `recording_bytes` in memory.
pub fn episode_cost(batch: u64, h: u64, action_dim: u64, dim: u64, recording_bytes: u64) -> EpisodeCost {
    let chunk = h.saturating_mul(action_dim);
    EpisodeCost {
        workspace_bytes: workspace_bytes(batch, dim),
        previous_copy_bytes: batch.saturating_add(1).saturating_mul(chunk).saturating_mul(4),
        recording_bytes,
        check_madds: check_madds(batch, dim),
    }
}

fn mib(bytes: u64) -> String {
    format!("{:.1}", bytes as f64 / (1024.0 * 1024.0))
}

/// Whether an episode of `cost` fits the budgets of `limits`, with `open_bytes` already held by
/// the open episodes. `Err` is the refusal's message, naming the budget and the figures.
pub fn admit(cost: &EpisodeCost, limits: &LimitsConfig, open_bytes: u64) -> Result<(), String> {
    // Key and figures first, short: the wire message holds 128 bytes.
    if cost.check_madds > limits.max_check_madds {
        return Err(format!(
            "limits.max_check_madds = {:.2e}: a check would cost {:.2e} multiply-adds (~2 B^2 D); fewer samples or a mask",
            limits.max_check_madds as f64, cost.check_madds as f64
        ));
    }
    let memory = cost.memory_bytes();
    if memory > limits.max_episode_bytes {
        return Err(format!(
            "limits.max_episode_bytes = {} MiB: episode needs {} MiB (STAC {}, prev batch {}, recording {})",
            mib(limits.max_episode_bytes),
            mib(memory),
            mib(cost.workspace_bytes),
            mib(cost.previous_copy_bytes),
            mib(cost.recording_bytes)
        ));
    }
    if open_bytes.saturating_add(memory) > limits.max_open_bytes {
        return Err(format!(
            "limits.max_open_bytes = {} MiB: episode needs {} MiB, open episodes hold {} MiB",
            mib(limits.max_open_bytes),
            mib(memory),
            mib(open_bytes)
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::DaemonConfig;

    #[test]
    fn workspace_estimate_matches_the_buffers_at_a_known_shape() {
        // pusht: B = 256, D = 16: n = 512, z and zt 32 KiB each, sq_dist 1 MiB, median window
        // 511.5 KiB, covariance 2 KiB and its column-block pack 32 KiB, row-block column sums
        // 64 KiB, Lanczos (up to the Gram's dimension min(n, 2 D) = 32) 34 x 32 x 8.
        let n = 512u64;
        let expected = n * 16 * 4 * 2
            + n * n * 4
            + (n * (n - 1) / 2 + 8) * 4
            + 16 * 16 * 8
            + 16 * n * 4
            + (n / 16) * n * 4
            + 34 * 32 * 8
            + 16 * 8
            + n * 28
            + 256 * 24;
        assert_eq!(workspace_bytes(256, 16), expected);
    }

    #[test]
    fn default_budgets_admit_the_paper_and_the_bench_and_refuse_the_audit() {
        let limits = DaemonConfig::default().limits;
        // (B, h, k, |A| kept, D): pusht, close_box, push_chair, vla_stress at B = 64 and 256.
        for (b, h, a, d) in
            [(256, 16, 2, 16), (32, 16, 14, 12 * 12), (256, 16, 7, 12 * 6), (64, 50, 32, 800), (256, 50, 32, 800)]
        {
            let cost = episode_cost(b, h, a, d, 8 << 20);
            admit(&cost, &limits, 0).unwrap_or_else(|e| panic!("B={b} D={d}: {e}"));
        }
        // The audit's BEGIN: B = 1024, h = 256, |A| = 64, k = 1 (D = 255 x 64).
        let cost = episode_cost(1024, 256, 64, 255 * 64, 8 << 20);
        let e = admit(&cost, &limits, 0).unwrap_err();
        assert!(e.contains("limits.max_check_madds"), "{e}");
        // Memory: within compute but over the open-episodes budget.
        let cost = episode_cost(256, 50, 32, 800, 8 << 20);
        let e = admit(&cost, &limits, limits.max_open_bytes).unwrap_err();
        assert!(e.contains("limits.max_open_bytes"), "{e}");
    }
}
