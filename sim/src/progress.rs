//! Progress of a run of rollouts: an `indicatif` bar when stderr is a terminal, and when it
//! is not (a log file, a pipe, CI) one plain line every few rollouts with the counts and the
//! rate, never a carriage-return line that a log keeps whole.

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// What a run of rollouts is done at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Goal {
    /// This many rollouts (the test rollouts of a split).
    Rollouts(u64),
    /// This many successful rollouts, however many it takes (calibration).
    Successes(u64),
}

impl Goal {
    fn target(self) -> u64 {
        match self {
            Goal::Rollouts(n) | Goal::Successes(n) => n,
        }
    }
}

/// How progress is shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// An `indicatif` bar on stderr, redrawn in place.
    Bar,
    /// A line on stderr every `every` rollouts and at the end.
    Lines {
        /// Rollouts between two lines.
        every: u64,
    },
    /// Nothing.
    Hidden,
}

impl Mode {
    /// A bar when stderr is a terminal, else about ten lines over `goal`.
    pub fn detect(goal: Goal) -> Mode {
        if std::io::stderr().is_terminal() { Mode::Bar } else { Mode::Lines { every: line_interval(goal) } }
    }
}

/// Rollouts between two progress lines for `goal`: about ten lines over the run, at least 1.
pub fn line_interval(goal: Goal) -> u64 {
    goal.target().div_ceil(10).max(1)
}

/// The counts of a run so far.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Counts {
    /// Rollouts finished.
    pub rollouts: u64,
    /// Of which successful.
    pub successes: u64,
}

/// One progress line, e.g. `calibration: 10 rollouts, 8 of 20 successes wanted, 0.42 rollouts/s, 24 s`
/// or `large_object: 5/10 rollouts, 0 successes, 0.40 rollouts/s, 12 s`.
pub fn line(label: &str, goal: Goal, counts: Counts, elapsed: Duration) -> String {
    let s = elapsed.as_secs_f64();
    let rate = if s > 0.0 { counts.rollouts as f64 / s } else { 0.0 };
    let what = match goal {
        Goal::Rollouts(n) => format!("{}/{n} rollouts, {} successes", counts.rollouts, counts.successes),
        Goal::Successes(n) => format!("{} rollouts, {} of {n} successes wanted", counts.rollouts, counts.successes),
    };
    format!("{label}: {what}, {rate:.2} rollouts/s, {s:.0} s")
}

/// Whether a line is due after `counts.rollouts` rollouts (every `every`).
pub fn line_due(counts: Counts, every: u64) -> bool {
    counts.rollouts > 0 && counts.rollouts.is_multiple_of(every.max(1))
}

/// The progress of one run of rollouts.
pub struct Progress {
    label: String,
    goal: Goal,
    mode: Mode,
    counts: Counts,
    started: Instant,
    bar: Option<ProgressBar>,
    last_line: u64,
}

impl Progress {
    /// Progress of `label` towards `goal`, shown as [`Mode::detect`] says.
    pub fn new(label: &str, goal: Goal) -> Progress {
        Progress::with_mode(label, goal, Mode::detect(goal))
    }

    /// Progress shown in `mode`.
    pub fn with_mode(label: &str, goal: Goal, mode: Mode) -> Progress {
        let bar = (mode == Mode::Bar).then(|| {
            let what = match goal {
                Goal::Rollouts(_) => "rollouts",
                Goal::Successes(_) => "successes",
            };
            let style = ProgressStyle::with_template(&format!(
                "{{prefix:>15}} [{{wide_bar}}] {{pos}}/{{len}} {what}, {{msg}} ({{elapsed}}, eta {{eta}})"
            ))
            .expect("a valid template")
            .progress_chars("=> ");
            let bar = ProgressBar::with_draw_target(Some(goal.target()), ProgressDrawTarget::stderr())
                .with_style(style)
                .with_prefix(label.to_string());
            bar.set_message(message(goal, Counts::default()));
            bar.enable_steady_tick(Duration::from_millis(500));
            bar
        });
        Progress {
            label: label.into(),
            goal,
            mode,
            counts: Counts::default(),
            started: Instant::now(),
            bar,
            last_line: 0,
        }
    }

