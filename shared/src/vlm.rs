//! The VLM monitor's answers as the daemon, the clients and the offline tools see them: the state
//! of an episode (with its wire code), each query's record (the model's full chain of thought),
//! `vlm.json`, the optional file of an episode recording that holds them, and the names
//! of the prompt variants and of the model's assessments they record.
//!
//! The monitor itself is the `sentinel-vlm` crate; these types live here so that `sentinel
//! evaluate` and the clients read recordings and replies without depending on it.

use std::path::Path;

use serde::{Deserialize, Serialize};

/// Which prompt template to ask the model with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PromptVariant {
    /// The paper's main prompt: the video I_0, I_{nu k}, ..., I_t.
    VideoQa,
    /// The baseline: only the newest frame I_t.
    ImageQa,
    /// Video QA plus a video of a successful rollout of the same task.
    VideoQaSuccessVideo,
    /// Video QA plus images of the scene at the end of successful rollouts.
    VideoQaGoalImages,
}

impl PromptVariant {
    /// Every variant, in the paper's order.
    pub const ALL: [PromptVariant; 4] = [
        PromptVariant::VideoQa,
        PromptVariant::ImageQa,
        PromptVariant::VideoQaSuccessVideo,
        PromptVariant::VideoQaGoalImages,
    ];

    /// The name used in configuration files and recordings.
    pub fn name(self) -> &'static str {
        match self {
            PromptVariant::VideoQa => "video_qa",
            PromptVariant::ImageQa => "image_qa",
            PromptVariant::VideoQaSuccessVideo => "video_qa_success_video",
            PromptVariant::VideoQaGoalImages => "video_qa_goal_images",
        }
    }

    /// Whether the query attaches the whole video (false: only the newest frame).
    pub fn sends_video(self) -> bool {
        !matches!(self, PromptVariant::ImageQa)
    }

    /// Whether the query needs a reference video of a successful rollout.
    pub fn needs_success_video(self) -> bool {
        matches!(self, PromptVariant::VideoQaSuccessVideo)
    }

    /// Whether the query needs reference images of successfully completed tasks.
    pub fn needs_goal_images(self) -> bool {
        matches!(self, PromptVariant::VideoQaGoalImages)
    }
}

impl std::fmt::Display for PromptVariant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The model's overall classification of the episode so far.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Assessment {
    /// The robot is in progress (or done).
    Ok,
    /// The robot is failing at the task.
    Failure,
}

/// The file of an episode recording holding the VLM answers.
pub const VLM_FILE: &str = "vlm.json";
/// The `format` of [`VlmRecord`].
pub const VLM_FORMAT: &str = "sentinel.vlm.v1";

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
    /// Unix time (ns) when the latest query finished; 0 before the first one.
    #[serde(default)]
    pub answered_unix_ns: u64,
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

/// Everything the VLM monitor said about one episode: `vlm.json` in a recording, and the body of
/// the daemon's answer to a client asking for the answers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VlmRecord {
    /// [`VLM_FORMAT`].
    pub format: String,
    /// The task.
    pub task: String,
    /// The status after the last finished query.
    pub status: VlmStatus,
    /// Every finished query, in order.
    pub queries: Vec<VlmQueryRecord>,
}

/// The daemon's answer on `<prefix>/vlm` to [`crate::wire::op::VLM_ANSWERS`], sent as JSON bytes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VlmReply {
    /// 0 or a [`crate::wire::error_code`] (`unknown_episode`, `bad_request` when no VLM monitor
    /// runs, ...).
    pub error: u32,
    /// Why, when `error` is not 0.
    #[serde(default)]
    pub message: String,
    /// The episode asked about.
    pub episode_id: u64,
    /// Whether the episode is still open (more answers may come).
    #[serde(default)]
    pub open: bool,
    /// The answers so far, when `error` is 0.
    #[serde(default)]
    pub record: Option<VlmRecord>,
}

/// Why `vlm.json` could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum VlmRecordError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// Not a VLM record (bad JSON, missing field, other format).
    #[error("{path}: {message}")]
    Invalid {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
}

impl VlmRecord {
    /// A record of `queries` with the final `status`.
    pub fn new(task: impl Into<String>, status: VlmStatus, queries: Vec<VlmQueryRecord>) -> VlmRecord {
        VlmRecord { format: VLM_FORMAT.to_owned(), task: task.into(), status, queries }
    }

    /// Reads `<episode dir>/vlm.json`; `Ok(None)` when the episode has none.
    pub fn load(episode_dir: &Path) -> Result<Option<VlmRecord>, VlmRecordError> {
        let path = episode_dir.join(VLM_FILE);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(source) => return Err(VlmRecordError::Io { path: path.display().to_string(), source }),
        };
        VlmRecord::from_json(&text, &path).map(Some)
    }

    /// Parses a record; `path` names it in errors.
    pub fn from_json(text: &str, path: &Path) -> Result<VlmRecord, VlmRecordError> {
        let invalid = |message: String| VlmRecordError::Invalid { path: path.display().to_string(), message };
        let record: VlmRecord = serde_json::from_str(text).map_err(|e| invalid(e.to_string()))?;
        if record.format != VLM_FORMAT {
            return Err(invalid(format!("format {:?}, expected {VLM_FORMAT:?}", record.format)));
        }
        Ok(record)
    }

    /// Writes `<episode dir>/vlm.json` atomically (a temporary file renamed into place).
    pub fn save(&self, episode_dir: &Path) -> Result<(), VlmRecordError> {
        let path = episode_dir.join(VLM_FILE);
        let tmp = episode_dir.join(format!(".{VLM_FILE}.partial-{}", std::process::id()));
        let io = |source, p: &Path| VlmRecordError::Io { path: p.display().to_string(), source };
        let text = serde_json::to_string_pretty(self).expect("VLM records serialise") + "\n";
        std::fs::write(&tmp, text).map_err(|e| io(e, &tmp))?;
        std::fs::rename(&tmp, &path).map_err(|e| io(e, &path))
    }

    /// The VLM alarm: the episode time of the first query that counted as a failure (its `time_s`,
    /// the time it asked about), `None` when none did.
    pub fn first_failure_s(&self) -> Option<f64> {
        self.queries.iter().find(|q| q.counts_as_failure).map(|q| q.time_s)
    }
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

    #[test]
    fn record_round_trips_and_names_the_first_failure() {
        let query = |index: u32, time_s: f64, state: VlmState| VlmQueryRecord {
            index,
            step: (time_s * 10.0) as i64,
            time_s,
            video_steps: vec![0, 8],
            state,
            counts_as_failure: state == VlmState::Failure,
            answers: vec![],
        };
        let record = VlmRecord::new(
            "pusht",
            VlmStatus::default(),
            vec![query(0, 5.0, VlmState::Ok), query(1, 9.5, VlmState::Failure), query(2, 12.0, VlmState::Failure)],
        );
        assert_eq!(record.first_failure_s(), Some(9.5));
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        assert!(VlmRecord::load(dir).unwrap().is_none(), "no vlm.json: no record");
        record.save(dir).unwrap();
        assert_eq!(VlmRecord::load(dir).unwrap(), Some(record));
        std::fs::write(dir.join(VLM_FILE), r#"{"format": "other"}"#).unwrap();
        let e = VlmRecord::load(dir).unwrap_err().to_string();
        assert!(e.contains("vlm.json"), "{e}");
    }
}
