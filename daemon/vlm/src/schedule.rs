//! When an episode asks: at fractions of its time limit, every N seconds, or at every query.

use crate::config::Schedule;

/// Slack for comparing episode times (steps / rate come out inexact).
const EPS_S: f64 = 1e-6;

/// An episode's position in its schedule. `due` is cheap (a few comparisons, no allocation).
#[derive(Debug, Clone)]
pub struct ScheduleState {
    schedule: Schedule,
    time_limit_s: f64,
    next_fraction: usize,
    next_due_s: f64,
}

impl ScheduleState {
    /// The start of `schedule` for an episode of `time_limit_s`.
    pub fn new(schedule: Schedule, time_limit_s: f64) -> ScheduleState {
        let next_due_s = match &schedule {
            Schedule::EverySeconds(every) => *every,
            _ => 0.0,
        };
        ScheduleState { schedule, time_limit_s, next_fraction: 0, next_due_s }
    }

    /// Whether a query is due at episode time `now_s` (a due query stays due until [`Self::fired`]).
    pub fn due(&self, now_s: f64) -> bool {
        match &self.schedule {
            Schedule::Fractions(fractions) => {
                fractions.get(self.next_fraction).is_some_and(|f| now_s + EPS_S >= f * self.time_limit_s)
            }
            Schedule::EverySeconds(_) => now_s + EPS_S >= self.next_due_s,
            Schedule::EveryQuery => true,
        }
    }

    /// Records a query asked at `now_s`: every point at or before it is done (one query covers
    /// several points passed at once, e.g. after a request that was in flight for long).
    pub fn fired(&mut self, now_s: f64) {
        match &self.schedule {
            Schedule::Fractions(fractions) => {
                while fractions.get(self.next_fraction).is_some_and(|f| now_s + EPS_S >= f * self.time_limit_s) {
                    self.next_fraction += 1;
                }
            }
            Schedule::EverySeconds(every) => {
                self.next_due_s = ((now_s + EPS_S) / every).floor() * every + every;
            }
            Schedule::EveryQuery => {}
        }
    }

    /// Whether the schedule has no more points (fractions only).
    pub fn finished(&self) -> bool {
        match &self.schedule {
            Schedule::Fractions(fractions) => self.next_fraction >= fractions.len(),
            _ => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fire_times(schedule: Schedule, limit: f64, rate: f64, steps: i64) -> Vec<f64> {
        let mut state = ScheduleState::new(schedule, limit);
        let mut out = Vec::new();
        for step in 0..=steps {
            let now = step as f64 / rate;
            if state.due(now) {
                state.fired(now);
                out.push(now);
            }
        }
        out
    }

    #[test]
    fn fractions_fire_once_each() {
        assert_eq!(fire_times(Schedule::Fractions(vec![0.5, 1.0]), 30.0, 10.0, 400), vec![15.0, 30.0]);
        // 0.3 * 10 Hz steps: 0.1 * 3 is not exactly 0.3 in floating point; it still fires at step 3.
        assert_eq!(fire_times(Schedule::Fractions(vec![0.1]), 3.0, 10.0, 40), vec![0.3]);
    }

    #[test]
    fn every_seconds_starts_after_one_period() {
        assert_eq!(fire_times(Schedule::EverySeconds(2.0), 10.0, 4.0, 40), vec![2.0, 4.0, 6.0, 8.0, 10.0]);
    }

    #[test]
    fn late_fire_skips_passed_points() {
        let mut s = ScheduleState::new(Schedule::Fractions(vec![0.25, 0.5, 1.0]), 8.0);
        assert!(s.due(5.0));
        s.fired(5.0);
        assert!(!s.due(7.9) && s.due(8.0) && !s.finished());
        s.fired(8.0);
        assert!(s.finished() && !s.due(100.0));
        let mut e = ScheduleState::new(Schedule::EverySeconds(2.0), 8.0);
        e.fired(5.0);
        assert!(!e.due(5.9) && e.due(6.0));
    }

    #[test]
    fn every_query_is_always_due() {
        let s = ScheduleState::new(Schedule::EveryQuery, 8.0);
        assert!(s.due(0.0) && s.due(3.0));
    }
}
