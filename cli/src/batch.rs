//! Finding episodes under the paths given, and scoring many of them in parallel with a progress bar.
//! A bad episode is listed with its error; the others are still processed.

use std::path::PathBuf;

use indicatif::{ProgressBar, ProgressStyle};
use sentinel_core::episode::{Episode, EpisodeMeta};
use sentinel_core::episode_search::find_episodes;
use sentinel_core::score::{EpisodeScores, score_many};

use crate::settings::Setup;

/// An episode that could not be used, and why.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Failure {
    /// The episode directory (or the path given).
    pub path: PathBuf,
    /// The error, with the file and field at fault.
    pub error: String,
}

impl Failure {
    /// `path: error`, without repeating the path when the error already starts with it.
    pub fn describe(&self) -> String {
        let path = self.path.display().to_string();
        if self.error.starts_with(&path) { self.error.clone() } else { format!("{path}: {}", self.error) }
    }
}

/// A scored episode.
pub struct Scored {
    /// The episode directory.
    pub path: PathBuf,
    /// Its metadata.
    pub meta: EpisodeMeta,
    /// Its per-query values and cumulative scores.
    pub scores: EpisodeScores,
}

/// The episode directories named by `inputs` ([`find_episodes`]), and the inputs that gave
/// none as failures.
pub fn discover(inputs: &[PathBuf]) -> (Vec<PathBuf>, Vec<Failure>) {
    let (found, none) = find_episodes(inputs);
    (found, none.into_iter().map(|n| Failure { path: n.path, error: n.problem }).collect())
}

/// A progress bar over `n` episodes on stderr (hidden when stderr is not a terminal).
pub fn progress(n: usize, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(n as u64);
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} episodes, {elapsed} ({eta} left) {wide_msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_prefix(what.to_string());
    bar
}

/// What became of one episode path.
enum Outcome {
    Scored(Box<Scored>),
    Skipped(String),
    Failed(String),
}

/// Loads and scores every episode, in parallel on rayon's pool (`RAYON_NUM_THREADS`; the
/// scores do not depend on the number of threads), results in the order of `paths`; `keep`
/// decides from the metadata whether an episode is wanted (`Err(reason)`: skipped, with the
/// reason counted by the caller).
pub fn score_all(
    paths: &[PathBuf],
    setup: &Setup,
    what: &str,
    keep: impl Fn(&EpisodeMeta) -> Result<(), String> + Sync,
) -> (Vec<Scored>, Vec<Failure>, Vec<(PathBuf, String)>) {
    let bar = progress(paths.len(), what);
    let options = setup.options();
    let outcomes = score_many(
        paths,
        |scorer, path| {
            let ep = match Episode::load(path) {
                Ok(ep) => ep,
                Err(e) => return Outcome::Failed(e.to_string()),
            };
            if let Err(reason) = keep(&ep.meta) {
                return Outcome::Skipped(reason);
            }
            if ep.queries == 0 {
                return Outcome::Skipped("no queries (ended before its first check)".into());
            }
            if let Err(e) = setup.check_episode(&ep.meta) {
                return Outcome::Failed(e.to_string());
            }
            match scorer.score(&ep, &options) {
                Ok(scores) => Outcome::Scored(Box::new(Scored { path: path.clone(), meta: ep.meta, scores })),
                Err(e) => Outcome::Failed(e.to_string()),
            }
        },
        |_| bar.inc(1),
    );
    bar.finish_and_clear();
    let (mut scored, mut failures, mut skipped) = (Vec::new(), Vec::new(), Vec::new());
    for (path, outcome) in paths.iter().zip(outcomes) {
        match outcome {
            Outcome::Scored(s) => scored.push(*s),
            Outcome::Skipped(reason) => skipped.push((path.clone(), reason)),
            Outcome::Failed(error) => failures.push(Failure { path: path.clone(), error }),
        }
    }
    (scored, failures, skipped)
}

/// Prints the failures (stderr) and says how many episodes were not processed.
pub fn report_failures(failures: &[Failure], processed: usize) {
    if failures.is_empty() {
        return;
    }
    eprintln!("{} input(s) could not be processed ({processed} processed):", failures.len());
    for f in failures {
        eprintln!("  {}", f.describe());
    }
}
