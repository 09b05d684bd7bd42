//! Properties every STAC distance must have, whatever the inputs.

use proptest::prelude::*;
use sentinel_core::stac::{
    BandwidthRule, ChunkBatch, GammaRule, OverlapGeometry, StacDistances, StacSettings, StacWorkspace,
};

/// A small random STAC problem: geometry, two batches, settings.
#[derive(Debug, Clone)]
struct Problem {
    h: usize,
    k: usize,
    a: usize,
    b: usize,
    prev: Vec<f32>,
    curr: Vec<f32>,
    settings: StacSettings,
}

fn settings() -> impl Strategy<Value = StacSettings> {
    let gamma = prop_oneof![
        Just(GammaRule::InverseDim),
        Just(GammaRule::Median),
        Just(GammaRule::MaxEig),
        (0.01f64..2.0).prop_map(GammaRule::Fixed)
    ];
    let bw = prop_oneof![Just(BandwidthRule::MaxEig), (0.2f64..3.0).prop_map(BandwidthRule::Fixed)];
    (gamma, bw).prop_map(|(mmd_gamma, kde_bandwidth)| StacSettings { mmd_gamma, kde_bandwidth })
}

fn problem() -> impl Strategy<Value = Problem> {
    (2usize..12, 1usize..4, 2usize..40, settings()).prop_flat_map(|(h, a, b, settings)| {
        let n = b * h * a;
        (1..h, prop::collection::vec(-3.0f32..3.0, n), prop::collection::vec(-3.0f32..3.0, n))
            .prop_map(move |(k, prev, curr)| Problem { h, k, a, b, prev, curr, settings })
    })
}

fn run(p: &Problem, prev: &[f32], curr: &[f32]) -> StacDistances {
    let g = OverlapGeometry::new(p.h, p.k, p.a, None).unwrap();
    let mut ws = StacWorkspace::new(g.clone(), p.b);
    ws.distances(ChunkBatch::new(prev, p.b, &g).unwrap(), ChunkBatch::new(curr, p.b, &g).unwrap(), &p.settings).unwrap()
}

/// The batch whose head equals `x`'s tail, so both overlaps hold the same samples.
fn head_from_tail(p: &Problem, x: &[f32]) -> Vec<f32> {
    let mut y = vec![0.0f32; x.len()];
    let (h, k, a) = (p.h, p.k, p.a);
    for b in 0..p.b {
        for t in 0..h - k {
            for c in 0..a {
                y[(b * h + t) * a + c] = x[(b * h + k + t) * a + c];
            }
        }
    }
    y
}

/// The batch whose tail equals `y`'s head.
fn tail_from_head(p: &Problem, y: &[f32]) -> Vec<f32> {
    let mut x = vec![0.0f32; y.len()];
    let (h, k, a) = (p.h, p.k, p.a);
    for b in 0..p.b {
        for t in 0..h - k {
            for c in 0..a {
                x[(b * h + k + t) * a + c] = y[(b * h + t) * a + c];
            }
        }
    }
    x
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs()))
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(96))]

    #[test]
    fn a_batch_against_itself_is_at_distance_zero(p in problem()) {
        let same = head_from_tail(&p, &p.prev);
        let d = run(&p, &p.prev, &same);
        prop_assert!(d.mmd.abs() < 1e-5, "mmd {}", d.mmd);
        prop_assert!(d.kl_forward.abs() < 1e-4, "forward {}", d.kl_forward);
        prop_assert!(d.kl_reverse.abs() < 1e-4, "reverse {}", d.kl_reverse);
    }

    #[test]
    fn mmd_is_symmetric_and_non_negative(p in problem()) {
        let d = run(&p, &p.prev, &p.curr);
        // Swap the roles: the new prev's tail is curr's head, the new curr's head prev's tail.
        let d2 = run(&p, &tail_from_head(&p, &p.curr), &head_from_tail(&p, &p.prev));
        prop_assert!(d.mmd >= -1e-6, "mmd {}", d.mmd);
        prop_assert!(close(d.mmd, d2.mmd, 1e-4), "{} vs {}", d.mmd, d2.mmd);
        // Forward and reverse KL swap with the roles.
        prop_assert!(close(d.kl_forward, d2.kl_reverse, 1e-3), "{} vs {}", d.kl_forward, d2.kl_reverse);
    }

    #[test]
    fn sample_order_does_not_matter(p in problem(), seed in any::<u64>()) {
        let d = run(&p, &p.prev, &p.curr);
        let chunk = p.h * p.a;
        let mut order: Vec<usize> = (0..p.b).collect();
        let mut s = seed | 1;
        for i in (1..p.b).rev() {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            order.swap(i, (s % (i as u64 + 1)) as usize);
        }
        let permute = |x: &[f32]| order.iter().flat_map(|&b| x[b * chunk..(b + 1) * chunk].to_vec()).collect::<Vec<f32>>();
        let e = run(&p, &permute(&p.prev), &p.curr);
        let f = run(&p, &p.prev, &permute(&p.curr));
        for other in [e, f] {
            prop_assert!(close(d.mmd, other.mmd, 1e-4), "{} vs {}", d.mmd, other.mmd);
            prop_assert!(close(d.kl_forward, other.kl_forward, 1e-4));
            prop_assert!(close(d.kl_reverse, other.kl_reverse, 1e-4));
            prop_assert!(close(d.gamma, other.gamma, 1e-5));
            prop_assert!(close(d.bandwidth, other.bandwidth, 1e-5));
        }
    }
}

