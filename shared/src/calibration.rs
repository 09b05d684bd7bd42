//! Alarm thresholds from successful rollouts, and the calibration file that carries them.
//!
//! Each successful calibration episode contributes its terminal (= largest) cumulative score.
//! - [`QuantileRule::Conformal`] (the paper, default): the threshold is the
//!   `ceil((M + 1)(1 - delta))`-th smallest of the `M` terminal scores; alarm when the score
//!   is `>` the threshold. For an i.i.d. successful episode, P(false alarm) <= delta. When that
//!   rank exceeds `M` (too few episodes) the threshold is `+inf`: no alarm is possible.
//! - [`QuantileRule::Reference`] (the authors' code): numpy's default linear-interpolated
//!   quantile at `1 - delta`; alarm when the score is `>=` the threshold.

use std::collections::BTreeMap;
use std::fmt;
use std::fs;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::score::Detector;
use crate::task::TaskStac;

/// The `format` string of calibration files.
pub const CALIBRATION_FORMAT: &str = "sentinel.calibration.v1";

/// How the threshold is taken from the terminal scores.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum QuantileRule {
    /// Split-conformal rank `ceil((M + 1)(1 - delta))`, alarm on `>`.
    #[default]
    Conformal,
    /// numpy's linear quantile at `1 - delta`, alarm on `>=`.
    Reference,
}

impl QuantileRule {
    /// Whether a cumulative score raises the alarm against a threshold.
    pub fn alarm(&self, score: f64, threshold: f64) -> bool {
        match self {
            QuantileRule::Conformal => score > threshold,
            QuantileRule::Reference => score >= threshold,
        }
    }

    /// The threshold of this rule for the terminal scores of `M` successful episodes.
    pub fn threshold(&self, scores: &[f64], delta: f64) -> Result<Threshold, CalibrationError> {
        check_inputs(scores, delta)?;
        match self {
            QuantileRule::Conformal => Ok(conformal_threshold(scores, delta)),
            QuantileRule::Reference => Ok(Threshold {
                value: reference_quantile(scores, 1.0 - delta),
                rank: None,
                episodes: scores.len(),
                delta,
            }),
        }
    }
}

impl fmt::Display for QuantileRule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            QuantileRule::Conformal => "conformal",
            QuantileRule::Reference => "reference",
        })
    }
}

impl FromStr for QuantileRule {
    type Err = CalibrationError;
    fn from_str(s: &str) -> Result<Self, CalibrationError> {
        match s {
            "conformal" => Ok(QuantileRule::Conformal),
            "reference" => Ok(QuantileRule::Reference),
            other => Err(CalibrationError::Invalid {
                source_name: "quantile rule".into(),
                key: "quantile".into(),
                problem: format!("{other:?} is neither \"conformal\" nor \"reference\""),
            }),
        }
    }
}

/// A threshold and how it was obtained.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Threshold {
    /// The threshold (`+inf` when the conformal rank exceeds `M`).
    pub value: f64,
    /// The conformal rank `ceil((M + 1)(1 - delta))` (1-based), for the conformal rule.
    pub rank: Option<usize>,
    /// Number of terminal scores `M`.
    pub episodes: usize,
    /// The delta it was computed for.
    pub delta: f64,
}

impl Threshold {
    /// Why the threshold is infinite, in plain words, when it is.
    pub fn too_few_episodes(&self) -> Option<String> {
        match self.rank {
            Some(rank) if rank > self.episodes => Some(format!(
                "{} successful episodes are too few for the conformal rank {rank} at delta = {}: the threshold \
                 is +inf (no alarm can be raised); use at least {} episodes or a larger delta",
                self.episodes,
                self.delta,
                min_episodes(self.delta)
            )),
            _ => None,
        }
    }
}

/// The fewest episodes whose conformal rank is within range: `(M + 1)(1 - delta) <= M`.
pub fn min_episodes(delta: f64) -> usize {
    (1..).find(|&m| conformal_rank(m, delta) <= m).expect("delta > 0 bounds the search")
}

fn check_inputs(scores: &[f64], delta: f64) -> Result<(), CalibrationError> {
    if !(delta > 0.0 && delta < 1.0) {
        return Err(CalibrationError::Invalid {
            source_name: "calibration".into(),
            key: "delta".into(),
            problem: format!("{delta} is not in (0, 1)"),
        });
    }
    if scores.is_empty() {
        return Err(CalibrationError::NoEpisodes);
    }
    if let Some(s) = scores.iter().find(|s| s.is_nan()) {
        return Err(CalibrationError::Invalid {
            source_name: "calibration".into(),
            key: "scores".into(),
            problem: format!("terminal score {s} is not a number"),
        });
    }
    Ok(())
}

