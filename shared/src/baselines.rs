//! The paper's non-distributional baselines that need only the sampled actions.

use crate::stac::{ChunkBatch, OverlapGeometry};

/// Temporal min: `min_b mean((x_exec - y_b)^2)` over the overlap, where `x_exec` is the tail
/// `[k..h, kept]` of the previously executed chunk (`h x |A|` floats) and `y_b` the head
/// `[0..h-k, kept]` of current sample `b`.
pub fn temporal_min(prev_executed: &[f32], curr: ChunkBatch<'_>, geometry: &OverlapGeometry) -> f64 {
    let (k, a, steps) = (geometry.exec(), geometry.action_dim(), geometry.overlap_steps());
    let kept = geometry.kept();
    let mut best = f64::INFINITY;
    for b in 0..curr.batch() {
        let y = curr.chunk(b);
        let mut acc = 0.0f64;
        for t in 0..steps {
            for &c in kept {
                let diff = prev_executed[(k + t) * a + c] as f64 - y[t * a + c] as f64;
                acc += diff * diff;
            }
        }
        best = best.min(acc);
    }
    best / geometry.dim() as f64
}

/// Output variance: the variance over the B samples (ddof = 0) of each kept dim of each step
/// of the whole chunk, averaged over steps and dims.
pub fn output_variance(curr: ChunkBatch<'_>, geometry: &OverlapGeometry) -> f64 {
    let (h, a) = (geometry.horizon(), geometry.action_dim());
    let kept = geometry.kept();
    let nb = curr.batch() as f64;
    let mut total = 0.0f64;
    for t in 0..h {
        for &c in kept {
            let value = |b: usize| curr.chunk(b)[t * a + c] as f64;
            let m = (0..curr.batch()).map(value).sum::<f64>() / nb;
            total += (0..curr.batch()).map(|b| (value(b) - m).powi(2)).sum::<f64>() / nb;
        }
    }
    total / (h * kept.len()) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn baselines_by_hand() {
        // h = 2, k = 1, |A| = 1: overlap is one step.
        let g = OverlapGeometry::new(2, 1, 1, None).unwrap();
        let exec = [0.0f32, 1.0];
        let curr = [1.5f32, 9.0, 0.0, 9.0];
        let batch = ChunkBatch::new(&curr, 2, &g).unwrap();
        assert!((temporal_min(&exec, batch, &g) - 0.25).abs() < 1e-12);
        // step 0: {1.5, 0} var 0.5625; step 1: {9, 9} var 0.
        assert!((output_variance(batch, &g) - 0.28125).abs() < 1e-12);
    }
}
