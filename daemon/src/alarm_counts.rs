//! Alarm counts per task and detector for `STATUS_DETAIL` (`sentinel status`): how many
//! episodes of a task were begun (and uncalibrated), how many raised the combined alarm, and
//! per detector how many crossed its threshold. An episode counts once per detector (the
//! cumulative scores never decrease, so a crossing stays crossed): which detectors an open
//! episode already crossed is kept in its [`crate::episode_record::EpisodeRecord`], with the
//! [`TaskAlarmHandles`] this module hands out at BEGIN.
//!
//! Everything is allocated at BEGIN; the per-check update is, on a first crossing only, a few
//! relaxed atomic increments through the episode's handles: no lookup, no allocation.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use sentinel_core::wire::MAX_DETECTORS;

#[derive(Debug, Default)]
struct TaskAlarms {
    episodes: u64,
    uncalibrated_episodes: u64,
    alarmed_episodes: Arc<AtomicU64>,
    detectors: BTreeMap<String, Arc<AtomicU64>>,
}

/// The counters of one task an open episode adds to, resolved at BEGIN.
#[derive(Debug)]
pub struct TaskAlarmHandles {
    alarmed_episodes: Arc<AtomicU64>,
    /// The counter of each verdict slot's detector (`None`: not computed in this episode).
    detectors: [Option<Arc<AtomicU64>>; MAX_DETECTORS],
}

impl TaskAlarmHandles {
    /// Counts the episode's first crossings `new` (one bit per verdict slot) and, with
    /// `first_alarm`, its first combined alarm.
    pub fn count(&self, new: u32, first_alarm: bool) {
        if first_alarm {
            self.alarmed_episodes.fetch_add(1, Ordering::Relaxed);
        }
        for (slot, counter) in self.detectors.iter().enumerate() {
            if new & (1 << slot) != 0
                && let Some(n) = counter
            {
                n.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

/// The counters of every task an episode was begun for.
#[derive(Debug, Default)]
pub struct AlarmCounts {
    tasks: HashMap<String, TaskAlarms>,
}

impl AlarmCounts {
    /// An episode of `task` begun; `names[slot]` is the detector of each verdict slot it
    /// computes. Returns the handles its checks count with.
    pub fn begun(&mut self, task: &str, names: &[Option<String>], uncalibrated: bool) -> TaskAlarmHandles {
        let t = self.tasks.entry(task.to_owned()).or_default();
        t.episodes += 1;
        t.uncalibrated_episodes += uncalibrated as u64;
        let mut detectors: [Option<Arc<AtomicU64>>; MAX_DETECTORS] = Default::default();
        for (slot, name) in names.iter().enumerate().take(MAX_DETECTORS) {
            if let Some(name) = name {
                detectors[slot] = Some(t.detectors.entry(name.clone()).or_default().clone());
            }
        }
        TaskAlarmHandles { alarmed_episodes: t.alarmed_episodes.clone(), detectors }
    }

    /// `{task: {"episodes", "uncalibrated_episodes", "alarmed_episodes", "detectors": {name: n}}}`.
    pub fn to_json(&self) -> serde_json::Value {
        let tasks: BTreeMap<&str, serde_json::Value> = self
            .tasks
            .iter()
            .map(|(task, t)| {
                let detectors: BTreeMap<&str, u64> =
                    t.detectors.iter().map(|(name, n)| (name.as_str(), n.load(Ordering::Relaxed))).collect();
                (
                    task.as_str(),
                    serde_json::json!({
                        "episodes": t.episodes,
                        "uncalibrated_episodes": t.uncalibrated_episodes,
                        "alarmed_episodes": t.alarmed_episodes.load(Ordering::Relaxed),
                        "detectors": detectors,
                    }),
                )
            })
            .collect();
        serde_json::json!(tasks)
    }
}
