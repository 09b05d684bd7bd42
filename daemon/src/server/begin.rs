//! BEGIN, step by step: the request decoded and validated ([`BeginRequest::decode`]), the
//! catalog's policy for the task ([`CatalogPolicy`]), admission by cost, the client, the
//! episode id, the recording and its metadata, the VLM monitor; then the episode is open.

use std::path::PathBuf;
use std::time::Instant;

use sentinel_core::episode::EpisodeMeta;
use sentinel_core::score::Detector;
use sentinel_core::wire::{ControlRequest, ControlResponse, ErrorCode, control_flags, decode_text, encode_text};

use super::catalog_policy::CatalogPolicy;
use super::{ClientState, Daemon, unix_nanos};
use crate::admission::EpisodeCost;
use crate::config::LimitsConfig;
use crate::episode_record::EpisodeRecord;
use crate::episode_state::{EpisodeSetup, EpisodeState};
use crate::recorder::{Recorder, Recording};
use crate::refusal::Refusal;
use crate::vlm_link::VlmLinkEpisode;

/// A task or scalar name: `[A-Za-z0-9_.-]+`, not starting with `.` (it becomes a file name).
fn plain_name(name: &str) -> bool {
    let plain = |c: char| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.');
    !name.is_empty() && !name.starts_with('.') && name.chars().all(plain)
}

/// The text of a fixed-size wire field, refused (`bad_request` naming `name`) instead of cut:
/// the text ends at the first NUL and only NUL padding may follow it (a NUL inside the text
/// would silently shorten it), it is UTF-8, and it holds no control character (`\t` and
/// `\n` only where `lines` allows them: the description).
fn field_text<'a>(field: &'a [u8], name: &str, lines: bool) -> Result<&'a str, Refusal> {
    let end = field.iter().position(|&b| b == 0).unwrap_or(field.len());
    if let Some(at) = field[end..].iter().position(|&b| b != 0) {
        return Err(Refusal::bad_request(format!(
            "{name}: a NUL byte at offset {end} is followed by more text (byte {}): the field must end at its first NUL",
            end + at
        )));
    }
    let text = decode_text(field).map_err(|e| Refusal::bad_request(format!("{name}: {e}")))?;
    let allowed = |c: char| lines && matches!(c, '\t' | '\n');
    if let Some((at, c)) = text.char_indices().find(|&(_, c)| c.is_control() && !allowed(c)) {
        return Err(Refusal::bad_request(format!(
            "{name}: control character U+{:04X} at byte {at} is not allowed",
            c as u32
        )));
    }
    Ok(text)
}

/// A BEGIN request decoded and checked on its own (before the catalog is asked).
pub(super) struct BeginRequest {
    /// The task name (plain: it becomes a file name).
    pub task: String,
    /// The task description (may be empty).
    pub description: String,
    /// One plain, unique name per scalar (`s0, s1, ...` when the request names none).
    pub scalars: Vec<String>,
    /// h.
    pub h: usize,
    /// k.
    pub k: usize,
    /// B.
    pub b: usize,
    /// |A|.
    pub a: usize,
    /// S.
    pub s: usize,
    /// The client's rate, when it gave one (> 0).
    pub rate_hz: Option<f64>,
    /// The client's time limit, when it gave one (> 0).
    pub time_limit_s: Option<f64>,
}

