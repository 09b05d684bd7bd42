//! Alarm thresholds from successful rollouts, and the calibration file that carries them.
//!
//! Each successful calibration episode contributes its terminal (= largest) cumulative score.
//! - [`QuantileRule::Conformal`] (the paper, default): the threshold is the
//!   `ceil((M + 1)(1 - delta))`-th smallest of the `M` terminal scores; alarm when the score
//!   is `>` the threshold. For an i.i.d. successful episode, P(false alarm) <= delta. When that
//!   rank exceeds `M` (too few episodes) the threshold is `+inf`: no alarm is possible.
//! - [`QuantileRule::Reference`] (the authors' code): numpy's default linear-interpolated
//!   quantile at `1 - delta`; alarm when the score is `>=` the threshold.
//!
//! The calibration file ([`CALIBRATION_FORMAT`], TOML) checks itself: it ends with an `[end]`
//! table whose `crc32` is the CRC-32 (IEEE, as `zlib.crc32`) of every byte before the `[end]`
//! line, and it is only accepted when that matches, every threshold is finite and `>= 0`, and
//! every alarm detector of its `[stac]` settings has one. A file cut anywhere, half-written,
//! edited by hand or from the older unchecked format is refused with a message saying so; a
//! calibration that could never raise an alarm (an infinite threshold) cannot be written.
//!
//! Beside the constant threshold, [`ThresholdKind::Band`] calibrates a per-query threshold
//! curve with the same guarantee over the whole trajectory ([`band`]); the file then carries
//! one [`ThresholdBand`] per alarm detector in `[bands]`.

pub mod band;

use std::collections::BTreeMap;
use std::fmt;
use std::fs;
use std::path::Path;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::config_file::ConfigFileError;
use crate::score::Detector;
use crate::task::TaskStac;

pub use crate::quantile::reference_quantile;
pub use band::ThresholdBand;

/// The `format` string of calibration files.
pub const CALIBRATION_FORMAT: &str = "sentinel.calibration.v2";

/// The older format without the end marker: refused (it cannot be checked for completeness).
pub const CALIBRATION_FORMAT_V1: &str = "sentinel.calibration.v1";

/// The line that starts the closing `[end]` table of a calibration file.
const END_LINE: &str = "[end]\n";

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
            other => Err(ConfigFileError::invalid(
                "quantile rule",
                "quantile",
                format!("{other:?} is neither \"conformal\" nor \"reference\""),
            )
            .into()),
        }
    }
}

/// Whether a detector's threshold is one number for the whole episode or a per-query curve.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ThresholdKind {
    /// One threshold on the cumulative score (the paper's).
    #[default]
    Constant,
    /// A per-query band calibrated over the whole score trajectory ([`ThresholdBand`]).
    Band,
}

impl fmt::Display for ThresholdKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ThresholdKind::Constant => "constant",
            ThresholdKind::Band => "band",
        })
    }
}

impl FromStr for ThresholdKind {
    type Err = CalibrationError;
    fn from_str(s: &str) -> Result<Self, CalibrationError> {
        match s {
            "constant" => Ok(ThresholdKind::Constant),
            "band" => Ok(ThresholdKind::Band),
            other => Err(ConfigFileError::invalid(
                "threshold kind",
                "threshold",
                format!("{other:?} is neither \"constant\" nor \"band\""),
            )
            .into()),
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
                "{} too few for the conformal rank {rank} at delta = {}: the threshold \
                 is +inf (no alarm can be raised); use at least {} episodes or a larger delta",
                counted(self.episodes, "successful episode is", "successful episodes are"),
                self.delta,
                min_episodes(self.delta)
            )),
            _ => None,
        }
    }
}

/// `n` followed by the singular or the plural words: `1 successful episode is`, `2 successful
/// episodes are` (messages name counts that may be 1).
pub fn counted(n: usize, singular: &str, plural: &str) -> String {
    format!("{n} {}", if n == 1 { singular } else { plural })
}

/// The fewest episodes whose conformal rank is within range: `(M + 1)(1 - delta) <= M`.
pub fn min_episodes(delta: f64) -> usize {
    (1..).find(|&m| conformal_rank(m, delta) <= m).expect("delta > 0 bounds the search")
}

