//! STAC results do not depend on the number of threads: a query split over a rayon pool of 1,
//! 2 or 3 threads, or run on the calling thread alone, gives the same bits, on every path
//! (median and `max_eig` through each of the three `lambda_max` operators, the stabilised
//! cross sums, sub-sampled rows).

mod common;

use common::{bits, data};
use sentinel_core::stac::{BandwidthRule, ChunkBatch, GammaRule, OverlapGeometry, StacSettings, StacWorkspace};

#[test]
fn results_are_bit_identical_for_any_thread_count() {
    let median = StacSettings { mmd_gamma: GammaRule::Median, kde_bandwidth: BandwidthRule::MaxEig };
    let fixed = StacSettings { mmd_gamma: GammaRule::InverseDim, kde_bandwidth: BandwidthRule::Fixed(1.0) };
    // A small bandwidth far from the data: the cross sums take the shifted path.
    let narrow = StacSettings { mmd_gamma: GammaRule::MaxEig, kde_bandwidth: BandwidthRule::Fixed(0.05) };
    // (B, h, k, |A|, settings, shift between batches): D = 16 (dense covariance), D = 150 with
    // n = 400 (Z^T Z v), D = 300 with n = 400 (the Gram), close_box's shape.
    let cases = [
        (256, 16, 8, 2, median, 0.1),
        (200, 2, 1, 150, median, 0.2),
        (200, 4, 1, 100, median, 0.1),
        (97, 16, 8, 2, narrow, 3.0),
        (32, 16, 4, 12, fixed, 0.1),
        (300, 16, 4, 6, narrow, 0.5),
    ];
    let pools: Vec<rayon::ThreadPool> =
        [1, 2, 3].iter().map(|&t| rayon::ThreadPoolBuilder::new().num_threads(t).build().unwrap()).collect();
    for (b, h, k, a, settings, shift) in cases {
        let g = OverlapGeometry::new(h, k, a, None).unwrap();
        let (prev, curr) = (data(b * h * a, 1, 0.0, 1.0), data(b * h * a, 2, shift, 1.2));
        let (p, c) = (ChunkBatch::new(&prev, b, &g).unwrap(), ChunkBatch::new(&curr, b, &g).unwrap());
        let mut ws = StacWorkspace::new(g.clone(), b);
        ws.set_parallel(false);
        let serial = ws.distances(p, c, &settings).unwrap();
        let rows: Vec<usize> = (0..b).rev().step_by(2).collect();
        let serial_rows = ws.distances_of_rows(p, &rows, c, &rows, &settings).unwrap();
        assert!(serial.mmd.is_finite() && serial.kl_forward.is_finite() && serial.kl_reverse.is_finite());
        ws.set_parallel(true);
        // Every case split, small ones included (the default leaves them on the calling thread).
        ws.set_min_parallel_work(0);
        for (threads, pool) in [1, 2, 3].iter().zip(&pools) {
            let got = pool.install(|| ws.distances(p, c, &settings)).unwrap();
            assert_eq!(bits(&got), bits(&serial), "B = {b}, D = {}, {threads} threads", g.dim());
            let got_rows = pool.install(|| ws.distances_of_rows(p, &rows, c, &rows, &settings)).unwrap();
            assert_eq!(bits(&got_rows), bits(&serial_rows), "B = {b}, rows, {threads} threads");
        }
    }
}
