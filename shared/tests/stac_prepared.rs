//! The prepared tail (`StacWorkspace::prepare_next` after query t, then
//! `distances_from_prepared` at query t + 1) gives the same bits as `distances(prev, curr)`,
//! for every gamma and bandwidth rule, on every `lambda_max` operator and the stabilised cross
//! sums, over an episode's consecutive queries, on the calling thread and on pools of 1 and 2, with
//! and without the median's presorted tail.

mod common;

use common::{bits, data};
use sentinel_core::stac::{
    BandwidthRule, ChunkBatch, GammaRule, OverlapGeometry, StacError, StacSettings, StacWorkspace,
};

fn every_rule() -> Vec<StacSettings> {
    let gammas = [GammaRule::Median, GammaRule::InverseDim, GammaRule::MaxEig, GammaRule::Fixed(0.3)];
    let bandwidths = [BandwidthRule::MaxEig, BandwidthRule::Fixed(1.0), BandwidthRule::Fixed(0.05)];
    gammas
        .iter()
        .flat_map(|&mmd_gamma| bandwidths.iter().map(move |&kde_bandwidth| StacSettings { mmd_gamma, kde_bandwidth }))
        .collect()
}

#[test]
fn prepared_and_unprepared_distances_are_bit_identical() {
    // (B, h, k, |A|, shift per query): D = 16 (dense covariance), 150 at n = 400 (Z^T Z v),
    // 300 at n = 400 (the Gram), close_box's D = 144 at B = 32, and B = 97 (ragged panels and
    // blocks) with a large shift (the cross sums' shifted path at the narrow bandwidth).
    let cases =
        [(256, 16, 8, 2, 0.1), (200, 2, 1, 150, 0.2), (200, 4, 1, 100, 0.1), (32, 16, 4, 12, 0.1), (97, 16, 8, 2, 3.0)];
    let pools: Vec<rayon::ThreadPool> =
        [1, 2].iter().map(|&t| rayon::ThreadPoolBuilder::new().num_threads(t).build().unwrap()).collect();
    for (b, h, k, a, shift) in cases {
        let g = OverlapGeometry::new(h, k, a, None).unwrap();
        let queries: Vec<Vec<f32>> = (0..4).map(|q| data(b * h * a, 10 + q, shift * q as f32, 1.0)).collect();
        let batch = |q: usize| ChunkBatch::new(&queries[q], b, &g).unwrap();
        for settings in every_rule() {
            let mut plain = StacWorkspace::new(g.clone(), b);
            plain.set_parallel(false);
            let want: Vec<[u64; 5]> = (1..queries.len())
                .map(|q| bits(&plain.distances(batch(q - 1), batch(q), &settings).unwrap()))
                .collect();
            assert!(want.iter().all(|w| w.iter().all(|&x| f64::from_bits(x).is_finite())), "B = {b}, {settings:?}");
            // (threads, presort): 0 threads is the calling thread alone.
            for (threads, presort) in [(0, true), (1, true), (2, true), (0, false)] {
                let mut ws = StacWorkspace::new(g.clone(), b);
                ws.set_parallel(threads > 0);
                ws.set_min_parallel_work(0);
                ws.set_presort_median(presort);
                // The daemon's order: after query q - 1's verdict, prepare it; then score q.
                let step = |ws: &mut StacWorkspace, q: usize| {
                    ws.prepare_next(batch(q - 1), &settings).unwrap();
                    ws.distances_from_prepared(batch(q), &settings).unwrap()
                };
                for q in 1..queries.len() {
                    let got =
                        if threads == 0 { step(&mut ws, q) } else { pools[threads - 1].install(|| step(&mut ws, q)) };
                    let got = bits(&got);
                    assert_eq!(
                        got,
                        want[q - 1],
                        "B = {b}, D = {}, {settings:?}, query {q}, threads {threads}, presort {presort}",
                        g.dim()
                    );
                }
            }
        }
    }
}

#[test]
fn a_tail_prepared_for_other_settings_gives_the_same_bits() {
    let (b, h, k, a) = (64, 16, 8, 2);
    let g = OverlapGeometry::new(h, k, a, None).unwrap();
    let (prev, curr) = (data(b * h * a, 1, 0.0, 1.0), data(b * h * a, 2, 0.4, 1.3));
    let (p, c) = (ChunkBatch::new(&prev, b, &g).unwrap(), ChunkBatch::new(&curr, b, &g).unwrap());
    let fixed = StacSettings { mmd_gamma: GammaRule::InverseDim, kde_bandwidth: BandwidthRule::Fixed(1.0) };
    let median = StacSettings::default();
    let mut plain = StacWorkspace::new(g.clone(), b);
    let (want_fixed, want_median) =
        (bits(&plain.distances(p, c, &fixed).unwrap()), bits(&plain.distances(p, c, &median).unwrap()));
    let mut ws = StacWorkspace::new(g.clone(), b);
    for (prepared_with, scored_with, want) in [
        (fixed, median, want_median),
        (fixed, fixed, want_fixed),
        (median, fixed, want_fixed),
        (median, median, want_median),
    ] {
        ws.prepare_next(p, &prepared_with).unwrap();
        assert_eq!(bits(&ws.distances_from_prepared(c, &scored_with).unwrap()), want);
    }
}

#[test]
fn nothing_prepared_is_a_typed_error() {
    let (b, h, k, a) = (8, 4, 2, 3);
    let g = OverlapGeometry::new(h, k, a, None).unwrap();
    let (prev, curr) = (data(b * h * a, 1, 0.0, 1.0), data(b * h * a, 2, 0.1, 1.0));
    let (p, c) = (ChunkBatch::new(&prev, b, &g).unwrap(), ChunkBatch::new(&curr, b, &g).unwrap());
    let settings = StacSettings::default();
    let mut ws = StacWorkspace::new(g.clone(), b);
    assert!(!ws.is_prepared());
    assert_eq!(ws.distances_from_prepared(c, &settings), Err(StacError::NotPrepared));
    ws.prepare_next(p, &settings).unwrap();
    assert!(ws.is_prepared());
    ws.distances_from_prepared(c, &settings).unwrap();
    // Used up: the next query needs its own preparation, a stale tail is never scored against.
    assert!(!ws.is_prepared());
    assert_eq!(ws.distances_from_prepared(c, &settings), Err(StacError::NotPrepared));
    // A full evaluation replaces the prepared tail.
    ws.prepare_next(p, &settings).unwrap();
    ws.distances(c, p, &settings).unwrap();
    assert_eq!(ws.distances_from_prepared(c, &settings), Err(StacError::NotPrepared));
    // A bad value in the batch to prepare is located on the previous side.
    let mut bad = prev.clone();
    bad[h * a + a * k + 1] = f32::NAN;
    let err = ws.prepare_next(ChunkBatch::new(&bad, b, &g).unwrap(), &settings).unwrap_err();
    assert!(matches!(err, StacError::NonFinite { sample: 1, step, dim: 1, .. } if step == k), "{err:?}");
    assert!(!ws.is_prepared());
}
