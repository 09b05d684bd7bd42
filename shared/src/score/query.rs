//! One query's detector values in verdict-slot order: the per-query rule, written once, that
//! the daemon applies to a live check and the offline scorer applies to a recorded query.
//!
//! Query 0 has no previous batch: its STAC distances (and `gamma`, `bandwidth`) are 0, and so is
//! `temporal_min` (it needs the previous executed chunk). `output_variance` and the scalars count
//! from query 0.

use crate::baselines;
use crate::stac::{ChunkBatch, OverlapGeometry, StacDistances};
use crate::wire::{MAX_DETECTORS, MAX_SCALARS, detector as slot};

/// What the episode holds of the chunk executed after the previous query: the input of the
/// temporal-min baseline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PreviousExecuted<'a> {
    /// The episode does not send executed chunks: no `temporal_min` slot.
    NotSent,
    /// It sends them, but nothing was executed before this query (query 0): `temporal_min` is 0.
    NoneYet,
    /// The chunk executed after the previous query (`h * |A|` floats).
    Chunk(&'a [f32]),
}

/// One query's value per verdict slot (docs/wire.md, "Detector slots"), which slots it
/// computed, and the STAC scales it used. Plain data on the stack: computing it allocates
/// nothing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QueryValues {
    /// The raw value per slot (STAC distances unclamped); 0 in slots not computed.
    pub values: [f64; MAX_DETECTORS],
    /// Bit `i`: slot `i` was computed for this query.
    pub mask: u32,
    /// The MMD kernel scale (0 at query 0).
    pub gamma: f64,
    /// The KDE bandwidth (0 at query 0).
    pub bandwidth: f64,
}

impl QueryValues {
    /// The values of one query whose current batch is `curr`: the STAC `distances` to the
    /// previous batch (`None` at query 0), the temporal-min baseline against the previously
    /// executed chunk, the output variance, and the episode's per-query `scalars` in the order
    /// given at BEGIN (at most [`MAX_SCALARS`]; any beyond are ignored).
    pub fn compute(
        geometry: &OverlapGeometry,
        curr: ChunkBatch<'_>,
        distances: Option<&StacDistances>,
        previous_executed: PreviousExecuted<'_>,
        scalars: impl IntoIterator<Item = f64>,
    ) -> Self {
        let mut q = QueryValues { values: [0.0; MAX_DETECTORS], mask: 0, gamma: 0.0, bandwidth: 0.0 };
        q.mask |= (1 << slot::STAC_MMD) | (1 << slot::STAC_KL_FORWARD) | (1 << slot::STAC_KL_REVERSE);
        if let Some(d) = distances {
            q.values[slot::STAC_MMD] = d.mmd;
            q.values[slot::STAC_KL_FORWARD] = d.kl_forward;
            q.values[slot::STAC_KL_REVERSE] = d.kl_reverse;
            q.gamma = d.gamma;
            q.bandwidth = d.bandwidth;
        }
        match previous_executed {
            PreviousExecuted::NotSent => {}
            PreviousExecuted::NoneYet => q.mask |= 1 << slot::TEMPORAL_MIN,
            PreviousExecuted::Chunk(executed) => {
                q.values[slot::TEMPORAL_MIN] = baselines::temporal_min(executed, curr, geometry);
                q.mask |= 1 << slot::TEMPORAL_MIN;
            }
        }
        q.values[slot::OUTPUT_VARIANCE] = baselines::output_variance(curr, geometry);
        q.mask |= 1 << slot::OUTPUT_VARIANCE;
        for (i, s) in (slot::SCALAR_BASE..slot::SCALAR_BASE + MAX_SCALARS).zip(scalars) {
            q.values[i] = s;
            q.mask |= 1 << i;
        }
        q
    }

    /// Whether slot `i` was computed for this query.
    pub fn has(&self, i: usize) -> bool {
        i < MAX_DETECTORS && self.mask & (1 << i) != 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geometry() -> OverlapGeometry {
        OverlapGeometry::new(4, 2, 2, None).unwrap()
    }

    #[test]
    fn query_zero_has_zero_distances_and_a_zero_temporal_min_when_executed_chunks_are_sent() {
        let g = geometry();
        let data: Vec<f32> = (0..3 * 8).map(|i| (i % 5) as f32).collect();
        let curr = ChunkBatch::new(&data, 3, &g).unwrap();
        let q = QueryValues::compute(&g, curr, None, PreviousExecuted::NoneYet, [2.5]);
        for s in [slot::STAC_MMD, slot::STAC_KL_FORWARD, slot::STAC_KL_REVERSE, slot::TEMPORAL_MIN] {
            assert!(q.has(s));
            assert_eq!(q.values[s], 0.0);
        }
        assert_eq!((q.gamma, q.bandwidth), (0.0, 0.0));
        assert_eq!(q.values[slot::OUTPUT_VARIANCE], baselines::output_variance(curr, &g));
        assert_eq!(q.values[slot::SCALAR_BASE], 2.5);
        assert!(q.has(slot::SCALAR_BASE) && !q.has(slot::SCALAR_BASE + 1));
        let q = QueryValues::compute(&g, curr, None, PreviousExecuted::NotSent, []);
        assert!(!q.has(slot::TEMPORAL_MIN) && !q.has(slot::SCALAR_BASE));
        // Scalars beyond MAX_SCALARS have no slot.
        let q = QueryValues::compute(&g, curr, None, PreviousExecuted::NotSent, (0..12).map(f64::from));
        assert_eq!(q.mask >> slot::SCALAR_BASE, (1 << MAX_SCALARS) - 1);
    }

    #[test]
    fn later_queries_carry_the_distances_and_the_temporal_min() {
        let g = geometry();
        let data: Vec<f32> = (0..3 * 8).map(|i| (i % 7) as f32 * 0.5).collect();
        let curr = ChunkBatch::new(&data, 3, &g).unwrap();
        let executed = [0.25f32; 8];
        let d = StacDistances { mmd: 0.1, kl_forward: -0.2, kl_reverse: 0.3, gamma: 4.0, bandwidth: 0.5 };
        let q = QueryValues::compute(&g, curr, Some(&d), PreviousExecuted::Chunk(&executed), []);
        assert_eq!(q.values[..3], [0.1, -0.2, 0.3]);
        assert_eq!((q.gamma, q.bandwidth), (4.0, 0.5));
        assert_eq!(q.values[slot::TEMPORAL_MIN], baselines::temporal_min(&executed, curr, &g));
        assert!(q.has(slot::TEMPORAL_MIN));
    }
}
