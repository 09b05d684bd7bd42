//! Scoring, online and offline, by one rule: each query's detector values
//! ([`QueryValues`]), their cumulative scores ([`CumulativeScores`]: every score adds
//! `max(value, 0)` per query), and a recorded episode scored query by query
//! ([`EpisodeScorer`]). The daemon scores a live check with the same two pieces, which is why
//! its verdicts equal an offline re-score of the recording.
//!
//! - [`detector`]: the detectors, their names and verdict slots;
//! - [`query`]: one query's values per slot;
//! - [`cumulative`]: the cumulative scores;
//! - [`episode`]: a recorded episode's per-query series, one episode or many in parallel.

pub mod cumulative;
pub mod detector;
pub mod episode;
pub mod query;

pub use cumulative::{CumulativeScore, CumulativeScores};
pub use detector::{Detector, UnknownDetector};
pub use episode::{EpisodeScorer, EpisodeScores, ScoreError, ScoreOptions, score_episodes, score_many};
pub use query::{PreviousExecuted, QueryValues};
