//! Sentinel's VLM task-progress monitor: asks a vision-language model, with the paper's Video QA
//! prompt (appendix B.4), whether the robot is failing at its task, without ever holding up the
//! control loop.
//!
//! The daemon embeds one [`VlmMonitor`] (its own tokio runtime threads) and, per episode, a
//! [`VlmEpisodeMonitor`] handle whose [`frame`](VlmEpisodeMonitor::frame), [`tick`](VlmEpisodeMonitor::tick),
//! [`status`](VlmEpisodeMonitor::status) and [`answers`](VlmEpisodeMonitor::answers) return at once:
//!
//! ```no_run
//! use std::sync::Arc;
//! use sentinel_vlm::{EpisodeInfo, Frame, ReferenceFrames, VlmConfig, VlmMonitor};
//!
//! let config = VlmConfig::load("config/vlm.toml".as_ref())?;
//! let monitor = VlmMonitor::start(config)?;
//! let episode = monitor.begin(EpisodeInfo {
//!     task: "pusht".into(),
//!     description: "push the gray T-shaped block onto the green T-shaped target".into(),
//!     time_limit_s: 30.0,
//!     rate_hz: 10.0,
//!     k: 8,
//!     references: Arc::new(ReferenceFrames::default()),
//! })?;
//! for step in 0..300 {
//!     let pixels = vec![0u8; 96 * 96 * 3]; // the camera's RGB frame
//!     episode.frame(step, Frame::new(96, 96, pixels)?)?;
//!     episode.tick(step);
//!     let vlm = episode.status(); // vlm.state, vlm.alarm, vlm.answered_at_s ...
//!     # let _ = vlm;
//! }
//! episode.end();
//! let answers = episode.answers(); // the full chain-of-thought answers, for the recording
//! # let _ = answers;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! Modules: [`config`] (TOML), [`prompts`] (the paper's prompt texts and the answer parser),
//! [`frames`] (the video and JPEG), [`providers`] (OpenAI Chat
//! Completions and compatible servers, Anthropic Messages, Gemini generateContent),
//! [`transport`] (limits, timeouts, retries), [`schedule`], [`ensemble`] (majority vote),
//! [`status`] (what the daemon reads), [`offline`] (one question about a recorded episode).

pub mod config;
pub mod ensemble;
pub mod error;
pub mod frames;
#[cfg(feature = "local-provider")]
pub mod local_provider;
mod monitor;
pub mod offline;
pub mod prompts;
pub mod providers;
mod query;
pub mod request;
pub mod schedule;
pub mod secret;
pub mod status;
pub mod transport;

pub use config::{ProviderKind, Schedule, TaskVlmConfig, UnparsablePolicy, VlmConfig};
pub use error::{FrameError, RequestError, VlmError};
pub use frames::{Frame, StampedFrame};
pub use monitor::{VlmEpisodeMonitor, VlmMonitor};
pub use offline::{ask_once, ask_once_with_key, references_from_recordings};
pub use query::{EpisodeInfo, ReferenceFrames};
pub use secret::ApiKey;
pub use sentinel_core::vlm::{Assessment, PromptVariant};
pub use status::{VlmAnswer, VlmQueryRecord, VlmState, VlmStatus};
