//! Each calibrated detector's alarms on scored, labelled episodes: what `sentinel evaluate`
//! prints and plots.

use sentinel_core::calibration::CalibrationFile;
use sentinel_core::metrics::{DetectionMetrics, EpisodeOutcome, auroc};
use sentinel_core::score::Detector;

use crate::batch::Scored;

/// One detector's evaluation.
pub struct DetectorResult {
    pub detector: Detector,
    pub threshold: f64,
    pub metrics: DetectionMetrics,
    /// Per scored episode (same order): seconds to the first alarm.
    pub first_alarm_s: Vec<Option<f64>>,
    /// Threshold-free: the AUROC of the terminal cumulative scores (failure positive).
    pub auroc: Option<f64>,
    /// The AUROC of the running cumulative score at [`RUNNING_FRACTIONS`] of the longest
    /// episode's duration: `(seconds, AUROC)`; an episode that ended earlier keeps its last score.
    pub auroc_running: Vec<(f64, Option<f64>)>,
}

/// Where the running AUROC is taken, as fractions of the longest episode's duration.
pub const RUNNING_FRACTIONS: [f64; 3] = [0.25, 0.5, 0.75];

/// Every calibrated detector the scored episodes have, in detector order.
pub fn evaluate(calibration: &CalibrationFile, scored: &[Scored]) -> Vec<DetectorResult> {
    let mut detectors: Vec<(Detector, f64)> =
        calibration.thresholds.iter().filter_map(|(name, &t)| Some((name.parse().ok()?, t))).collect();
    detectors.sort_by(|a, b| a.0.cmp(&b.0));
    let mut out = Vec::new();
    for (detector, threshold) in detectors {
        let mut outcomes = Vec::new();
        let mut first = Vec::new();
        for s in scored {
            let (Some(success), true) = (s.meta.success, s.scores.scores.contains_key(&detector)) else {
                first.push(None); // keeps `first` aligned with `scored`
                continue;
            };
            let q = calibration.first_alarm(&detector.to_string(), &s.scores.scores[&detector]);
            let t = q.map(|q| s.meta.query_seconds(q));
            first.push(t);
            outcomes.push(EpisodeOutcome { success, first_alarm_s: t });
        }
        if outcomes.is_empty() {
            continue;
        }
        let labelled: Vec<(&Scored, bool, &[f64])> = scored
            .iter()
            .filter_map(|s| Some((s, s.meta.success?, s.scores.scores.get(&detector)?.as_slice())))
            .filter(|(_, _, scores)| !scores.is_empty())
            .collect();
        let longest_s = labelled.iter().map(|(s, _, v)| s.meta.query_seconds(v.len() - 1)).fold(0.0, f64::max);
        let running = RUNNING_FRACTIONS
            .iter()
            .map(|f| {
                let at = f * longest_s;
                let value = auroc(labelled.iter().map(|(s, success, v)| {
                    let last = (0..v.len()).take_while(|&q| s.meta.query_seconds(q) <= at).last().unwrap_or(0);
                    (*success, v[last])
                }));
                (at, value)
            })
            .collect();
        out.push(DetectorResult {
            detector,
            threshold,
            metrics: DetectionMetrics::from_outcomes(&outcomes),
            first_alarm_s: first,
            auroc: auroc(labelled.iter().map(|(_, success, v)| (*success, v[v.len() - 1]))),
            auroc_running: running,
        });
    }
    out
}