impl BeginRequest {
    /// Decodes the texts and checks names, numbers, the per-dimension `limits` and the
    /// shape's own rules (B >= 2, |A| >= 1, 0 < k < h), in that order.
    pub fn decode(r: &ControlRequest, limits: &LimitsConfig) -> Result<BeginRequest, Refusal> {
        let text = |field: &[u8], name: &str| field_text(field, name, false).map(str::to_owned);
        let task = text(&r.task, "task")?;
        // The name becomes a file name (task settings, recordings): no separators, no dot files.
        if !plain_name(&task) {
            return Err(Refusal::bad_request(format!(
                "task name {task:?} must be [A-Za-z0-9_.-]+, not starting with '.'"
            )));
        }
        // 0 means "not given"; anything else must be a finite, positive number.
        for (name, value) in [("time_limit_s", r.time_limit_s), ("rate_hz", r.rate_hz)] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(Refusal::bad_request(format!("{name} = {value} must be finite and >= 0 (0: none)")));
            }
        }
        let description = field_text(&r.description, "description", true)?.to_owned();
        let names_text = text(&r.scalar_names, "scalar_names")?;
        let (h, k, b, a, s) = (
            r.horizon as usize,
            r.exec_horizon as usize,
            r.batch as usize,
            r.action_dim as usize,
            r.scalar_count as usize,
        );
        Refusal::check_limits(limits, b, h, a, s)?;
        if b < 2 || a == 0 || k == 0 || k >= h {
            return Err(Refusal::bad_request(format!(
                "need B >= 2, |A| >= 1, 0 < k < h; got B={b} |A|={a} h={h} k={k}"
            )));
        }
        let scalars: Vec<String> = if names_text.is_empty() {
            (0..s).map(|i| format!("s{i}")).collect()
        } else {
            names_text.split(',').map(str::to_owned).collect()
        };
        if scalars.len() != s {
            return Err(Refusal::bad_request(format!("{} scalar names for scalar_count {s}", scalars.len())));
        }
        // Scalar names become detector names and recorded column names: plain, and unique.
        for (i, name) in scalars.iter().enumerate() {
            if !plain_name(name) {
                return Err(Refusal::bad_request(format!(
                    "scalar name {name:?} must be [A-Za-z0-9_.-]+, not starting with '.'"
                )));
            }
            if scalars[..i].contains(name) {
                return Err(Refusal::bad_request(format!("scalar name {name:?} given twice")));
            }
        }
        let positive = |v: f64| (v.is_finite() && v > 0.0).then_some(v);
        Ok(BeginRequest {
            task,
            description,
            scalars,
            h,
            k,
            b,
            a,
            s,
            rate_hz: positive(r.rate_hz),
            time_limit_s: positive(r.time_limit_s),
        })
    }

    /// The recording's `episode.json` metadata for episode `id` at `rate_hz`.
    fn recording_meta(&self, id: u64, rate_hz: f64) -> EpisodeMeta {
        let mut meta = EpisodeMeta::new(self.task.clone(), self.h, self.k, self.a, rate_hz);
        meta.description = (!self.description.is_empty()).then(|| self.description.clone());
        meta.time_limit_s = self.time_limit_s;
        meta.scalars = self.scalars.clone();
        meta.extra.insert("episode_id".into(), serde_json::json!(format!("{id:016x}")));
        meta.extra.insert("recorded_by".into(), serde_json::json!("sentineld"));
        meta
    }
}

impl Daemon {
    /// BEGIN: opens an episode, or says why not.
    pub(super) fn begin(&mut self, r: &ControlRequest, response: &mut ControlResponse) -> Result<(), Refusal> {
        if self.shutting_down {
            return Err(Refusal::new(ErrorCode::ShuttingDown, "sentineld is shutting down"));
        }
        if self.episodes.len() >= self.config.service.max_episodes {
            return Err(Refusal::new(
                ErrorCode::Capacity,
                format!("{} episodes open (service.max_episodes)", self.episodes.len()),
            ));
        }
        let request = BeginRequest::decode(r, &self.config.limits)?;
        let policy = CatalogPolicy::resolve(&self.catalog, &request)?;
        let cost = self.admit(&request, &policy)?;
        let scoring = policy.scoring(&request);
        self.register_client(r)?;
        let id = self.next_episode_id();
        let rate_hz = request.rate_hz.or(policy.plan.rate_hz).unwrap_or(10.0);
        let recording = self.open_recording(&request, id, rate_hz)?;
        let uncalibrated = scoring.rule.is_none();
        let vlm = self.begin_vlm(&request, rate_hz);
        if vlm.is_some() {
            response.flags |= control_flags::VLM;
        }
        let BeginRequest { task, b, s, .. } = &request;
        let thresholds = scoring.thresholds;
        let setup = EpisodeSetup {
            id,
            client: r.node_id(),
            task: task.clone(),
            geometry: policy.geometry,
            batch: *b,
            scalar_count: *s,
        };
        let slot_names = Detector::slot_names(&request.scalars);
        let vlm_episode = vlm.as_ref().map(|v| v.episode.clone());
        let metrics = self.metrics.episode_begun(id, task, &slot_names, &thresholds, vlm_episode);
        let record = EpisodeRecord::new(self.alarms.begun(task, &slot_names, uncalibrated), metrics);
        let mut state = EpisodeState::new(setup, scoring, recording, record);
        state.set_compute(&self.compute);
        state.vlm = vlm;
        self.episodes.insert(id, state);
        self.admitted.insert(id, cost.memory_bytes());
        self.open_bytes += cost.memory_bytes();
        self.episodes_begun += 1;
        response.episode_id = id;
        if uncalibrated {
            response.flags |= control_flags::UNCALIBRATED;
        }
        if let (true, Some(problem)) = (uncalibrated, &policy.plan.calibration_problem) {
            // Loud: the task was meant to be calibrated. The message travels with the success.
            tracing::error!(
                episode = format!("{id:016x}"),
                task,
                problem,
                "episode begun UNCALIBRATED: its calibration file is rejected"
            );
            encode_text(&mut response.message, &format!("uncalibrated: {problem}"));
        }
        let (h, k, a) = (request.h, request.k, request.a);
        tracing::info!(episode = format!("{id:016x}"), task, b, h, k, a, pid = r.pid, uncalibrated, "episode begun");
        Ok(())
    }

