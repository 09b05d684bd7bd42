//! Compute-time history for the status percentiles: a fixed ring, so recording a time
//! allocates nothing.

/// The most recent compute times, in microseconds.
#[derive(Debug)]
pub struct ComputeHistory {
    ring: Vec<f32>,
    next: usize,
    filled: bool,
    max_us: f64,
}

impl ComputeHistory {
    /// A ring of `capacity` entries.
    pub fn new(capacity: usize) -> Self {
        Self { ring: vec![0.0; capacity.max(1)], next: 0, filled: false, max_us: f64::NAN }
    }

    /// Records one compute time.
    pub fn record(&mut self, us: f64) {
        self.ring[self.next] = us as f32;
        self.next += 1;
        if self.next == self.ring.len() {
            self.next = 0;
            self.filled = true;
        }
        self.max_us = if self.max_us.is_nan() { us } else { self.max_us.max(us) };
    }

    /// Number of times the percentiles cover.
    pub fn len(&self) -> usize {
        if self.filled { self.ring.len() } else { self.next }
    }

    /// Whether nothing was recorded.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// p50, p99 and p99.9 of the recent times (nearest rank) and the largest time since start;
    /// NaN when empty. Off the check path: sorts a copy.
    pub fn percentiles(&self) -> [f64; 4] {
        let n = self.len();
        if n == 0 {
            return [f64::NAN; 4];
        }
        let mut sorted: Vec<f64> = self.ring[..n].iter().map(|&us| f64::from(us)).collect();
        sorted.sort_by(f64::total_cmp);
        let rank = |q: f64| sentinel_core::quantile::nearest_rank(&sorted, q);
        [rank(0.5), rank(0.99), rank(0.999), self.max_us]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles_over_the_ring() {
        let mut h = ComputeHistory::new(1000);
        assert!(h.percentiles()[0].is_nan());
        for i in 1..=1000 {
            h.record(i as f64);
        }
        assert_eq!(h.percentiles(), [500.0, 990.0, 999.0, 1000.0]);
        h.record(5000.0); // overwrites the oldest (1)
        assert_eq!(h.len(), 1000);
        assert_eq!(h.percentiles()[3], 5000.0);
        assert_eq!(h.percentiles()[0], 501.0);
    }
}
