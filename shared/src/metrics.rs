//! Episode-level detection metrics; failure is the positive class.
//!
//! - TP: a failed episode with an alarm at any query; FN: a failed one without.
//! - TN: a successful episode with no alarm; FP: a successful one with an alarm.
//! - TPR = TP / (TP + FN), TNR = TN / (TN + FP), accuracy = (TP + TN) / N,
//!   balanced accuracy = (TPR + TNR) / 2.
//! - Detection time: seconds from the start of the episode to the first alarm (query `q`
//!   happens at env step `q * k`, i.e. at `q * k / rate_hz` s), averaged over true positives;
//!   also its median and 90th percentile (numpy's linear percentile) over true positives.
//! - AUROC (threshold-free, [`auroc`]): the probability that a failed episode's score is above
//!   a successful one's, ties counting one half (the Mann-Whitney statistic, as scikit-learn's
//!   `roc_auc_score`).
//!
//! A ratio whose denominator is 0 (no failed episodes for TPR, no successful ones for TNR, no
//! episodes for accuracy, no true positive for the detection time) is `None`, written `null`
//! in JSON; balanced accuracy is `None` when either TPR or TNR is.

use serde::{Deserialize, Serialize};

/// What a detector said about one labelled episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeOutcome {
    /// Ground truth: `true` when the episode succeeded.
    pub success: bool,
    /// Seconds from the start to the first alarm, `None` when no alarm was raised.
    pub first_alarm_s: Option<f64>,
}

/// The metrics of one detector over a set of episodes.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct DetectionMetrics {
    /// Failed episodes with an alarm.
    pub tp: usize,
    /// Successful episodes with an alarm.
    pub fp: usize,
    /// Successful episodes without an alarm.
    pub tn: usize,
    /// Failed episodes without an alarm.
    #[serde(rename = "fn")]
    pub fn_: usize,
    /// True-positive rate (`None` without failed episodes).
    pub tpr: Option<f64>,
    /// True-negative rate (`None` without successful episodes).
    pub tnr: Option<f64>,
    /// `(TP + TN) / N` (`None` without episodes).
    pub accuracy: Option<f64>,
    /// `(TPR + TNR) / 2` (`None` when either is).
    pub balanced_accuracy: Option<f64>,
    /// Mean seconds to the first alarm over true positives (`None` without one).
    pub detection_time_s: Option<f64>,
    /// Median seconds to the first alarm over true positives.
    pub detection_time_median_s: Option<f64>,
    /// 90th percentile of the seconds to the first alarm over true positives.
    pub detection_time_p90_s: Option<f64>,
}

fn ratio(num: usize, den: usize) -> Option<f64> {
    (den > 0).then(|| num as f64 / den as f64)
}

impl DetectionMetrics {
    /// The metrics of a detector's outcomes.
    pub fn from_outcomes<'a>(outcomes: impl IntoIterator<Item = &'a EpisodeOutcome>) -> Self {
        let mut m = DetectionMetrics::default();
        let mut times = Vec::new();
        for o in outcomes {
            match (o.success, o.first_alarm_s) {
                (false, Some(t)) => {
                    m.tp += 1;
                    times.push(t);
                }
                (false, None) => m.fn_ += 1,
                (true, Some(_)) => m.fp += 1,
                (true, None) => m.tn += 1,
            }
        }
        m.tpr = ratio(m.tp, m.tp + m.fn_);
        m.tnr = ratio(m.tn, m.tn + m.fp);
        m.accuracy = ratio(m.tp + m.tn, m.episodes());
        m.balanced_accuracy = m.tpr.zip(m.tnr).map(|(a, b)| (a + b) / 2.0);
        if !times.is_empty() {
            m.detection_time_s = Some(times.iter().sum::<f64>() / times.len() as f64);
            m.detection_time_median_s = Some(crate::quantile::reference_quantile(&times, 0.5));
            m.detection_time_p90_s = Some(crate::quantile::reference_quantile(&times, 0.9));
        }
        m
    }

    /// Number of episodes counted.
    pub fn episodes(&self) -> usize {
        self.tp + self.fp + self.tn + self.fn_
    }

    /// False-positive rate `1 - TNR`.
    pub fn fpr(&self) -> Option<f64> {
        self.tnr.map(|t| 1.0 - t)
    }
}