    /// Admission by cost (`crate::admission`): the memory the episode holds while open and the
    /// compute of its worst check, against the `[limits]` budgets; then the STAC workspace,
    /// allocated infallibly later, is made sure of with `try_reserve`.
    fn admit(&self, request: &BeginRequest, policy: &CatalogPolicy) -> Result<EpisodeCost, Refusal> {
        let BeginRequest { b, h, a, s, .. } = *request;
        let recording_bytes = self.recorder_of(&request.task).map_or(0, |rec| rec.layout(b, h * a, s).memory_bytes());
        let dim = policy.geometry.dim() as u64;
        let cost = crate::admission::episode_cost(b as u64, h as u64, a as u64, dim, recording_bytes);
        crate::admission::admit(&cost, &self.config.limits, self.open_bytes)
            .map_err(|m| Refusal::new(ErrorCode::LimitExceeded, m))?;
        let mut probe: Vec<u8> = Vec::new();
        if probe.try_reserve_exact(cost.workspace_bytes as usize).is_err() {
            return Err(Refusal::new(
                ErrorCode::LimitExceeded,
                format!("cannot allocate {} bytes for the STAC workspace", cost.workspace_bytes),
            ));
        }
        Ok(cost)
    }

    /// The recorder, when `task` is recorded.
    fn recorder_of(&self, task: &str) -> Option<&Recorder> {
        self.recorder.as_ref().filter(|_| self.config.records(task))
    }

    /// Registers a client that skipped HELLO (served, but without wake-ups), within
    /// `service.max_clients`.
    fn register_client(&mut self, r: &ControlRequest) -> Result<(), Refusal> {
        let client = r.node_id();
        if !self.clients.contains_key(&client) {
            if self.clients.len() >= self.config.service.max_clients {
                return Err(self.clients_full());
            }
            self.clients
                .insert(client, ClientState { pid: r.pid, notifier: None, held: 0, registered: Instant::now() });
        }
        Ok(())
    }

    /// A new episode id: this daemon's instance in the high 32 bits, a counter (never 0) in
    /// the low ones, so that [`Daemon::episode_gone`] can tell ended ids from unknown ones.
    fn next_episode_id(&mut self) -> u64 {
        let id = ((self.instance as u64) << 32) | self.next_counter as u64;
        self.next_counter = self.next_counter.wrapping_add(1).max(1);
        id
    }

    /// The episode's recording under `<dir>/<task>/<unix ms>-<id>/`, when its task is recorded.
    fn open_recording(&self, request: &BeginRequest, id: u64, rate_hz: f64) -> Result<Option<Recording>, Refusal> {
        let Some(recorder) = self.recorder_of(&request.task) else { return Ok(None) };
        let millis = unix_nanos() / 1_000_000;
        let dir: PathBuf = self.config.recording.dir.join(&request.task).join(format!("{millis}-{id:016x}"));
        let meta = request.recording_meta(id, rate_hz);
        recorder
            .open(id, dir, meta, request.b)
            .map(Some)
            .map_err(|e| Refusal::new(ErrorCode::LimitExceeded, e.to_string()))
    }

    /// The VLM monitor's link, when the daemon runs one and it can watch the episode (else the
    /// episode runs with STAC alone, which is logged).
    fn begin_vlm(&self, request: &BeginRequest, rate_hz: f64) -> Option<VlmLinkEpisode> {
        let hub = self.vlm.as_ref()?;
        let task = &request.task;
        match hub.begin(task, &request.description, request.time_limit_s, rate_hz, request.k) {
            Ok(v) => Some(v),
            Err(e) => {
                tracing::warn!(task, error = %e, "episode runs without the VLM monitor");
                None
            }
        }
    }
}
