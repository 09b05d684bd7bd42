//! What the daemon reads: the VLM state of an episode (with its wire code) and the recorded answers.

use sentinel_core::prompts::{Assessment, PromptVariant};
use serde::{Deserialize, Serialize};

/// The VLM half of a verdict. Wire codes (`u32::from`): 0 none, 1 pending, 2 ok, 3 failure,
/// 4 unavailable, 5 unparsable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[repr(u32)]
pub enum VlmState {
    /// No query yet (or the VLM is off).
    #[default]
    None = 0,
    /// The first query is in flight.
    Pending = 1,
    /// The latest query says the robot is making progress.
    Ok = 2,
    /// The latest query says the robot is failing.
    Failure = 3,
    /// The latest query got no answer (timeouts, errors, retries spent).
    Unavailable = 4,
    /// The latest query's answer had no readable "Overall assessment".
    Unparsable = 5,
}

impl VlmState {
    /// The name used in verdicts and JSON.
    pub fn name(self) -> &'static str {
        match self {
            VlmState::None => "none",
            VlmState::Pending => "pending",
            VlmState::Ok => "ok",
            VlmState::Failure => "failure",
            VlmState::Unavailable => "unavailable",
            VlmState::Unparsable => "unparsable",
        }
    }
}

impl std::fmt::Display for VlmState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl From<VlmState> for u32 {
    fn from(state: VlmState) -> u32 {
        state as u32
    }
}

/// A wire code outside 0..=5.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("VLM state code {0} is not one of 0 none, 1 pending, 2 ok, 3 failure, 4 unavailable, 5 unparsable")]
pub struct UnknownStateCode(pub u32);

impl TryFrom<u32> for VlmState {
    type Error = UnknownStateCode;
    fn try_from(code: u32) -> Result<VlmState, UnknownStateCode> {
        Ok(match code {
            0 => VlmState::None,
            1 => VlmState::Pending,
            2 => VlmState::Ok,
            3 => VlmState::Failure,
            4 => VlmState::Unavailable,
            5 => VlmState::Unparsable,
            other => return Err(UnknownStateCode(other)),
        })
    }
}

/// An episode's VLM status, copied out under a very short lock.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct VlmStatus {
    /// The latest finished query's decision (`Pending` only before the first one finishes).
    pub state: VlmState,
    /// Whether a query is in flight now.
    pub in_flight: bool,
    /// The episode time (s) the latest finished query asked about.
    pub answered_at_s: Option<f64>,
    /// Whether any finished query counted as a failure (latched: the VLM half of the alarm).
    pub alarm: bool,
    /// The episode time (s) of the first query that counted as a failure (the detection time).
    pub alarm_at_s: Option<f64>,
    /// Queries finished.
    pub queries: u32,
    /// Model requests started (what the per-episode budget counts).
    pub calls: u32,
    /// Answers without a readable assessment so far (flagged even when they count as failure).
    pub unparsable_answers: u32,
}

/// One prompt variant's answer, kept for the recording and for display.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VlmAnswer {
    /// The prompt.
    pub variant: PromptVariant,
    /// The model asked.
    pub model: String,
    /// Images attached.
    pub images: usize,
    /// The full answer (the chain of thought), when one came.
    pub text: Option<String>,
    /// The parsed assessment (`None`: no answer, or unparsable).
    pub assessment: Option<Assessment>,
    /// Why no answer came (redacted), when none did.
    pub error: Option<String>,
    /// HTTP attempts made.
    pub attempts: u32,
    /// Seconds from the first attempt to the answer or giving up.
    pub latency_s: f64,
}

/// One query: its time, the video it showed, every variant's answer and the decision.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VlmQueryRecord {
    /// 0-based index within the episode.
    pub index: u32,
    /// The environment step asked about.
    pub step: i64,
    /// The episode time asked about ({TIME} in the prompt).
    pub time_s: f64,
    /// The environment steps of the current video's frames.
    pub video_steps: Vec<i64>,
    /// The decision (majority vote over `answers`).
    pub state: VlmState,
    /// Whether the decision counts as a failure for the alarm.
    pub counts_as_failure: bool,
    /// Each prompt variant's answer, in the configured order.
    pub answers: Vec<VlmAnswer>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wire_codes_round_trip() {
        let all = [
            VlmState::None,
            VlmState::Pending,
            VlmState::Ok,
            VlmState::Failure,
            VlmState::Unavailable,
            VlmState::Unparsable,
        ];
        for (code, state) in all.into_iter().enumerate() {
            assert_eq!(u32::from(state), code as u32);
            assert_eq!(VlmState::try_from(code as u32), Ok(state));
        }
        assert_eq!(VlmState::try_from(6), Err(UnknownStateCode(6)));
        assert_eq!(serde_json::to_string(&VlmState::Unparsable).unwrap(), "\"unparsable\"");
    }
}