fn check_inputs(scores: &[f64], delta: f64) -> Result<(), CalibrationError> {
    if !(delta > 0.0 && delta < 1.0) {
        return Err(ConfigFileError::invalid("calibration", "delta", format!("{delta} is not in (0, 1)")).into());
    }
    if scores.is_empty() {
        return Err(CalibrationError::NoEpisodes);
    }
    if let Some(s) = scores.iter().find(|s| s.is_nan()) {
        return Err(
            ConfigFileError::invalid("calibration", "scores", format!("terminal score {s} is not a number")).into()
        );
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

/// A calibration file (TOML) written by `sentinel calibrate`, without its `[end]` table (which
/// [`CalibrationFile::to_toml`] adds and [`CalibrationFile::from_toml`] checks).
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
    /// Threshold per detector name: finite and `>= 0`, one for every alarm detector of `stac`.
    /// With `threshold = "band"`, each band's largest value, floored at 0 (for people; alarms use
    /// the band; loading checks that it is derived from the band).
    pub thresholds: BTreeMap<String, f64>,
    /// Constant thresholds (default) or per-query bands.
    #[serde(default, skip_serializing_if = "is_constant")]
    pub threshold: ThresholdKind,
    /// With `threshold = "band"`: the band of every detector in `thresholds`.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub bands: BTreeMap<String, ThresholdBand>,
}

fn is_constant(kind: &ThresholdKind) -> bool {
    *kind == ThresholdKind::Constant
}

/// The text from the `[end]` line on: that table and nothing else.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct EndDoc {
    end: EndTable,
}

/// The closing table of a calibration file.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct EndTable {
    /// CRC-32 of every byte before the `[end]` line, 8 lowercase hex digits.
    crc32: String,
}

/// Why a calibration could not be computed, read or written.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    /// The file cannot be read or written, is not valid TOML, or a key has an invalid value.
    #[error(transparent)]
    File(#[from] ConfigFileError),
    /// The file is cut short, still being written, corrupted or edited: its `[end]` table is
    /// missing or its checksum does not match.
    #[error(
        "{source_name}: {problem}: the file is incomplete (truncated, or still being written), corrupted or \
         edited; it is not used (re-run `sentinel calibrate` to write a complete one)"
    )]
    Incomplete {
        /// The file.
        source_name: String,
        /// What was found.
        problem: String,
    },
    /// A file of an older format that cannot be checked for completeness.
    #[error(
        "{source_name}: format {found:?} is no longer read (it carries no end marker or checksum, so a \
         truncated copy cannot be told from a complete one); re-run `sentinel calibrate` on the episodes to \
         write format {CALIBRATION_FORMAT:?}"
    )]
    OldFormat {
        /// The file.
        source_name: String,
        /// Its `format`.
        found: String,
    },
    /// No successful episode to calibrate on.
    #[error("no successful episodes to calibrate on")]
    NoEpisodes,
    /// Too few successful episodes for a band: its conformal rank is taken among half of them.
    #[error(
        "{} too few for a band threshold at delta = {delta}: its width is \
         calibrated on {calibration} of them, fewer than the conformal rank needs; use at least {needed} \
         episodes, a larger delta, or --threshold constant",
        counted(*episodes, "successful episode is", "successful episodes are")
    )]
    TooFewForBand {
        /// Successful episodes given.
        episodes: usize,
        /// Those in the calibration half.
        calibration: usize,
        /// The target false-alarm rate.
        delta: f64,
        /// The fewest episodes that work at this delta.
        needed: usize,
    },
}

/// CRC-32 (IEEE 802.3, reflected, as zlib's `crc32`) of `bytes`. Calibration files are small:
/// a bitwise loop is enough.
pub fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

/// `body` (the TOML of a calibration without its end) followed by the `[end]` table sealing it.
pub fn seal(body: &str) -> String {
    let mut text = body.to_owned();
    if !text.ends_with('\n') {
        text.push('\n');
    }
    text.push('\n');
    let crc = crc32(text.as_bytes());
    text.push_str(END_LINE);
    text.push_str(&format!("crc32 = \"{crc:08x}\"\n"));
    text
}

