//! Calibration and evaluation of recorded rollouts with the core library (the same code
//! `sentinel calibrate` / `sentinel evaluate` run, so the offline tools give the same table).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use sentinel_core::calibration::{
    CALIBRATION_FORMAT, CalibrationError, CalibrationFile, QuantileRule, ThresholdBand, ThresholdKind,
};
use sentinel_core::episode::Episode;
use sentinel_core::metrics::{DetectionMetrics, EpisodeOutcome};
use sentinel_core::score::{Detector, EpisodeScorer, EpisodeScores, ScoreOptions};
use sentinel_core::task::TaskStac;
use sentinel_core::vlm::VlmRecord;

use crate::daemon::TASK;

/// One recorded, scored episode.
pub struct ScoredEpisode {
    /// Its folder.
    pub path: PathBuf,
    /// The split it belongs to.
    pub split: String,
    /// The success label.
    pub success: bool,
    /// Seconds per query (k / rate).
    pub query_s: f64,
    /// Offline scores.
    pub scores: EpisodeScores,
    /// The daemon's recorded VLM answers (`vlm.json`), when a VLM monitor watched it.
    pub vlm: Option<VlmRecord>,
}

/// The STAC settings of the pusher task (as given to the daemon).
pub fn task_stac() -> TaskStac {
    TaskStac { alarm: vec!["stac_mmd".into()], ..TaskStac::default() }
}

/// Loads and scores `dirs` (labelled episodes) with `stac`.
pub fn score(dirs: &[(String, PathBuf)], stac: &TaskStac) -> Result<Vec<ScoredEpisode>> {
    let options = ScoreOptions { settings: stac.settings(), mask: stac.mask.clone(), samples: None, seed: 0 };
    let mut scorer = EpisodeScorer::new();
    let mut out = Vec::with_capacity(dirs.len());
    for (split, dir) in dirs {
        let ep = Episode::load(dir).with_context(|| format!("loading {}", dir.display()))?;
        let Some(success) = ep.meta.success else { bail!("{} has no success label", dir.display()) };
        let scores = scorer.score(&ep, &options).with_context(|| format!("scoring {}", dir.display()))?;
        let vlm = VlmRecord::load(dir).with_context(|| format!("reading the VLM answers of {}", dir.display()))?;
        out.push(ScoredEpisode {
            path: dir.clone(),
            split: split.clone(),
            success,
            query_s: ep.meta.query_seconds(1) - ep.meta.query_seconds(0),
            scores,
            vlm,
        });
    }
    Ok(out)
}

/// Thresholds from the successful calibration episodes (the paper's conformal rule). Without
/// any, every threshold is infinite (no alarm can be raised), as for too few episodes.
pub fn calibrate(episodes: &[ScoredEpisode], delta: f64, stac: &TaskStac) -> Result<CalibrationFile> {
    let ok: Vec<&ScoredEpisode> = episodes.iter().filter(|e| e.success).collect();
    let mut thresholds = BTreeMap::new();
    if ok.is_empty() {
        for det in detectors() {
            thresholds.insert(det.to_string(), f64::INFINITY);
        }
    }
    for det in ok.first().map(|e| e.scores.scores.keys().collect::<Vec<_>>()).unwrap_or_default() {
        let terminal: Vec<f64> = ok.iter().map(|e| e.scores.terminal(det).unwrap_or(0.0)).collect();
        let t = QuantileRule::Conformal.threshold(&terminal, delta)?;
        thresholds.insert(det.to_string(), t.value);
    }
    Ok(CalibrationFile {
        format: CALIBRATION_FORMAT.into(),
        task: TASK.into(),
        delta,
        quantile: QuantileRule::Conformal,
        episodes: ok.len(),
        samples: None,
        seed: None,
        stac: stac.clone(),
        thresholds,
        threshold: Default::default(),
        bands: Default::default(),
    })
}

