//! The conformal threshold's false-alarm guarantee, checked statistically.
//!
//! Synthetic successful episodes are i.i.d.: each has a random number of queries and i.i.d.
//! per-query distances (some negative, as KL estimates can be), cumulated with
//! [`CumulativeScore`]. For each of `R` seeded trials we calibrate on `M` episodes and test one
//! fresh episode. A false alarm happens when its terminal score exceeds the threshold. For
//! continuous scores the exact false-alarm probability is `p = 1 - r / (M + 1)` with
//! `r = ceil((M + 1)(1 - delta))`, and `p <= delta`. The count over `R` trials is
//! Binomial(R, p); we accept it within 4 standard deviations (two-sided, a chance failure
//! rate of about 6e-5), and separately require it to stay within 4 standard deviations of
//! `R * delta`, i.e. the rate is at or below delta up to binomial noise.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sentinel_core::calibration::{QuantileRule, conformal_rank};
use sentinel_core::score::CumulativeScore;

fn terminal_score(rng: &mut ChaCha8Rng) -> f64 {
    let queries = rng.random_range(5..20);
    let mut eta = CumulativeScore::new();
    for _ in 0..queries {
        // A skewed distance distribution with occasional negative estimates.
        let u: f64 = rng.random();
        let v: f64 = rng.random();
        eta.add(-(u.max(1e-300)).ln() * 0.1 + (v - 0.2) * 0.05);
    }
    eta.value()
}

/// False alarms of `rule` over `trials` calibrations on `m` episodes.
fn false_alarms(rule: QuantileRule, m: usize, delta: f64, trials: usize, seed: u64) -> usize {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut cal = vec![0.0; m];
    let mut count = 0;
    for _ in 0..trials {
        cal.iter_mut().for_each(|s| *s = terminal_score(&mut rng));
        let threshold = rule.threshold(&cal, delta).unwrap().value;
        if rule.alarm(terminal_score(&mut rng), threshold) {
            count += 1;
        }
    }
    count
}

fn sigma(trials: usize, p: f64) -> f64 {
    (trials as f64 * p * (1.0 - p)).sqrt()
}

#[test]
fn conformal_false_alarm_rate_is_at_most_delta() {
    let trials = 10_000;
    for (m, delta, seed) in [(50, 0.05, 1), (19, 0.05, 2), (10, 0.2, 3)] {
        let count = false_alarms(QuantileRule::Conformal, m, delta, trials, seed);
        let rank = conformal_rank(m, delta);
        let p = 1.0 - rank as f64 / (m as f64 + 1.0);
        let expected = trials as f64 * p;
        println!(
            "M = {m}, delta = {delta}: {count} false alarms in {trials} trials (rate {:.4}, exact {p:.4})",
            count as f64 / trials as f64
        );
        assert!(p <= delta + 1e-12, "the rank itself breaks the guarantee");
        assert!((count as f64 - expected).abs() <= 4.0 * sigma(trials, p).max(1.0), "M = {m}: {count} vs {expected}");
        assert!(count as f64 <= trials as f64 * delta + 4.0 * sigma(trials, delta), "M = {m}: rate above delta");
    }
}

#[test]
fn reference_rule_can_exceed_delta_with_few_episodes() {
    // The authors' linear quantile has no such guarantee: with M = 10 at delta = 0.05 the
    // threshold interpolates between the 9th and 10th smallest scores, and the false-alarm
    // rate is about (M + 1 - 9.55) / (M + 1) = 0.13, well above delta.
    let trials = 10_000;
    let count = false_alarms(QuantileRule::Reference, 10, 0.05, trials, 5);
    let rate = count as f64 / trials as f64;
    println!("reference rule, M = 10, delta = 0.05: false-alarm rate {rate:.4}");
    assert!(count as f64 > trials as f64 * 0.05 + 4.0 * sigma(trials, 0.05), "rate {rate}");
}
