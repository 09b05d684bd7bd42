//! The daemon's side of the VLM task-progress monitor (`sentinel-vlm`): one monitor for the
//! daemon, reference frames per task, and per episode a handle that takes frames, is ticked at
//! each check and fills the verdict's VLM fields. Every call on the check path returns at once:
//! queries, JPEG encoding and HTTP run on the monitor's own threads.

use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use sentinel_core::vlm::{VlmRecord, VlmReply};
use sentinel_core::wire::{FrameHeader, Verdict, error_code, verdict_flags};
use sentinel_vlm::{
    EpisodeInfo, Frame, ReferenceFrames, VlmConfig, VlmEpisodeMonitor, VlmError, VlmMonitor, references_from_recordings,
};

use crate::config::{Combine, SentineldVlmSection};
use crate::refusal::Refusal;

/// Why the VLM monitor could not start.
#[derive(Debug, thiserror::Error)]
pub enum VlmStartError {
    /// The VLM config file, its key variable, or the runtime.
    #[error("{}", monitor_message(path, cause))]
    Monitor {
        /// The VLM config file.
        path: PathBuf,
        /// The cause (names the bad key or the unset variable): part of the message, not a
        /// `source`, so that the daemon's one-line report (the chain joined by `: `) says it once.
        cause: VlmError,
    },
}

impl VlmStartError {
    /// Whether the VLM config file itself is at fault (unreadable, bad TOML, a bad value): a
    /// configuration error, like a bad `sentineld.toml`.
    pub fn is_config_file(&self) -> bool {
        matches!(self, VlmStartError::Monitor { cause: VlmError::File(_), .. })
    }
}

/// `vlm.config: ` and the cause, which names the file when it is the file's fault; else the
/// file first.
fn monitor_message(path: &Path, cause: &VlmError) -> String {
    match cause {
        VlmError::File(e) => format!("vlm.config: {e}"),
        other => format!("vlm.config {}: {other}", path.display()),
    }
}

/// The daemon's VLM monitor and what it shares between episodes.
pub struct VlmHub {
    monitor: VlmMonitor,
    section: SentineldVlmSection,
    references: HashMap<String, Arc<ReferenceFrames>>,
    ended: VecDeque<(u64, String, Arc<VlmEpisodeMonitor>)>,
}

/// The daemon's side of one watched episode: the monitor's handle for it and how its verdicts
/// combine the VLM's alarm with STAC's.
pub struct VlmLinkEpisode {
    /// The monitor's episode handle (shared with the recorder and the ended-episodes list).
    pub episode: Arc<VlmEpisodeMonitor>,
    combine: Combine,
    k: u64,
    /// `answered_unix_ns` of the last answer published on the event stream.
    announced_ns: std::cell::Cell<u64>,
}

/// A VLM answer not yet published on the event stream ([`VlmLinkEpisode::new_answer`]).
#[derive(Debug, Clone, PartialEq)]
pub struct VlmAnswerNote {
    /// The monitor's state after it (a [`sentinel_core::wire::vlm_status`] code).
    pub state: u32,
    /// Whether the VLM half of the alarm is raised.
    pub alarm: bool,
    /// Unix time in nanoseconds of the answer.
    pub answered_unix_ns: u64,
    /// The answer's text (its error when it has none).
    pub text: String,
}

impl VlmHub {
    /// Starts the monitor when `section.config` names a file (reads the file and the API key
    /// variable it names), and reads the reference frames of every task whose prompts need them.
    pub fn start(section: &SentineldVlmSection, recording_dir: Option<&Path>) -> Result<Option<VlmHub>, VlmStartError> {
        let Some(path) = crate::config::optional_dir(&section.config) else { return Ok(None) };
        let err = |cause| VlmStartError::Monitor { path: path.to_path_buf(), cause };
        let config = VlmConfig::load(path).map_err(err)?;
        let references = load_references(&config, section, recording_dir);
        let monitor = VlmMonitor::start(config).map_err(err)?;
        tracing::info!(
            config = %path.display(),
            provider = ?monitor.config().provider.kind,
            model = monitor.config().provider.model,
            tasks_with_references = references.len(),
            "VLM monitor started"
        );
        Ok(Some(VlmHub { monitor, section: section.clone(), references, ended: VecDeque::new() }))
    }

