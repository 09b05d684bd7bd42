//! Alarm counts per task and detector for `STATUS_DETAIL` (`sentinel status`): how many
//! episodes of a task were begun (and uncalibrated), how many raised the combined alarm, and
//! per detector how many crossed its threshold. An episode counts once per detector (the
//! cumulative scores never decrease, so a crossing stays crossed).
//!
//! Everything is allocated at BEGIN; the per-check update is a lookup and, on a first
//! crossing only, a few counter increments: the check path allocates nothing.

use std::collections::{BTreeMap, HashMap};

use sentinel_core::wire::{Verdict, verdict_flags};

#[derive(Debug, Default)]
struct TaskAlarms {
    episodes: u64,
    uncalibrated_episodes: u64,
    alarmed_episodes: u64,
    detectors: BTreeMap<String, u64>,
}

#[derive(Debug)]
struct OpenEpisode {
    task: String,
    /// Detector name per verdict slot (`None`: not computed in this episode).
    names: Vec<Option<String>>,
    crossed: u32,
    alarmed: bool,
}

/// The counters and what each open episode has already counted.
#[derive(Debug, Default)]
pub struct AlarmCounts {
    tasks: HashMap<String, TaskAlarms>,
    open: HashMap<u64, OpenEpisode>,
}

impl AlarmCounts {
    /// An episode begun; `names[slot]` is the detector of each verdict slot it computes.
    pub fn begun(&mut self, id: u64, task: &str, names: Vec<Option<String>>, uncalibrated: bool) {
        let t = self.tasks.entry(task.to_owned()).or_default();
        t.episodes += 1;
        t.uncalibrated_episodes += uncalibrated as u64;
        for name in names.iter().flatten() {
            t.detectors.entry(name.clone()).or_insert(0);
        }
        self.open.insert(id, OpenEpisode { task: task.to_owned(), names, crossed: 0, alarmed: false });
    }

    /// A scored verdict of episode `id`: counts first crossings and the first combined alarm.
    pub fn verdict(&mut self, id: u64, verdict: &Verdict) {
        let Some(e) = self.open.get_mut(&id) else { return };
        let new = verdict.alarm_mask & !e.crossed;
        let alarm = verdict.flags & verdict_flags::ALARM != 0 && !e.alarmed;
        if new == 0 && !alarm {
            return;
        }
        e.crossed |= new;
        e.alarmed |= alarm;
        let Some(t) = self.tasks.get_mut(&e.task) else { return };
        t.alarmed_episodes += alarm as u64;
        for slot in 0..e.names.len().min(32) {
            if new & (1 << slot) != 0
                && let Some(name) = &e.names[slot]
                && let Some(n) = t.detectors.get_mut(name)
            {
                *n += 1;
            }
        }
    }

    /// An episode finalised.
    pub fn ended(&mut self, id: u64) {
        self.open.remove(&id);
    }

    /// `{task: {"episodes", "uncalibrated_episodes", "alarmed_episodes", "detectors": {name: n}}}`.
    pub fn to_json(&self) -> serde_json::Value {
        let tasks: BTreeMap<&str, serde_json::Value> = self
            .tasks
            .iter()
            .map(|(task, t)| {
                (
                    task.as_str(),
                    serde_json::json!({
                        "episodes": t.episodes,
                        "uncalibrated_episodes": t.uncalibrated_episodes,
                        "alarmed_episodes": t.alarmed_episodes,
                        "detectors": t.detectors,
                    }),
                )
            })
            .collect();
        serde_json::json!(tasks)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_episode_counts_once_per_detector() {
        let mut c = AlarmCounts::default();
        let names = vec![Some("stac_mmd".to_string()), None, None, None, Some("output_variance".to_string())];
        c.begun(1, "pusht", names.clone(), false);
        c.begun(2, "pusht", names, true);
        let mut v = Verdict { alarm_mask: 1, flags: verdict_flags::ALARM, ..Verdict::default() };
        c.verdict(1, &v);
        c.verdict(1, &v);
        v.alarm_mask = 0b10001;
        c.verdict(1, &v);
        c.verdict(3, &v); // unknown episode: ignored
        c.ended(1);
        c.verdict(1, &v);
        let j = c.to_json();
        assert_eq!(j["pusht"]["episodes"], 2);
        assert_eq!(j["pusht"]["uncalibrated_episodes"], 1);
        assert_eq!(j["pusht"]["alarmed_episodes"], 1);
        assert_eq!(j["pusht"]["detectors"]["stac_mmd"], 1);
        assert_eq!(j["pusht"]["detectors"]["output_variance"], 1);
    }
}
