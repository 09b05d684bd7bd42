//! The band threshold's false-alarm guarantee over the whole trajectory, checked statistically.
//!
//! Synthetic successful episodes are i.i.d.: a random number of queries, a per-episode
//! spread, and skewed per-query distances (some negative, as KL estimates can be), cumulated
//! with [`CumulativeScore`]. For each of `R` seeded trials we fit a band on `M` episodes and
//! test one fresh episode; a false alarm is its score above the band at any query. The
//! excursions are continuous, so the exact false-alarm probability is
//! `p = 1 - r / (M2 + 1)` with `M2` the calibration half and `r = ceil((M2 + 1)(1 - delta))`,
//! and `p <= delta`. The count over `R` trials is Binomial(R, p): accepted within 4 standard
//! deviations, and separately within 4 standard deviations of `R * delta`.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sentinel_core::calibration::{ThresholdBand, conformal_rank};
use sentinel_core::score::CumulativeScore;

fn trajectory(rng: &mut ChaCha8Rng) -> Vec<f64> {
    let queries = rng.random_range(10..40);
    let spread = 0.5 + rng.random::<f64>();
    let mut eta = CumulativeScore::new();
    (0..queries)
        .map(|_| {
            let u: f64 = rng.random();
            let v: f64 = rng.random();
            eta.add(spread * (-(u.max(1e-300)).ln() * 0.1 + (v - 0.2) * 0.05));
            eta.value()
        })
        .collect()
}

fn false_alarms(m: usize, delta: f64, trials: usize, seed: u64) -> usize {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut count = 0;
    for _ in 0..trials {
        let cal: Vec<Vec<f64>> = (0..m).map(|_| trajectory(&mut rng)).collect();
        let refs: Vec<&[f64]> = cal.iter().map(Vec::as_slice).collect();
        let band = ThresholdBand::fit(&refs, delta).unwrap();
        let fresh = trajectory(&mut rng);
        if fresh.iter().enumerate().any(|(q, &eta)| band.alarm(q, eta)) {
            count += 1;
        }
    }
    count
}

fn sigma(trials: usize, p: f64) -> f64 {
    (trials as f64 * p * (1.0 - p)).sqrt()
}

#[test]
fn band_false_alarm_rate_over_the_trajectory_is_at_most_delta() {
    let trials = 4_000;
    for (m, delta, seed) in [(50, 0.05, 11), (40, 0.1, 12), (20, 0.2, 13)] {
        let count = false_alarms(m, delta, trials, seed);
        let m2 = m / 2;
        let p = 1.0 - conformal_rank(m2, delta) as f64 / (m2 as f64 + 1.0);
        let expected = trials as f64 * p;
        println!(
            "M = {m} (M2 = {m2}), delta = {delta}: {count} false alarms in {trials} trials (rate {:.4}, exact {p:.4})",
            count as f64 / trials as f64
        );
        assert!(p <= delta + 1e-12, "the rank itself breaks the guarantee");
        assert!((count as f64 - expected).abs() <= 4.0 * sigma(trials, p).max(1.0), "M = {m}: {count} vs {expected}");
        assert!(count as f64 <= trials as f64 * delta + 4.0 * sigma(trials, delta), "M = {m}: rate above delta");
    }
}