    /// Begins watching an episode. `Err` says why the VLM cannot watch it (the episode then runs
    /// with STAC alone).
    pub fn begin(
        &self,
        task: &str,
        description: &str,
        time_limit_s: Option<f64>,
        rate_hz: f64,
        k: usize,
    ) -> Result<VlmLinkEpisode, VlmError> {
        let info = EpisodeInfo {
            task: task.to_owned(),
            description: description.to_owned(),
            time_limit_s: time_limit_s.unwrap_or(0.0),
            rate_hz,
            k,
            references: self.references.get(task).cloned().unwrap_or_default(),
        };
        let episode = self.monitor.begin(info)?;
        Ok(VlmLinkEpisode {
            episode: Arc::new(episode),
            combine: self.section.combine_of(task),
            k: k as u64,
            announced_ns: std::cell::Cell::new(0),
        })
    }

    /// Remembers an ended episode so clients can still fetch its answers.
    pub fn ended(&mut self, id: u64, task: &str, episode: Arc<VlmEpisodeMonitor>) {
        if self.section.keep_ended == 0 {
            return;
        }
        while self.ended.len() >= self.section.keep_ended {
            self.ended.pop_front();
        }
        self.ended.push_back((id, task.to_owned(), episode));
    }

    /// An ended episode's task and handle, if still kept.
    pub fn ended_episode(&self, id: u64) -> Option<(&str, &VlmEpisodeMonitor)> {
        self.ended.iter().rev().find(|(e, _, _)| *e == id).map(|(_, task, e)| (task.as_str(), &**e))
    }

    /// The provider's name as the VLM config writes it (`openai`, `openai_compatible`,
    /// `anthropic`, `gemini`), for the metrics' `provider` label.
    pub fn provider_name(&self) -> String {
        serde_json::to_value(self.monitor.config().provider.kind)
            .ok()
            .and_then(|v| v.as_str().map(str::to_owned))
            .unwrap_or_else(|| format!("{:?}", self.monitor.config().provider.kind))
    }

    /// How long the recorder waits for a query in flight at END.
    pub fn answer_wait_s(&self) -> f64 {
        self.section.answer_wait_s
    }

    /// The monitor for `STATUS_DETAIL`: provider kind, model and how many ended episodes are
    /// kept (never the key, nor the base URL, which may carry credentials).
    pub fn status_json(&self) -> serde_json::Value {
        let p = &self.monitor.config().provider;
        serde_json::json!({
            "provider": format!("{:?}", p.kind),
            "model": p.model,
            "ended_kept": self.ended.len(),
        })
    }
}

impl VlmLinkEpisode {
    /// Hands an RGB frame to the monitor: its pixels are copied once, out of the client's
    /// shared memory into shared ownership, and returned so that the recording keeps the same
    /// bytes instead of a copy of its own. `None` for other channel counts (not for the VLM,
    /// nor recorded).
    pub fn frame(&self, header: &FrameHeader, pixels: &[u8]) -> Option<Arc<[u8]>> {
        if header.channels != 3 {
            return None;
        }
        let shared: Arc<[u8]> = Arc::from(pixels);
        match Frame::new(header.height as usize, header.width as usize, shared.clone()) {
            Ok(frame) => {
                if let Err(e) = self.episode.frame(header.step as i64, frame) {
                    tracing::debug!(error = %e, "frame not for the VLM");
                }
            }
            Err(e) => tracing::debug!(error = %e, "frame not for the VLM"),
        }
        Some(shared)
    }

    /// At a scored check: lets the schedule fire (query `q` is environment step `q * k`) and fills
    /// the verdict's VLM fields and the combined alarm. Never waits.
    pub fn on_check(&self, query_index: u64, verdict: &mut Verdict) {
        self.episode.tick(query_index.saturating_mul(self.k).min(i64::MAX as u64) as i64);
        let status = self.episode.status();
        verdict.vlm_status = status.state.into();
        verdict.vlm_answer_unix_ns = status.answered_unix_ns;
        verdict.flags |= verdict_flags::VLM;
        if status.alarm {
            verdict.flags |= verdict_flags::VLM_ALARM;
        }
        let stac =
            verdict.flags & verdict_flags::UNCALIBRATED == 0 && verdict.alarm_mask & verdict.alarm_detectors != 0;
        let alarm = match self.combine {
            Combine::Or => stac || status.alarm,
            Combine::And => stac && status.alarm,
        };
        if alarm {
            verdict.flags |= verdict_flags::ALARM;
        } else {
            verdict.flags &= !verdict_flags::ALARM;
        }
    }
}

