//! Cumulative scores: the sum over an episode's queries of `max(value, 0)`, per detector.

use crate::wire::MAX_DETECTORS;

use super::QueryValues;

/// The cumulative score `eta` of one detector over an episode: the sum of `max(value, 0)`.
///
/// KL estimates can dip below 0 by estimator noise; clamping keeps `eta` non-decreasing, as
/// the conformal guarantee assumes. A NaN value adds nothing (`f64::max` ignores NaN).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CumulativeScore {
    total: f64,
    queries: usize,
}

impl CumulativeScore {
    /// A score of 0 before any query.
    pub fn new() -> Self {
        Self::default()
    }
    /// Adds one query's value; returns the new cumulative score.
    pub fn add(&mut self, value: f64) -> f64 {
        self.total += value.max(0.0);
        self.queries += 1;
        self.total
    }
    /// The cumulative score so far.
    pub fn value(&self) -> f64 {
        self.total
    }
    /// How many values were added.
    pub fn queries(&self) -> usize {
        self.queries
    }
    /// Back to 0, for a new episode.
    pub fn reset(&mut self) {
        *self = Self::default();
    }
}

/// An episode's cumulative score in every verdict slot: each query's [`QueryValues`] adds to
/// the slots it computed. The daemon keeps one per open episode; the offline scorer one per
/// scored episode.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CumulativeScores {
    slots: [CumulativeScore; MAX_DETECTORS],
}

impl CumulativeScores {
    /// Every slot at 0, before query 0.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one query's values to the slots it computed (`query.mask`).
    pub fn add(&mut self, query: &QueryValues) {
        for (i, (score, &value)) in self.slots.iter_mut().zip(&query.values).enumerate() {
            if query.has(i) {
                score.add(value);
            }
        }
    }

    /// The cumulative score of slot `i` so far.
    pub fn value(&self, i: usize) -> f64 {
        self.slots[i].value()
    }

    /// Every slot's cumulative score so far (0 in slots never computed).
    pub fn values(&self) -> [f64; MAX_DETECTORS] {
        self.slots.map(|s| s.value())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cumulative_score_clamps_and_never_decreases() {
        let mut s = CumulativeScore::new();
        assert_eq!(s.add(1.5), 1.5);
        assert_eq!(s.add(-0.25), 1.5);
        assert_eq!(s.add(f64::NAN), 1.5);
        assert_eq!(s.add(0.5), 2.0);
        assert_eq!(s.queries(), 4);
        s.reset();
        assert_eq!(s.value(), 0.0);
    }

    proptest::proptest! {
        #[test]
        fn cumulative_score_is_the_clamped_running_sum(values in proptest::collection::vec(-10.0f64..10.0, 0..64)) {
            let mut s = CumulativeScore::new();
            let mut last = 0.0;
            let mut sum = 0.0;
            for &v in &values {
                let now = s.add(v);
                sum += v.max(0.0);
                proptest::prop_assert!(now >= last);
                proptest::prop_assert!((now - sum).abs() <= 1e-9 * sum.max(1.0));
                last = now;
            }
        }
    }

    #[test]
    fn only_the_computed_slots_add() {
        let mut scores = CumulativeScores::new();
        let mut q = QueryValues { values: [0.0; MAX_DETECTORS], mask: 0b101, gamma: 0.0, bandwidth: 0.0 };
        q.values[..3].copy_from_slice(&[1.0, 7.0, -2.0]);
        scores.add(&q);
        q.values[2] = 3.0;
        scores.add(&q);
        assert_eq!(scores.values()[..3], [2.0, 0.0, 3.0]);
        assert_eq!(scores.value(0), 2.0);
    }
}
