//! Episode-level detection metrics; failure is the positive class.
//!
//! - TP: a failed episode with an alarm at any query; FN: a failed one without.
//! - TN: a successful episode with no alarm; FP: a successful one with an alarm.
//! - TPR = TP / (TP + FN), TNR = TN / (TN + FP), accuracy = (TP + TN) / N,
//!   balanced accuracy = (TPR + TNR) / 2.
//! - Detection time: seconds from the start of the episode to the first alarm (query `q`
//!   happens at env step `q * k`, i.e. at `q * k / rate_hz` s), averaged over true positives.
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
}

fn ratio(num: usize, den: usize) -> Option<f64> {
    (den > 0).then(|| num as f64 / den as f64)
}

impl DetectionMetrics {
    /// The metrics of a detector's outcomes.
    pub fn from_outcomes<'a>(outcomes: impl IntoIterator<Item = &'a EpisodeOutcome>) -> Self {
        let mut m = DetectionMetrics::default();
        let mut time_sum = 0.0;
        for o in outcomes {
            match (o.success, o.first_alarm_s) {
                (false, Some(t)) => {
                    m.tp += 1;
                    time_sum += t;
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
        m.detection_time_s = (m.tp > 0).then(|| time_sum / m.tp as f64);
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
        assert_eq!(m.fpr(), Some(0.25));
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