/// The AUROC of scores where higher means "failing": over every (failed, successful) pair, the
/// fraction where the failed episode scores higher, ties counting one half. `None` without
/// both classes or with a NaN score. `labelled` yields `(success, score)`.
pub fn auroc(labelled: impl IntoIterator<Item = (bool, f64)>) -> Option<f64> {
    let mut all: Vec<(f64, bool)> = labelled.into_iter().map(|(success, score)| (score, success)).collect();
    if all.iter().any(|(s, _)| s.is_nan()) {
        return None;
    }
    let failed = all.iter().filter(|(_, success)| !success).count();
    let succeeded = all.len() - failed;
    if failed == 0 || succeeded == 0 {
        return None;
    }
    // Sorted by score, each run of tied scores gets its mean rank (1-based).
    all.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut rank_sum_failed = 0.0;
    let mut i = 0;
    while i < all.len() {
        let j = i + all[i..].iter().take_while(|(s, _)| *s == all[i].0).count();
        let mean_rank = (i + 1 + j) as f64 / 2.0;
        rank_sum_failed += mean_rank * all[i..j].iter().filter(|(_, success)| !success).count() as f64;
        i = j;
    }
    let u = rank_sum_failed - (failed * (failed + 1)) as f64 / 2.0;
    Some(u / (failed * succeeded) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn o(success: bool, t: Option<f64>) -> EpisodeOutcome {
        EpisodeOutcome { success, first_alarm_s: t }
    }

    #[test]
    fn metrics_by_hand() {
        let outcomes = [
            o(false, Some(2.0)),
            o(false, Some(4.0)),
            o(false, None),
            o(true, None),
            o(true, None),
            o(true, None),
            o(true, Some(1.0)),
        ];
        let m = DetectionMetrics::from_outcomes(&outcomes);
        assert_eq!((m.tp, m.fp, m.tn, m.fn_), (2, 1, 3, 1));
        assert_eq!(m.tpr, Some(2.0 / 3.0));
        assert_eq!(m.tnr, Some(0.75));
        assert_eq!(m.accuracy, Some(5.0 / 7.0));
        assert_eq!(m.balanced_accuracy, Some((2.0 / 3.0 + 0.75) / 2.0));
        assert_eq!(m.detection_time_s, Some(3.0));
        assert_eq!((m.detection_time_median_s, m.detection_time_p90_s), (Some(3.0), Some(3.8)));
        assert_eq!(m.fpr(), Some(0.25));
    }

    #[test]
    fn auroc_by_hand() {
        // Failed 3, 1; successful 2, 1, 0: pairs (3>2, 3>1, 3>0, 1<2, 1=1, 1>0) = 4.5 / 6.
        let labelled = [(false, 3.0), (false, 1.0), (true, 2.0), (true, 1.0), (true, 0.0)];
        assert_eq!(auroc(labelled), Some(0.75));
        assert_eq!(auroc([(false, 1.0), (true, 0.0)]), Some(1.0));
        assert_eq!(auroc([(false, 0.0), (true, 0.0)]), Some(0.5));
        assert_eq!(auroc([(true, 0.0), (true, 1.0)]), None);
        assert_eq!(auroc([(false, f64::NAN), (true, 1.0)]), None);
    }

    #[test]
    fn empty_classes_give_none_not_panics() {
        let m = DetectionMetrics::from_outcomes(&[o(true, None)]);
        assert_eq!((m.tpr, m.tnr, m.balanced_accuracy, m.detection_time_s), (None, Some(1.0), None, None));
        let m = DetectionMetrics::from_outcomes(&[]);
        assert_eq!(m.accuracy, None);
        let json = serde_json::to_value(m).unwrap();
        assert!(json["tpr"].is_null() && json["fn"] == 0);
    }
}