/// Band thresholds (`sentinel calibrate --threshold band`, docs/offline-tools.md) from the same
/// successful calibration episodes as [`calibrate`]; `None` when they are too few for a band
/// (its conformal rank is taken among half of them).
pub fn calibrate_band(episodes: &[ScoredEpisode], delta: f64, stac: &TaskStac) -> Result<Option<CalibrationFile>> {
    let ok: Vec<&ScoredEpisode> = episodes.iter().filter(|e| e.success).collect();
    let mut cal = calibrate(episodes, delta, stac)?;
    let mut bands = BTreeMap::new();
    for (name, threshold) in cal.thresholds.iter_mut() {
        let det: Detector = name.parse()?;
        let trajectories: Vec<&[f64]> =
            ok.iter().map(|e| e.scores.scores.get(&det).map_or(&[][..], Vec::as_slice)).collect();
        let band = match ThresholdBand::fit(&trajectories, delta) {
            Ok(band) => band,
            Err(CalibrationError::TooFewForBand { .. } | CalibrationError::NoEpisodes) => return Ok(None),
            Err(e) => return Err(e.into()),
        };
        *threshold = band.max().max(0.0);
        bands.insert(name.clone(), band);
    }
    cal.threshold = ThresholdKind::Band;
    cal.bands = bands;
    Ok(Some(cal))
}

/// The AUROC of `det`'s terminal cumulative score over `episodes` (failure positive; `None`
/// without both outcomes).
pub fn auroc<'a>(episodes: impl IntoIterator<Item = &'a ScoredEpisode>, det: &Detector) -> Option<f64> {
    sentinel_core::metrics::auroc(
        episodes.into_iter().filter_map(|e| Some((e.success, e.scores.terminal(det)?))).collect::<Vec<_>>(),
    )
}

/// The first alarm time (s) of `det` in `e`, if any.
pub fn first_alarm_s(e: &ScoredEpisode, det: &Detector, cal: &CalibrationFile) -> Option<f64> {
    cal.first_alarm(&det.to_string(), e.scores.scores.get(det)?).map(|q| q as f64 * e.query_s)
}

/// Metrics of `det` over the episodes `filter` keeps.
pub fn metrics<'a>(
    episodes: impl IntoIterator<Item = &'a ScoredEpisode>,
    det: &Detector,
    cal: &CalibrationFile,
) -> DetectionMetrics {
    let outcomes: Vec<EpisodeOutcome> = episodes
        .into_iter()
        .map(|e| EpisodeOutcome { success: e.success, first_alarm_s: first_alarm_s(e, det, cal) })
        .collect();
    DetectionMetrics::from_outcomes(&outcomes)
}

/// The `vlm` row (the recorded VLM answers: alarm at the first query that counted as a
/// failure, at the time it asked about) and the `sentinel` row (the task's STAC alarm,
/// `stac_mmd`, OR the VLM, whichever is earlier), over the episodes a VLM watched; `None` when
/// none was.
pub fn vlm_metrics<'a>(
    episodes: impl IntoIterator<Item = &'a ScoredEpisode>,
    cal: &CalibrationFile,
) -> Option<(DetectionMetrics, DetectionMetrics)> {
    let stac: Detector = "stac_mmd".parse().expect("a fixed name");
    let (mut vlm, mut sentinel) = (Vec::new(), Vec::new());
    for e in episodes {
        let Some(record) = &e.vlm else { continue };
        let v = record.first_failure_s();
        let both = [v, first_alarm_s(e, &stac, cal)].into_iter().flatten().reduce(f64::min);
        vlm.push(EpisodeOutcome { success: e.success, first_alarm_s: v });
        sentinel.push(EpisodeOutcome { success: e.success, first_alarm_s: both });
    }
    (!vlm.is_empty()).then(|| (DetectionMetrics::from_outcomes(&vlm), DetectionMetrics::from_outcomes(&sentinel)))
}

/// The detectors the demo reports, in order.
pub fn detectors() -> Vec<Detector> {
    Detector::FIXED_NAMES.iter().map(|n| n.parse().expect("fixed names parse")).collect()
}

/// Moves a recorded episode folder into `dest_dir`, keeping its name.
pub fn move_recording(src: &Path, dest_dir: &Path) -> Result<PathBuf> {
    std::fs::create_dir_all(dest_dir).with_context(|| format!("creating {}", dest_dir.display()))?;
    let dest = dest_dir.join(src.file_name().expect("recording has a name"));
    if std::fs::rename(src, &dest).is_err() {
        // Another file system: copy, then remove.
        std::fs::create_dir_all(&dest)?;
        for e in std::fs::read_dir(src)? {
            let e = e?;
            std::fs::copy(e.path(), dest.join(e.file_name()))?;
        }
        std::fs::remove_dir_all(src)?;
    }
    Ok(dest)
}