#[test]
fn non_finite_values_are_located() {
    let g = OverlapGeometry::new(4, 2, 2, None).unwrap();
    let mut ws = StacWorkspace::new(g.clone(), 3);
    let prev = vec![0.5f32; 3 * 8];
    let mut curr = prev.clone();
    curr[8 + 2 + 1] = f32::NAN; // sample 1, step 1, dim 1 (inside the head)
    let err = ws
        .distances(
            ChunkBatch::new(&prev, 3, &g).unwrap(),
            ChunkBatch::new(&curr, 3, &g).unwrap(),
            &StacSettings::default(),
        )
        .unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("current") && msg.contains("sample 1") && msg.contains("step 1") && msg.contains("dim 1"),
        "{msg}"
    );
}

#[test]
fn oversized_batches_are_refused() {
    let g = OverlapGeometry::new(4, 2, 1, None).unwrap();
    let mut ws = StacWorkspace::new(g.clone(), 2);
    let x = vec![0.0f32; 3 * 4];
    let err = ws
        .distances(ChunkBatch::new(&x, 3, &g).unwrap(), ChunkBatch::new(&x, 3, &g).unwrap(), &StacSettings::default())
        .unwrap_err();
    assert!(err.to_string().contains("maximum of 2"), "{err}");
}

#[test]
fn identical_samples_give_zero_not_nan() {
    let g = OverlapGeometry::new(4, 2, 2, None).unwrap();
    let mut ws = StacWorkspace::new(g.clone(), 8);
    let x = vec![1.25f32; 8 * 8];
    let d = ws
        .distances(ChunkBatch::new(&x, 8, &g).unwrap(), ChunkBatch::new(&x, 8, &g).unwrap(), &StacSettings::default())
        .unwrap();
    assert_eq!((d.mmd, d.kl_forward, d.kl_reverse), (0.0, 0.0, 0.0));
}

#[test]
fn subsampling_all_rows_in_order_equals_the_full_batch() {
    let g = OverlapGeometry::new(6, 3, 2, None).unwrap();
    let prev: Vec<f32> = (0..10 * 12).map(|i| ((i * 37 % 23) as f32).sin()).collect();
    let curr: Vec<f32> = (0..10 * 12).map(|i| ((i * 11 % 19) as f32).cos()).collect();
    let (p, c) = (ChunkBatch::new(&prev, 10, &g).unwrap(), ChunkBatch::new(&curr, 10, &g).unwrap());
    let mut ws = StacWorkspace::new(g.clone(), 10);
    let s = StacSettings::default();
    let full = ws.distances(p, c, &s).unwrap();
    let rows: Vec<usize> = (0..10).collect();
    assert_eq!(ws.distances_of_rows(p, &rows, c, &rows, &s).unwrap(), full);
    assert!(ws.distances_of_rows(p, &[0, 10], c, &rows, &s).is_err());
}