/// The conformal rank `ceil((M + 1)(1 - delta))`, 1-based. Products within 1e-9 of an
/// integer count as that integer, so decimal deltas such as 0.05 give the exact rank
/// (`20 * 0.95` is 19, not 19.000000000000004 rounded up).
pub fn conformal_rank(episodes: usize, delta: f64) -> usize {
    let x = (episodes as f64 + 1.0) * (1.0 - delta);
    let nearest = x.round();
    if (x - nearest).abs() <= 1e-9 * x.max(1.0) { nearest as usize } else { x.ceil() as usize }
}

/// The split-conformal threshold: the rank-th smallest terminal score, `+inf` past `M`.
pub fn conformal_threshold(scores: &[f64], delta: f64) -> Threshold {
    let rank = conformal_rank(scores.len(), delta);
    let value = if rank > scores.len() || rank == 0 {
        if rank == 0 { f64::NEG_INFINITY } else { f64::INFINITY }
    } else {
        let mut sorted = scores.to_vec();
        sorted.sort_by(f64::total_cmp);
        sorted[rank - 1]
    };
    Threshold { value, rank: Some(rank), episodes: scores.len(), delta }
}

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

/// A calibration file (TOML) written by `sentinel calibrate`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFile {
    /// Always [`CALIBRATION_FORMAT`].
    pub format: String,
    /// Task name.
    pub task: String,
    /// Target false-alarm rate.
    pub delta: f64,
    /// Quantile rule (and so the alarm comparison).
    pub quantile: QuantileRule,
    /// Successful episodes used.
    pub episodes: usize,
    /// Number of samples per query the scores were computed from, when sub-sampled.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub samples: Option<usize>,
    /// Seed of the sub-sampling, when sub-sampled.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// The STAC settings the scores were computed with.
    pub stac: TaskStac,
    /// Threshold per detector name (`inf` when too few episodes for the conformal rank).
    pub thresholds: BTreeMap<String, f64>,
}

/// Why a calibration could not be computed, read or written.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    /// The file cannot be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// Not valid TOML, an unknown key, or a value of the wrong type.
    #[error("{source_name}: {message}")]
    Toml { source_name: String, message: String },
    /// A key with an invalid value.
    #[error("{source_name}: key `{key}`: {problem}")]
    Invalid { source_name: String, key: String, problem: String },
    /// No successful episode to calibrate on.
    #[error("no successful episodes to calibrate on")]
    NoEpisodes,
}

impl CalibrationFile {
    /// Reads and validates a calibration file.
    pub fn load(path: &Path) -> Result<Self, CalibrationError> {
        let text =
            fs::read_to_string(path).map_err(|source| CalibrationError::Io { path: path.to_path_buf(), source })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// Parses and validates TOML text; `source_name` names it in errors.
    pub fn from_toml(text: &str, source_name: &str) -> Result<Self, CalibrationError> {
        let file: CalibrationFile = toml::from_str(text)
            .map_err(|e| CalibrationError::Toml { source_name: source_name.into(), message: e.to_string() })?;
        file.validate().map_err(|(key, problem)| CalibrationError::Invalid {
            source_name: source_name.into(),
            key,
            problem,
        })?;
        Ok(file)
    }

    /// Checks every value; the error is `(key, problem)`.
    pub fn validate(&self) -> Result<(), (String, String)> {
        if self.format != CALIBRATION_FORMAT {
            return Err((
                "format".into(),
                format!("unknown format {:?}, expected {CALIBRATION_FORMAT:?}", self.format),
            ));
        }
        if !(self.delta > 0.0 && self.delta < 1.0) {
            return Err(("delta".into(), format!("{} is not in (0, 1)", self.delta)));
        }
        if self.samples == Some(0) {
            return Err(("samples".into(), "must be at least 1".into()));
        }
        self.stac.validate_alarm()?;
        for (name, value) in &self.thresholds {
            if name.parse::<Detector>().is_err() && name != crate::task::VLM_ALARM {
                return Err((format!("thresholds.{name}"), "unknown detector".into()));
            }
            if value.is_nan() {
                return Err((format!("thresholds.{name}"), "threshold is not a number".into()));
            }
        }
        Ok(())
    }

    /// The threshold of a detector, if calibrated.
    pub fn threshold(&self, detector: &str) -> Option<f64> {
        self.thresholds.get(detector).copied()
    }

    /// Whether `score` of `detector` raises the alarm (`false` for an uncalibrated detector).
    pub fn alarm(&self, detector: &str, score: f64) -> bool {
        self.threshold(detector).is_some_and(|t| self.quantile.alarm(score, t))
    }

    /// The TOML text of this file.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a calibration file always serialises")
    }