/// Splits `text` at its `[end]` line: the sealed body and the end table's text.
fn split_end(text: &str) -> Option<(&str, &str)> {
    let at = if text.starts_with(END_LINE) { 0 } else { text.rfind(&format!("\n{END_LINE}"))? + 1 };
    Some((&text[..at], &text[at..]))
}

impl CalibrationFile {
    /// A constant-threshold calibration of `task` with `thresholds` by detector name, the
    /// default STAC settings, the conformal rule at delta = 0.05 over 50 episodes: what a test
    /// or an example starts from (set the other fields as needed).
    pub fn constant<'a>(task: &str, thresholds: impl IntoIterator<Item = (&'a str, f64)>) -> CalibrationFile {
        CalibrationFile {
            format: CALIBRATION_FORMAT.into(),
            task: task.into(),
            delta: 0.05,
            quantile: QuantileRule::Conformal,
            episodes: 50,
            samples: None,
            seed: None,
            stac: TaskStac::default(),
            thresholds: thresholds.into_iter().map(|(d, t)| (d.to_string(), t)).collect(),
            threshold: ThresholdKind::Constant,
            bands: BTreeMap::new(),
        }
    }

    /// Reads and checks a calibration file (see [`CalibrationFile::from_toml`]).
    pub fn load(path: &Path) -> Result<Self, CalibrationError> {
        let text = fs::read_to_string(path).map_err(|cause| ConfigFileError::read(path, cause))?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// Parses and checks the text of a calibration file; `source_name` names it in errors.
    /// Refused, in this order: not TOML; an older or unknown `format`; no `[end]` table or a
    /// `crc32` that does not match the bytes before it (cut, half-written, corrupted, edited);
    /// an unknown key or a wrong type; an invalid value ([`CalibrationFile::validate`]).
    pub fn from_toml(text: &str, source_name: &str) -> Result<Self, CalibrationError> {
        let toml_err = |e: toml::de::Error| CalibrationError::from(ConfigFileError::toml(source_name, e));
        let incomplete = |problem: String| CalibrationError::Incomplete { source_name: source_name.into(), problem };
        let (body, end) = match split_end(text) {
            Some((body, end)) => (body, Some(end)),
            None => (text, None),
        };
        // The format first, so an old file is told apart from a cut one.
        let table: toml::Table = toml::from_str(body).map_err(|e| match end {
            Some(_) => toml_err(e),
            None => incomplete(format!("not complete TOML and no [end] table ({})", e.message())),
        })?;
        match table.get("format").and_then(toml::Value::as_str) {
            Some(CALIBRATION_FORMAT) => {}
            Some(CALIBRATION_FORMAT_V1) => {
                return Err(CalibrationError::OldFormat {
                    source_name: source_name.into(),
                    found: CALIBRATION_FORMAT_V1.into(),
                });
            }
            Some(other) => {
                return Err(ConfigFileError::invalid(
                    source_name,
                    "format",
                    format!("unknown format {other:?}, expected {CALIBRATION_FORMAT:?}"),
                )
                .into());
            }
            None if end.is_none() => return Err(incomplete("no `format` key and no [end] table".into())),
            None => {
                return Err(ConfigFileError::invalid(
                    source_name,
                    "format",
                    format!("missing, expected {CALIBRATION_FORMAT:?}"),
                )
                .into());
            }
        }
        let Some(end) = end else { return Err(incomplete("no [end] table".into())) };
        let EndDoc { end } =
            toml::from_str(end).map_err(|e| incomplete(format!("unreadable [end] table ({})", e.message())))?;
        let want = format!("{:08x}", crc32(body.as_bytes()));
        if end.crc32 != want {
            return Err(incomplete(format!("[end] crc32 {:?} does not match the content ({want:?})", end.crc32)));
        }
        let file: CalibrationFile = toml::from_str(body).map_err(toml_err)?;
        file.validate().map_err(|(key, problem)| ConfigFileError::invalid(source_name, key, problem))?;
        Ok(file)
    }

    /// Checks every value; the error is `(key, problem)`. Thresholds must be finite and `>= 0`
    /// (an infinite one could never raise the alarm), and every alarm detector of `stac` (but
    /// `vlm`, the VLM monitor's own) must have one.
    pub fn validate(&self) -> Result<(), (String, String)> {
        if self.format != CALIBRATION_FORMAT {
            return Err((
                "format".into(),
                format!("unknown format {:?}, expected {CALIBRATION_FORMAT:?}", self.format),
            ));
        }
        if self.task.is_empty() {
            return Err(("task".into(), "must not be empty".into()));
        }
        if !(self.delta > 0.0 && self.delta < 1.0) {
            return Err(("delta".into(), format!("{} is not in (0, 1)", self.delta)));
        }
        if self.episodes == 0 {
            return Err(("episodes".into(), "must be at least 1".into()));
        }
        if self.samples == Some(0) {
            return Err(("samples".into(), "must be at least 1".into()));
        }
        self.stac.validate_alarm()?;
        if self.thresholds.is_empty() {
            return Err(("thresholds".into(), "no detector is calibrated".into()));
        }
        for (name, value) in &self.thresholds {
            if name.parse::<Detector>().is_err() && name != crate::task::VLM_ALARM {
                return Err((format!("thresholds.{name}"), "unknown detector".into()));
            }
            if !value.is_finite() {
                return Err((
                    format!("thresholds.{name}"),
                    format!("threshold {value} is not finite (no alarm could ever be raised)"),
                ));
            }
            if *value < 0.0 {
                return Err((
                    format!("thresholds.{name}"),
                    format!("threshold {value} is negative (cumulative scores are >= 0)"),
                ));
            }
        }
        if let Some(missing) =
            self.stac.alarm.iter().find(|d| *d != crate::task::VLM_ALARM && !self.thresholds.contains_key(*d))
        {
            return Err((
                format!("thresholds.{missing}"),
                "missing: it is one of the alarm detectors (stac.alarm)".into(),
            ));
        }
        match self.threshold {
            ThresholdKind::Constant => {
                if let Some(name) = self.bands.keys().next() {
                    return Err((format!("bands.{name}"), "bands need `threshold = \"band\"`".into()));
                }
            }
            ThresholdKind::Band => {
                if self.quantile != QuantileRule::Conformal {
                    return Err(("quantile".into(), "a band threshold is conformal only".into()));
                }
                if let Some(name) = self.thresholds.keys().find(|d| !self.bands.contains_key(*d)) {
                    return Err((format!("bands.{name}"), "missing: every calibrated detector needs a band".into()));
                }
                for (name, band) in &self.bands {
                    let Some(&stored) = self.thresholds.get(name) else {
                        return Err((format!("bands.{name}"), "a band of a detector without a threshold".into()));
                    };
                    band.validate().map_err(|(key, problem)| (format!("bands.{name}.{key}"), problem))?;
                    // The constant beside a band is derived from it (its largest value), so the
                    // two can never disagree in a file this accepts.
                    let derived = band.max().max(0.0);
                    if (stored - derived).abs() > 1e-9 * derived.abs().max(1.0) {
                        return Err((
                            format!("thresholds.{name}"),
                            format!(
                                "{stored} is not its band's largest value {derived} (a band file's threshold is derived from the band)"
                            ),
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// The constant threshold of a detector (with bands: the band's largest value), if calibrated.
    pub fn threshold(&self, detector: &str) -> Option<f64> {
        self.thresholds.get(detector).copied()
    }

    /// The threshold of a detector at query `query` (0-based): its band there, or the constant.
    pub fn threshold_at(&self, detector: &str, query: usize) -> Option<f64> {
        match self.bands.get(detector) {
            Some(band) => Some(band.at(query)),
            None => self.threshold(detector),
        }
    }

    /// Whether `score`, the cumulative score of `detector` at query `query`, raises the alarm
    /// (`false` for an uncalibrated detector).
    pub fn alarm(&self, detector: &str, query: usize, score: f64) -> bool {
        self.threshold_at(detector, query).is_some_and(|t| self.quantile.alarm(score, t))
    }

    /// The first query at which `detector`'s cumulative scores (query by query) raise the
    /// alarm, if any.
    pub fn first_alarm(&self, detector: &str, scores: &[f64]) -> Option<usize> {
        scores.iter().enumerate().position(|(q, &score)| self.alarm(detector, q, score))
    }

    /// The complete TOML text of this file, `[end]` table included (see [`seal`]).
    pub fn to_toml(&self) -> String {
        seal(&toml::to_string(self).expect("a calibration file always serialises"))
    }

    /// Checks the values ([`CalibrationFile::validate`]), then writes the file atomically: to
    /// a temporary sibling (`<name>.partial-<pid>`, which the daemon does not read), flushed to
    /// disk, then renamed over `path`.
    pub fn save(&self, path: &Path) -> Result<(), CalibrationError> {
        self.validate().map_err(|(key, problem)| ConfigFileError::invalid(path.display().to_string(), key, problem))?;
        let io_err = |cause| CalibrationError::from(ConfigFileError::write(path, cause));
        let mut tmp_name = path.file_name().unwrap_or_default().to_os_string();
        tmp_name.push(format!(".partial-{}", std::process::id()));
        let tmp = path.with_file_name(tmp_name);
        let written = (|| {
            use std::io::Write;
            let mut f = fs::File::create(&tmp)?;
            f.write_all(self.to_toml().as_bytes())?;
            f.sync_all()
        })();
        if let Err(e) = written.and_then(|()| fs::rename(&tmp, path)) {
            let _ = fs::remove_file(&tmp);
            return Err(io_err(e));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_band_files_constant_is_derived_from_its_band() {
        let trajectories: Vec<Vec<f64>> =
            (0..40).map(|i| vec![0.0, 1.0 + f64::from(i % 7), 2.0 + f64::from(i % 5)]).collect();
        let refs: Vec<&[f64]> = trajectories.iter().map(Vec::as_slice).collect();
        let band = ThresholdBand::fit(&refs, 0.05).unwrap();
        let mut cal = CalibrationFile::constant("t", [("stac_mmd", band.max().max(0.0))]);
        cal.stac.alarm = vec!["stac_mmd".into()];
        cal.threshold = ThresholdKind::Band;
        cal.bands.insert("stac_mmd".into(), band.clone());
        let back = CalibrationFile::from_toml(&cal.to_toml(), "band.toml").unwrap();
        assert_eq!(back.threshold("stac_mmd"), Some(band.max().max(0.0)));
        // A constant that disagrees with the band is refused, naming the key.
        cal.thresholds.insert("stac_mmd".into(), 1.5 * band.max() + 1.0);
        match CalibrationFile::from_toml(&cal.to_toml(), "band.toml") {
            Err(CalibrationError::File(ConfigFileError::Invalid { key, problem, .. })) => {
                assert_eq!(key, "thresholds.stac_mmd");
                assert!(problem.contains("largest value"), "{problem}");
            }
            other => panic!("expected an Invalid error, got {other:?}"),
        }
    }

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
        assert!(t.too_few_episodes().unwrap().starts_with("5 successful episodes are too few"));
        let one = conformal_threshold(&scores[..1], 0.05);
        let text = one.too_few_episodes().unwrap();
        assert!(text.starts_with("1 successful episode is too few for the conformal rank 2"), "{text}");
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

    fn sample_file() -> CalibrationFile {
        CalibrationFile::constant("pusht", [("stac_mmd", 0.4364), ("temporal_min", 1.5)])
    }

    #[test]
    fn crc32_is_zlibs() {
        // zlib.crc32(b"123456789") = 0xcbf43926 (the CRC-32 check value); zlib.crc32(b"") = 0.
        assert_eq!(crc32(b"123456789"), 0xcbf4_3926);
        assert_eq!(crc32(b""), 0);
    }

    #[test]
    fn file_round_trips_and_bad_values_name_the_key() {
        let file = sample_file();
        let text = file.to_toml();
        assert!(text.ends_with("\"\n") && text.contains("\n[end]\ncrc32 = \""), "{text}");
        assert_eq!(CalibrationFile::from_toml(&text, "c.toml").unwrap(), file);
        let bad = |f: CalibrationFile, needle: &str| {
            // Sealed properly, so the value check (not the checksum) refuses it.
            let text = seal(&toml::to_string(&f).unwrap());
            let e = CalibrationFile::from_toml(&text, "c.toml").unwrap_err().to_string();
            assert!(e.contains(needle) && e.contains("c.toml"), "{needle}: {e}");
            assert!(f.save(&std::env::temp_dir().join("never-written.toml")).is_err(), "{needle}: saved");
        };
        bad(CalibrationFile { delta: 1.5, ..sample_file() }, "`delta`");
        for value in [f64::INFINITY, f64::NEG_INFINITY, f64::NAN] {
            let mut f = sample_file();
            f.thresholds.insert("stac_mmd".into(), value);
            bad(f, "`thresholds.stac_mmd`: threshold");
        }
        let mut f = sample_file();
        f.thresholds.insert("temporal_min".into(), -0.5);
        bad(f, "negative");
        let mut f = sample_file();
        f.thresholds.remove("stac_mmd");
        bad(f, "`thresholds.stac_mmd`: missing");
        let mut f = sample_file();
        f.thresholds.insert("temporal_max".into(), 1.0);
        bad(f, "temporal_max");
        bad(CalibrationFile { thresholds: BTreeMap::new(), ..sample_file() }, "`thresholds`");
        bad(CalibrationFile { episodes: 0, ..sample_file() }, "`episodes`");
    }

    #[test]
    fn no_cut_edited_or_old_file_is_accepted() {
        let text = sample_file().to_toml();
        // Cut at every byte (so at every line boundary too): never accepted (only the final
        // newline may go: nothing of the content is lost then).
        assert!(CalibrationFile::from_toml(&text[..text.len() - 1], "c.toml").is_ok());
        for cut in 0..text.len() - 1 {
            let e = CalibrationFile::from_toml(&text[..cut], "c.toml").unwrap_err();
            assert!(
                matches!(e, CalibrationError::Incomplete { .. } | CalibrationError::File(ConfigFileError::Toml { .. })),
                "cut at {cut}: {e}"
            );
        }
        // Every line left out (a half-written copy, a lost line): refused.
        let lines: Vec<&str> = text.split_inclusive('\n').collect();
        for skip in 0..lines.len() {
            let t: String = lines.iter().enumerate().filter(|(i, _)| *i != skip).map(|(_, l)| *l).collect();
            assert!(CalibrationFile::from_toml(&t, "c.toml").is_err(), "line {skip} left out:\n{t}");
        }
        // An edit without re-sealing.
        let e = CalibrationFile::from_toml(&text.replace("0.4364", "0.5"), "c.toml").unwrap_err().to_string();
        assert!(e.contains("crc32") && e.contains("sentinel calibrate"), "{e}");
        // Something after the end table.
        assert!(CalibrationFile::from_toml(&format!("{text}extra = 1\n"), "c.toml").is_err());
        // The old format, complete or not: refused, saying what to do.
        let v1 = "format = \"sentinel.calibration.v1\"\ntask = \"pusht\"\ndelta = 0.05\nquantile = \"conformal\"\n\
                  episodes = 50\n[stac]\nalarm = [\"stac_mmd\"]\n[thresholds]\nstac_mmd = 1.5\n";
        let e = CalibrationFile::from_toml(v1, "old.toml").unwrap_err().to_string();
        assert!(e.contains("sentinel.calibration.v1") && e.contains("re-run `sentinel calibrate`"), "{e}");
    }

    #[test]
    fn save_is_atomic_and_leaves_no_partial() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cal.toml");
        sample_file().save(&path).unwrap();
        assert_eq!(CalibrationFile::load(&path).unwrap(), sample_file());
        let names: Vec<_> = fs::read_dir(dir.path()).unwrap().flatten().map(|e| e.file_name()).collect();
        assert_eq!(names, vec![std::ffi::OsString::from("cal.toml")]);
    }
}
