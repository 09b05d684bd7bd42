//! A time-varying threshold: a band over the whole cumulative-score trajectory, with the same
//! false-alarm guarantee as the constant threshold (a functional split-conformal construction,
//! as FAIL-Detect uses; derived in docs/offline-tools.md, "Band thresholds").
//!
//! The successful calibration episodes are split, by position, into a fit half (even
//! positions) and a calibration half (odd positions). From the fit half: the mean `m_t` and
//! the standard deviation `s_t` of the cumulative score at each query `t` (an episode that
//! ended earlier keeps its terminal score), the deviation floored at [`SCALE_FLOOR`] times its
//! largest value. Each calibration episode `i` gives one number, its largest normalised
//! excursion `e_i = max_t (eta_{i,t} - m_t) / s_t`. The width `c` is the split-conformal
//! rank-`ceil((M2 + 1)(1 - delta))` value of the `M2` excursions, and the threshold at query
//! `t` is `m_t + c s_t` (past the fit episodes' longest, the last value holds). A new
//! successful episode exchangeable with the calibration half crosses the band somewhere with
//! probability `P(e_new > c) <= delta`, because `m` and `s` do not depend on the calibration
//! half.

use serde::{Deserialize, Serialize};

use super::{CalibrationError, conformal_rank, min_episodes};

/// The deviation floor, as a fraction of the largest per-query deviation of the fit half:
/// early queries, where every fit episode agrees, would otherwise divide by ~0.
pub const SCALE_FLOOR: f64 = 0.1;

/// A per-query threshold curve `mean[t] + width * scale[t]` (the last entry holds after the
/// end), calibrated by [`ThresholdBand::fit`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThresholdBand {
    /// The fit half's mean cumulative score per query.
    pub mean: Vec<f64>,
    /// The fit half's (floored) standard deviation per query.
    pub scale: Vec<f64>,
    /// The conformal multiple of `scale`.
    pub width: f64,
    /// Episodes in the fit half.
    pub fit_episodes: usize,
    /// Episodes in the calibration half (the conformal rank is taken among them).
    pub calibration_episodes: usize,
}

impl ThresholdBand {
    /// Fits the band on the cumulative-score trajectories of `M` successful episodes (each
    /// query by query, at least one query) for a false-alarm rate `delta`.
    pub fn fit(trajectories: &[&[f64]], delta: f64) -> Result<ThresholdBand, CalibrationError> {
        if !(delta > 0.0 && delta < 1.0) {
            return Err(invalid("delta", format!("{delta} is not in (0, 1)")));
        }
        if trajectories.is_empty() {
            return Err(CalibrationError::NoEpisodes);
        }
        if let Some(i) = trajectories.iter().position(|t| t.is_empty()) {
            return Err(invalid("scores", format!("episode {i} has no queries")));
        }
        if trajectories.iter().any(|t| t.iter().any(|v| !v.is_finite())) {
            return Err(invalid("scores", "a cumulative score is not finite".into()));
        }
        let fit: Vec<&[f64]> = trajectories.iter().step_by(2).copied().collect();
        let calibration: Vec<&[f64]> = trajectories.iter().skip(1).step_by(2).copied().collect();
        let rank = conformal_rank(calibration.len(), delta);
        if rank > calibration.len() || rank == 0 {
            return Err(CalibrationError::TooFewForBand {
                episodes: trajectories.len(),
                calibration: calibration.len(),
                delta,
                needed: 2 * min_episodes(delta),
            });
        }
        let longest = fit.iter().map(|t| t.len()).max().expect("fit half is not empty");
        let n = fit.len() as f64;
        let at = |t: &[f64], q: usize| t[q.min(t.len() - 1)];
        let mean: Vec<f64> = (0..longest).map(|q| fit.iter().map(|t| at(t, q)).sum::<f64>() / n).collect();
        let mut scale: Vec<f64> =
            (0..longest).map(|q| (fit.iter().map(|t| (at(t, q) - mean[q]).powi(2)).sum::<f64>() / n).sqrt()).collect();
        let largest = scale.iter().copied().fold(0.0, f64::max);
        // All fit episodes identical: any positive floor keeps the excursions finite.
        let floor = if largest > 0.0 { SCALE_FLOOR * largest } else { f64::MIN_POSITIVE.sqrt() };
        scale.iter_mut().for_each(|s| *s = s.max(floor));
        let mut band =
            ThresholdBand { mean, scale, width: 0.0, fit_episodes: fit.len(), calibration_episodes: calibration.len() };
        let mut excursions: Vec<f64> = calibration.iter().map(|t| band.excursion(t)).collect();
        excursions.sort_by(f64::total_cmp);
        band.width = excursions[rank - 1];
        Ok(band)
    }

