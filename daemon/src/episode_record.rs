//! What one open episode has counted, kept in its [`crate::episode_state::EpisodeState`]:
//! which detectors already crossed their threshold and whether the episode already raised the
//! combined alarm and the VLM alarm (one copy of that bookkeeping), with the handles of the
//! counters it adds to: its task's alarm counts for `STATUS_DETAIL` ([`crate::alarm_counts`])
//! and, with `[metrics]` on, its Prometheus series ([`crate::metrics`]). Built at BEGIN; a check
//! then reaches every counter through the episode it already looked up, with a few relaxed
//! atomic adds: no lookup of its own, no allocation, no lock.

use sentinel_core::wire::{Verdict, verdict_flags};

use crate::alarm_counts::TaskAlarmHandles;
use crate::metrics::EpisodeMetrics;

/// One open episode's alarm bookkeeping and counter handles.
#[derive(Debug)]
pub struct EpisodeRecord {
    /// Verdict slots whose detector already crossed its threshold (one bit per slot).
    crossed: u32,
    /// Whether a verdict already carried the combined `ALARM`.
    alarmed: bool,
    /// Whether a verdict already carried `VLM_ALARM`.
    vlm_alarmed: bool,
    status: TaskAlarmHandles,
    metrics: Option<EpisodeMetrics>,
}

impl EpisodeRecord {
    /// A record with nothing counted yet; `metrics` is `None` when the endpoint is off.
    pub fn new(status: TaskAlarmHandles, metrics: Option<EpisodeMetrics>) -> EpisodeRecord {
        EpisodeRecord { crossed: 0, alarmed: false, vlm_alarmed: false, status, metrics }
    }

    /// A check of the episode answered with `verdict` (`verdict.error` its outcome); `scored`:
    /// a fresh query was scored (not a resend, not refused), whose compute time and alarms
    /// count. First crossings and first alarms are counted once per episode.
    pub fn answered(&mut self, verdict: &Verdict, scored: bool) {
        if let Some(m) = &self.metrics {
            m.answered(verdict, scored);
        }
        if !scored {
            return;
        }
        let new = verdict.alarm_mask & !self.crossed;
        let alarm = verdict.flags & verdict_flags::ALARM != 0 && !self.alarmed;
        let vlm_alarm = verdict.flags & verdict_flags::VLM_ALARM != 0 && !self.vlm_alarmed;
        if new == 0 && !alarm && !vlm_alarm {
            return;
        }
        self.crossed |= new;
        self.alarmed |= alarm;
        self.vlm_alarmed |= vlm_alarm;
        self.status.count(new, alarm);
        if let Some(m) = &self.metrics {
            m.alarms(new, alarm, vlm_alarm);
        }
    }

    /// The metric handles, for the episode's end (`crate::metrics::Metrics::episode_finalised`).
    pub fn into_metrics(self) -> Option<EpisodeMetrics> {
        self.metrics
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::alarm_counts::AlarmCounts;

    #[test]
    fn an_episode_counts_once_per_detector() {
        let mut c = AlarmCounts::default();
        let names = vec![Some("stac_mmd".to_string()), None, None, None, Some("output_variance".to_string())];
        let mut one = EpisodeRecord::new(c.begun("pusht", &names, false), None);
        let _two = EpisodeRecord::new(c.begun("pusht", &names, true), None);
        let mut v = Verdict { alarm_mask: 1, flags: verdict_flags::ALARM, ..Verdict::default() };
        one.answered(&v, true);
        one.answered(&v, true);
        v.alarm_mask = 0b10011; // slot 1 has no detector here: not counted
        one.answered(&v, true);
        v.alarm_mask = 0b11111;
        one.answered(&v, false); // not scored (a resend or a refusal): not counted
        let j = c.to_json();
        assert_eq!(j["pusht"]["episodes"], 2);
        assert_eq!(j["pusht"]["uncalibrated_episodes"], 1);
        assert_eq!(j["pusht"]["alarmed_episodes"], 1);
        assert_eq!(j["pusht"]["detectors"]["stac_mmd"], 1);
        assert_eq!(j["pusht"]["detectors"]["output_variance"], 1);
        assert_eq!(j["pusht"]["detectors"].as_object().unwrap().len(), 2);
    }
}