    /// The counts so far.
    pub fn counts(&self) -> Counts {
        self.counts
    }

    /// One more rollout, successful or not.
    pub fn rollout(&mut self, success: bool) {
        self.counts.rollouts += 1;
        self.counts.successes += u64::from(success);
        match self.mode {
            Mode::Bar => {
                if let Some(bar) = &self.bar {
                    bar.set_position(match self.goal {
                        Goal::Rollouts(_) => self.counts.rollouts,
                        Goal::Successes(_) => self.counts.successes,
                    });
                    bar.set_message(message(self.goal, self.counts));
                }
            }
            Mode::Lines { every } => {
                if line_due(self.counts, every) {
                    self.print_line();
                }
            }
            Mode::Hidden => {}
        }
    }

    /// Prints `text` on stdout without tearing the bar.
    pub fn println(&self, text: &str) {
        match &self.bar {
            Some(bar) => bar.suspend(|| println!("{text}")),
            None => println!("{text}"),
        }
    }

    /// Ends the run: clears the bar, or prints the last line if it was not printed yet.
    /// Returns the counts.
    pub fn finish(mut self) -> Counts {
        if let Some(bar) = self.bar.take() {
            bar.finish_and_clear();
        }
        if matches!(self.mode, Mode::Lines { .. }) && self.last_line != self.counts.rollouts {
            self.print_line();
        }
        self.counts
    }

    fn print_line(&mut self) {
        self.last_line = self.counts.rollouts;
        eprintln!("  {}", line(&self.label, self.goal, self.counts, self.started.elapsed()));
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        // An error ended the run: leave no half-drawn bar behind.
        if let Some(bar) = self.bar.take() {
            bar.abandon();
        }
    }
}

/// The bar's message: what its position does not say.
fn message(goal: Goal, counts: Counts) -> String {
    match goal {
        Goal::Rollouts(_) => format!("{} successes", counts.successes),
        Goal::Successes(_) => format!("{} rollouts", counts.rollouts),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn about_ten_lines_per_run() {
        assert_eq!(line_interval(Goal::Rollouts(50)), 5);
        assert_eq!(line_interval(Goal::Rollouts(1)), 1);
        assert_eq!(line_interval(Goal::Successes(0)), 1);
        assert_eq!(line_interval(Goal::Successes(19)), 2);
        let every = line_interval(Goal::Rollouts(50));
        let due: Vec<u64> = (1..=50).filter(|&r| line_due(Counts { rollouts: r, successes: 0 }, every)).collect();
        assert_eq!(due, [5, 10, 15, 20, 25, 30, 35, 40, 45, 50]);
        assert!(!line_due(Counts::default(), every), "no line before the first rollout");
    }

    #[test]
    fn lines_say_counts_and_rate_on_one_short_line() {
        let c = Counts { rollouts: 10, successes: 8 };
        assert_eq!(
            line("calibration", Goal::Successes(20), c, Duration::from_secs(25)),
            "calibration: 10 rollouts, 8 of 20 successes wanted, 0.40 rollouts/s, 25 s"
        );
        let l = line("large_object", Goal::Rollouts(50), Counts { rollouts: 5, successes: 0 }, Duration::ZERO);
        assert_eq!(l, "large_object: 5/50 rollouts, 0 successes, 0.00 rollouts/s, 0 s");
        assert!(!l.contains('\r') && l.len() < 100);
    }

    #[test]
    fn counts_are_kept_whatever_is_shown() {
        let mut p = Progress::with_mode("test", Goal::Rollouts(3), Mode::Hidden);
        p.rollout(true);
        p.rollout(false);
        p.rollout(true);
        assert_eq!(p.finish(), Counts { rollouts: 3, successes: 2 });
    }
}
