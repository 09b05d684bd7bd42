//! Quantiles of a sample, the two ways the project takes them: numpy's linear interpolation
//! (the authors' reference calibration rule, detection-time percentiles) and the nearest rank
//! (latency percentiles: a value that was actually measured).

/// numpy's `np.quantile(scores, q)` with its default `method="linear"`.
pub fn reference_quantile(scores: &[f64], q: f64) -> f64 {
    let mut sorted = scores.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    let virtual_index = (n as f64 - 1.0) * q;
    let lo = (virtual_index.floor() as usize).min(n - 1);
    let hi = (lo + 1).min(n - 1);
    let t = virtual_index - lo as f64;
    let (a, b) = (sorted[lo], sorted[hi]);
    if a == b {
        return a;
    }
    // numpy's _lerp: from the nearer end, for accuracy.
    let diff = b - a;
    if t >= 0.5 { b - diff * (1.0 - t) } else { a + diff * t }
}

/// The nearest-rank `q`-quantile (`0 < q <= 1`) of an ascending sorted, non-empty sample:
/// the smallest value with at least a fraction `q` of the sample at or below it.
pub fn nearest_rank(sorted: &[f64], q: f64) -> f64 {
    let n = sorted.len();
    let rank = ((q * n as f64).ceil() as usize).clamp(1, n);
    sorted[rank - 1]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_is_a_measured_value() {
        let v: Vec<f64> = (1..=1000).map(f64::from).collect();
        assert_eq!((nearest_rank(&v, 0.5), nearest_rank(&v, 0.99), nearest_rank(&v, 0.999)), (500.0, 990.0, 999.0));
        assert_eq!(nearest_rank(&[7.0], 0.999), 7.0);
    }
}
