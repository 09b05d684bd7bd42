//! Asking about a recorded episode, outside the daemon (`sentinel vlm EPISODE [--at SECONDS]`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use sentinel_core::episode::Episode;

use crate::config::VlmConfig;
use crate::error::VlmError;
use crate::frames::{self, Frame, StampedFrame};
use crate::query::{self, EpisodeInfo, QueryInput, ReferenceFrames};
use crate::secret::ApiKey;
use crate::status::VlmQueryRecord;
use crate::transport::{GlobalLimits, Transport};

/// Asks the configured model, once (every prompt variant of the task), about the recorded `frames`
/// (steps increasing) at episode time `at_s` (`None`: the newest frame's time). The video is built
/// as in the daemon: one frame per nu * k steps up to `at_s`, and the newest. Blocks until the
/// answers are in (retries and timeouts as configured); the key is read from `provider.api_key_env`.
pub fn ask_once(
    config: &VlmConfig,
    info: &EpisodeInfo,
    frames: &[StampedFrame],
    at_s: Option<f64>,
) -> Result<VlmQueryRecord, VlmError> {
    let key = config.provider.api_key()?;
    ask_once_with_key(config, key, info, frames, at_s)
}

/// As [`ask_once`], with the key given rather than read from the environment.
pub fn ask_once_with_key(
    config: &VlmConfig,
    key: Option<ApiKey>,
    info: &EpisodeInfo,
    frames: &[StampedFrame],
    at_s: Option<f64>,
) -> Result<VlmQueryRecord, VlmError> {
    config.validate()?;
    let task = &config.task_for(&info.task);
    info.validate(task)?;
    let newest = frames.last().ok_or(VlmError::Episode { field: "frames", message: "holds no frame".into() })?;
    let step = match at_s {
        None => newest.step,
        Some(t) if t.is_finite() && t >= 0.0 => (t * info.rate_hz + 1e-6).floor() as i64,
        Some(t) => {
            return Err(VlmError::Episode { field: "at", message: format!("{t} s is not a time in the episode") });
        }
    };
    let video = frames::video_of(frames, info.stride(task), step, task.max_frames);
    if video.is_empty() {
        return Err(VlmError::Episode { field: "at", message: format!("no frame at or before step {step}") });
    }
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(VlmError::Runtime)?;
    let _guard = runtime.enter();
    let limits = Arc::new(GlobalLimits::new(&config.limits));
    let transport = Transport::new(config.provider.clone(), config.retry.clone(), key, limits)?;
    let time_s = step as f64 / info.rate_hz;
    let input = QueryInput { index: 0, step, time_s, video };
    let cache = Mutex::new(HashMap::new());
    Ok(runtime.block_on(query::run_query(&transport, task, info, &cache, input)))
}

/// Reference frames from the newest `most` successful recorded episodes of `task` in `dir` (episode
/// folders directly inside, as `sentineld` records them under `<recording dir>/<task>/`), and how
/// many episodes they came from. Unreadable folders, other tasks, failed or unlabelled episodes and
/// episodes without frames are skipped.
pub fn references_from_recordings(dir: &Path, task: &str, most: usize) -> (ReferenceFrames, usize) {
    let Ok(entries) = std::fs::read_dir(dir) else { return (ReferenceFrames::default(), 0) };
    let mut dirs: Vec<PathBuf> = entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_dir() && !p.file_name().is_some_and(|n| n.to_string_lossy().contains(".partial-")))
        .collect();
    dirs.sort(); // sentineld names recordings <unix ms>-<id>: newest last
    let mut rollouts = Vec::new();
    for path in dirs.iter().rev() {
        if rollouts.len() >= most {
            break;
        }
        let episode = match Episode::load(path) {
            Ok(e) => e,
            Err(e) => {
                tracing::debug!(dir = %path.display(), error = %e, "not a reference episode");
                continue;
            }
        };
        if episode.meta.task != task || episode.meta.success != Some(true) {
            continue;
        }
        let Some(recorded) = episode.frames else { continue };
        let rollout: Vec<Frame> = (0..recorded.len())
            .filter_map(|f| Frame::new(recorded.height, recorded.width, recorded.frame(f)).ok())
            .collect();
        if !rollout.is_empty() {
            rollouts.push(rollout);
        }
    }
    rollouts.reverse(); // oldest first: the success video is the oldest of the newest few
    (ReferenceFrames::from_successful_rollouts(&rollouts), rollouts.len())
}