    /// Writes the file (through a temporary sibling, then a rename).
    pub fn save(&self, path: &Path) -> Result<(), CalibrationError> {
        let io_err = |source| CalibrationError::Io { path: path.to_path_buf(), source };
        let mut tmp_name = path.file_name().unwrap_or_default().to_os_string();
        tmp_name.push(format!(".partial-{}", std::process::id()));
        let tmp = path.with_file_name(tmp_name);
        fs::write(&tmp, self.to_toml()).map_err(io_err)?;
        fs::rename(&tmp, path).map_err(io_err)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conformal_rank_by_hand() {
        assert_eq!(conformal_rank(50, 0.05), 49); // 51 * 0.95 = 48.45
        assert_eq!(conformal_rank(19, 0.05), 19); // 20 * 0.95 = 19 exactly
        assert_eq!(conformal_rank(99, 0.01), 99);
        assert_eq!(conformal_rank(10, 0.05), 11); // 11 * 0.95 = 10.45 > 10: too few
        assert_eq!(conformal_rank(10, 0.1), 10); // 9.9
        assert_eq!(min_episodes(0.05), 19);
        assert_eq!(min_episodes(0.1), 9);
    }

    #[test]
    fn conformal_threshold_picks_the_rank() {
        let scores: Vec<f64> = (1..=20).rev().map(f64::from).collect();
        let t = conformal_threshold(&scores, 0.1); // rank ceil(21 * 0.9) = 19
        assert_eq!((t.value, t.rank), (19.0, Some(19)));
        assert!(t.too_few_episodes().is_none());
        let t = conformal_threshold(&scores[..5], 0.05); // rank ceil(6 * 0.95) = 6 > 5
        assert_eq!(t.value, f64::INFINITY);
        assert!(t.too_few_episodes().unwrap().contains("+inf"));
        assert!(!QuantileRule::Conformal.alarm(1e300, t.value));
        assert!(!QuantileRule::Conformal.alarm(19.0, 19.0));
        assert!(QuantileRule::Reference.alarm(19.0, 19.0));
    }

    #[test]
    fn reference_quantile_is_numpys_linear() {
        // np.quantile([1, 2, 3, 4], 0.95) = 3.85; np.quantile([5, 1, 3], 0.5) = 3.
        assert!((reference_quantile(&[4.0, 1.0, 3.0, 2.0], 0.95) - 3.85).abs() < 1e-12);
        assert_eq!(reference_quantile(&[5.0, 1.0, 3.0], 0.5), 3.0);
        assert_eq!(reference_quantile(&[7.0], 0.95), 7.0);
        // np.quantile(np.arange(1, 51), 0.95) = 47.55
        let s: Vec<f64> = (1..=50).map(f64::from).collect();
        assert!((reference_quantile(&s, 0.95) - 47.55).abs() < 1e-9);
    }

    #[test]
    fn file_round_trips_with_infinite_thresholds() {
        let file = CalibrationFile {
            format: CALIBRATION_FORMAT.into(),
            task: "pusht".into(),
            delta: 0.05,
            quantile: QuantileRule::Conformal,
            episodes: 5,
            samples: None,
            seed: None,
            stac: TaskStac::default(),
            thresholds: [("stac_mmd".to_string(), f64::INFINITY), ("temporal_min".to_string(), 1.5)]
                .into_iter()
                .collect(),
        };
        let text = file.to_toml();
        assert!(text.contains("inf"), "{text}");
        assert_eq!(CalibrationFile::from_toml(&text, "c.toml").unwrap(), file);
        let bad = text.replace("delta = 0.05", "delta = 1.5");
        assert!(CalibrationFile::from_toml(&bad, "c.toml").unwrap_err().to_string().contains("`delta`"));
        let bad = text.replace("temporal_min", "temporal_max");
        assert!(CalibrationFile::from_toml(&bad, "c.toml").unwrap_err().to_string().contains("temporal_max"));
    }
}