    /// The largest normalised excursion `max_t (eta_t - mean_t) / scale_t` of a trajectory.
    pub fn excursion(&self, trajectory: &[f64]) -> f64 {
        trajectory
            .iter()
            .enumerate()
            .map(|(q, &eta)| {
                let i = q.min(self.mean.len() - 1);
                (eta - self.mean[i]) / self.scale[i]
            })
            .fold(f64::NEG_INFINITY, f64::max)
    }

    /// The threshold at query `query` (0-based).
    pub fn at(&self, query: usize) -> f64 {
        let i = query.min(self.mean.len() - 1);
        self.mean[i] + self.width * self.scale[i]
    }

    /// The band's largest threshold (over its queries; it holds its last value after them).
    pub fn max(&self) -> f64 {
        (0..self.mean.len()).map(|q| self.at(q)).fold(f64::NEG_INFINITY, f64::max)
    }

    /// Whether `score`, the cumulative score at `query`, raises the alarm (strictly above).
    pub fn alarm(&self, query: usize, score: f64) -> bool {
        score > self.at(query)
    }

    /// Checks the values; the error is `(key, problem)` with keys relative to the band.
    pub fn validate(&self) -> Result<(), (String, String)> {
        if self.mean.is_empty() || self.mean.len() != self.scale.len() {
            return Err((
                "mean".into(),
                format!("{} means and {} scales: both non-empty and equal", self.mean.len(), self.scale.len()),
            ));
        }
        if let Some(m) = self.mean.iter().find(|m| !m.is_finite()) {
            return Err(("mean".into(), format!("{m} is not finite")));
        }
        if let Some(s) = self.scale.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
            return Err(("scale".into(), format!("{s} is not finite and > 0")));
        }
        if !self.width.is_finite() {
            return Err(("width".into(), format!("{} is not finite (no alarm could ever be raised)", self.width)));
        }
        if self.fit_episodes == 0 || self.calibration_episodes == 0 {
            return Err(("fit_episodes".into(), "both halves need at least one episode".into()));
        }
        Ok(())
    }
}

fn invalid(key: &str, problem: String) -> CalibrationError {
    crate::config_file::ConfigFileError::invalid("calibration", key, problem).into()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn band_of_hand_computed_trajectories() {
        // Fit half (positions 0, 2): [0, 1, 2] and [0, 3] (held at 3 after its end).
        // mean = [0, 2, 2.5], std = [0, 1, 0.5] -> floored at 0.1: [0.1, 1, 0.5].
        // Calibration half (positions 1, 3): excursions max((0-0)/0.1, (2-2)/1, (4-2.5)/0.5) = 3
        // and max(0, (1-2)/1) = 0; M2 = 2 at delta = 0.4: rank ceil(3 * 0.6) = 2 -> width 3.
        let t: [&[f64]; 4] = [&[0.0, 1.0, 2.0], &[0.0, 2.0, 4.0], &[0.0, 3.0], &[0.0, 1.0]];
        let band = ThresholdBand::fit(&t, 0.4).unwrap();
        assert_eq!(band.mean, vec![0.0, 2.0, 2.5]);
        assert_eq!(band.scale, vec![0.1, 1.0, 0.5]);
        assert_eq!((band.width, band.fit_episodes, band.calibration_episodes), (3.0, 2, 2));
        assert_eq!((band.at(0), band.at(1), band.at(2), band.at(99)), (0.30000000000000004, 5.0, 4.0, 4.0));
        assert!(band.alarm(2, 4.01) && !band.alarm(2, 4.0));
        band.validate().unwrap();
    }

    #[test]
    fn too_few_episodes_and_bad_scores_are_refused() {
        let t: Vec<Vec<f64>> = (0..20).map(|i| vec![0.0, i as f64]).collect();
        let refs: Vec<&[f64]> = t.iter().map(Vec::as_slice).collect();
        let err = ThresholdBand::fit(&refs, 0.05).unwrap_err();
        assert!(err.to_string().contains("at least 38"), "{err}");
        assert!(err.to_string().starts_with("20 successful episodes are too few"), "{err}");
        let err = ThresholdBand::fit(&[&[0.0, 1.0]], 0.05).unwrap_err().to_string();
        assert!(err.starts_with("1 successful episode is too few for a band threshold"), "{err}");
        assert!(ThresholdBand::fit(&[&[0.0, f64::NAN]], 0.5).is_err());
        assert!(ThresholdBand::fit(&[&[]], 0.5).is_err());
        assert!(ThresholdBand::fit(&[], 0.5).is_err());
    }
}