impl VlmLinkEpisode {
    /// The monitor's latest answer when it is newer than the last one this returned (for the
    /// event stream), read from `verdict`, which [`VlmLinkEpisode::on_check`] filled: no second
    /// look at the monitor's status per check. Copies the answer's text, so it allocates, but
    /// only once per answer: the monitor answers a few times per episode at most.
    pub fn new_answer(&self, verdict: &Verdict) -> Option<VlmAnswerNote> {
        let answered = verdict.vlm_answer_unix_ns;
        if verdict.flags & verdict_flags::VLM == 0 || answered == 0 || answered == self.announced_ns.get() {
            return None;
        }
        self.announced_ns.set(answered);
        let queries = self.episode.answers();
        let answer = queries.last().and_then(|q| q.answers.last());
        let text = answer.and_then(|a| a.text.clone().or_else(|| a.error.clone())).unwrap_or_default();
        Some(VlmAnswerNote {
            state: verdict.vlm_status,
            alarm: verdict.flags & verdict_flags::VLM_ALARM != 0,
            answered_unix_ns: answered,
            text,
        })
    }
}

/// The record of an episode's answers so far.
pub fn record_of(task: &str, episode: &VlmEpisodeMonitor) -> VlmRecord {
    VlmRecord::new(task, episode.status(), episode.answers())
}

/// The JSON answer to a `VLM_ANSWERS` request.
pub fn reply(episode_id: u64, found: Result<(&str, &VlmEpisodeMonitor, bool), Refusal>) -> Vec<u8> {
    let reply = match found {
        Ok((task, episode, open)) => {
            VlmReply { error: 0, message: String::new(), episode_id, open, record: Some(record_of(task, episode)) }
        }
        Err(refusal) => {
            VlmReply { error: refusal.wire_code(), message: refusal.message, episode_id, open: false, record: None }
        }
    };
    serde_json::to_vec(&reply).unwrap_or_else(|e| {
        format!(
            r#"{{"error":{},"message":"cannot encode the answers: {e}","episode_id":{episode_id}}}"#,
            error_code::INTERNAL
        )
        .into_bytes()
    })
}

/// Reference frames of every task whose prompts need them, from its recorded successful episodes.
fn load_references(
    config: &VlmConfig,
    section: &SentineldVlmSection,
    recording_dir: Option<&Path>,
) -> HashMap<String, Arc<ReferenceFrames>> {
    let needs = |task: &str| {
        config.task_settings(task).variants.iter().any(|v| v.needs_success_video() || v.needs_goal_images())
    };
    let root = crate::config::optional_dir(&section.references_dir).or(recording_dir);
    // Tasks named anywhere, plus every task folder of the references root (for `[task]` defaults).
    let mut tasks: Vec<String> = config.tasks.keys().chain(section.tasks.keys()).cloned().collect();
    if let Some(root) = root
        && let Ok(entries) = std::fs::read_dir(root)
    {
        tasks.extend(entries.flatten().filter(|e| e.path().is_dir()).filter_map(|e| e.file_name().into_string().ok()));
    }
    tasks.sort();
    tasks.dedup();
    let mut out = HashMap::new();
    for task in tasks.into_iter().filter(|t| needs(t)) {
        let dir = match section.tasks.get(&task).and_then(|t| t.references_dir.clone()) {
            Some(d) => d,
            None => match root {
                Some(r) => r.join(&task),
                None => continue,
            },
        };
        let (references, episodes) = references_from_recordings(&dir, &task, section.reference_episodes);
        if episodes == 0 {
            tracing::warn!(task, dir = %dir.display(), "no successful episode with frames: the task's reference prompts cannot run");
            continue;
        }
        tracing::info!(task, episodes, dir = %dir.display(), "VLM reference frames loaded");
        out.insert(task, Arc::new(references));
    }
    out
}
