//! The event loop: control requests, checks, frames, housekeeping and shutdown.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use iceoryx2::active_request::ActiveRequest;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use sentinel_core::episode::EpisodeMeta;
use sentinel_core::stac::OverlapGeometry;
use sentinel_core::wire::{
    CheckHeader, ControlRequest, ControlResponse, MAX_DETECTORS, PROTOCOL_VERSION, Verdict, control_flags, decode_text,
    detector, encode_text, error_code, op, success_label,
};

use crate::catalog::TaskCatalog;
use crate::compute_stats::ComputeHistory;
use crate::config::{DaemonConfig, WakeMode, optional_dir};
use crate::episode_state::{CheckRefusal, CheckRequest, EpisodeScoring, EpisodeSetup, EpisodeState, first_bad_value};
use crate::liveness::LivenessWatcher;
use crate::ports::Ports;
use crate::recorder::{Recorder, Recording, VlmAnswers};
use crate::vlm_link::VlmHub;

type ControlRequestIn = ActiveRequest<ipc::Service, ControlRequest, (), ControlResponse, ()>;
type VlmRequestIn = ActiveRequest<ipc::Service, ControlRequest, (), [u8], ()>;

/// Flags set by signal handlers.
#[derive(Debug, Clone, Default)]
pub struct SignalFlags {
    /// SIGTERM or SIGINT.
    pub terminate: Arc<AtomicBool>,
    /// SIGHUP: reload calibrations.
    pub reload: Arc<AtomicBool>,
}

impl SignalFlags {
    /// Registers SIGTERM, SIGINT and SIGHUP.
    pub fn install() -> std::io::Result<SignalFlags> {
        let flags = SignalFlags::default();
        signal_hook::flag::register(signal_hook::consts::SIGTERM, flags.terminate.clone())?;
        signal_hook::flag::register(signal_hook::consts::SIGINT, flags.terminate.clone())?;
        signal_hook::flag::register(signal_hook::consts::SIGHUP, flags.reload.clone())?;
        Ok(flags)
    }
}

struct ClientState {
    pid: u32,
    notifier: Option<Notifier<ipc::Service>>,
    /// Previous requests of this client the daemon keeps borrowed.
    held: usize,
    registered: Instant,
}

/// The daemon's state, served by [`run`].
pub struct Daemon {
    config: DaemonConfig,
    ports: Ports,
    catalog: TaskCatalog,
    episodes: HashMap<u64, EpisodeState>,
    clients: HashMap<u128, ClientState>,
    instance: u32,
    next_counter: u32,
    history: ComputeHistory,
    checks_served: u64,
    episodes_begun: u64,
    frames_refused: u64,
    started: Instant,
    recorder: Option<Recorder>,
    liveness: LivenessWatcher,
    signals: SignalFlags,
    last_reload_scan: Instant,
    shutting_down: bool,
    vlm: Option<VlmHub>,
}

/// Why the daemon could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// Services.
    #[error(transparent)]
    Ports(#[from] crate::ports::PortsError),
    /// Calibration files.
    #[error(transparent)]
    Catalog(#[from] crate::catalog::CatalogError),
    /// Threads.
    #[error("cannot start a thread: {0}")]
    Thread(#[from] std::io::Error),
    /// WaitSet.
    #[error("iceoryx2 WaitSet: {0}")]
    WaitSet(String),
    /// The VLM monitor.
    #[error(transparent)]
    Vlm(#[from] crate::vlm_link::VlmStartError),
}

fn unix_nanos() -> u128 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0)
}

impl Daemon {
    /// Sets everything up: services, calibrations, the recorder and the liveness watcher.
    pub fn start(config: DaemonConfig, signals: SignalFlags) -> Result<(Daemon, Listener<ipc::Service>), StartError> {
        let catalog = TaskCatalog::load(optional_dir(&config.tasks.dir), optional_dir(&config.tasks.calibration_dir))?;
        let vlm = VlmHub::start(&config.vlm, optional_dir(&config.recording.dir))?;
        let (ports, wake) = Ports::create(&config)?;
        let recorder = match optional_dir(&config.recording.dir) {
            Some(_) => Some(Recorder::start(config.recording.queue)?),
            None => None,
        };
        let liveness =
            LivenessWatcher::start(ports.node.config().clone(), Duration::from_millis(config.service.liveness_ms))?;
        let instance = ((unix_nanos() as u64 ^ ((std::process::id() as u64) << 20)) as u32).max(1);
        tracing::info!(
            prefix = ports.names().prefix(),
            calibrated_tasks = catalog.calibrated_tasks(),
            recording = ?optional_dir(&config.recording.dir),
            wake = ?config.service.wake,
            vlm = vlm.is_some(),
            "sentineld ready"
        );
        let daemon = Daemon {
            history: ComputeHistory::new(config.limits.compute_history),
            episodes: HashMap::with_capacity(config.service.max_episodes),
            clients: HashMap::with_capacity(config.service.max_clients),
            config,
            ports,
            catalog,
            instance,
            next_counter: 1,
            checks_served: 0,
            episodes_begun: 0,
            frames_refused: 0,
            started: Instant::now(),
            recorder,
            liveness,
            signals,
            last_reload_scan: Instant::now(),
            shutting_down: false,
            vlm,
        };
        Ok((daemon, wake))
    }

    fn daemon_node_id(&self) -> u128 {
        self.ports.node.id().value()
    }

    /// Serves every pending control request, check and frame; returns how many. One request
    /// per port per round, so a client sending checks back to back cannot starve the control
    /// port or the frames.
    pub fn drain(&mut self) -> usize {
        let mut served = 0;
        loop {
            let mut round = 0;
            if let Ok(Some(request)) = self.ports.control.receive() {
                self.handle_control(request);
                round += 1;
            }
            if let Ok(Some(request)) = self.ports.check.receive() {
                self.handle_check(request);
                round += 1;
            }
            round += self.drain_frames();
            if let Ok(Some(request)) = self.ports.vlm.receive() {
                self.handle_vlm(request);
                round += 1;
            }
            if round == 0 {
                return served;
            }
            served += round;
        }
    }

    fn notify_client(&self, node_id: u128) {
        if let Some(n) = self.clients.get(&node_id).and_then(|c| c.notifier.as_ref()) {
            let _ = n.notify();
        }
    }

    fn fill_status(&self, r: &mut ControlResponse, percentiles: bool) {
        let id = self.daemon_node_id();
        r.daemon_node_id_lo = id as u64;
        r.daemon_node_id_hi = (id >> 64) as u64;
        r.checks_served = self.checks_served;
        r.episodes_begun = self.episodes_begun;
        r.uptime_s = self.started.elapsed().as_secs_f64();
        r.clients = self.clients.len() as u32;
        r.open_episodes = self.episodes.len() as u32;
        r.daemon_pid = std::process::id();
        let l = &self.config.limits;
        r.max_batch = l.max_batch as u32;
        r.max_action_dim = l.max_action_dim as u32;
        r.max_horizon = l.max_horizon as u32;
        r.max_scalars = l.max_scalars as u32;
        if percentiles {
            [r.compute_us_p50, r.compute_us_p99, r.compute_us_p999, r.compute_us_max] = self.history.percentiles();
            r.compute_samples = self.history.len() as u32;
        }
    }

    fn handle_control(&mut self, active: ControlRequestIn) {
        let request = *active.payload();
        let mut response = ControlResponse { op: request.op, ..ControlResponse::default() };
        let result = if request.protocol_version != PROTOCOL_VERSION {
            Err((
                error_code::PROTOCOL_VERSION,
                format!("client speaks protocol {}, sentineld {PROTOCOL_VERSION}", request.protocol_version),
            ))
        } else {
            match request.op {
                op::HELLO => self.hello(&request),
                op::BEGIN => self.begin(&request, &mut response),
                op::END => self.end(&request, &mut response),
                op::STATUS => Ok(()),
                op::BYE => self.bye(&request),
                other => Err((error_code::BAD_REQUEST, format!("unknown op {other}"))),
            }
        };
        self.fill_status(&mut response, request.op == op::STATUS);
        if let Err((code, message)) = result {
            tracing::debug!(op = request.op, code, message, "control request refused");
            response.error = code;
            encode_text(&mut response.message, &message);
        }
        if let Err(e) = active.send_copy(response) {
            tracing::warn!(error = ?e, "cannot answer a control request");
        }
        drop(active);
        self.notify_client(request.node_id());
    }

    fn hello(&mut self, r: &ControlRequest) -> Result<(), CheckRefusal> {
        let id = r.node_id();
        if !self.clients.contains_key(&id) && self.clients.len() >= self.config.service.max_clients {
            return Err((error_code::CAPACITY, format!("{} clients connected", self.clients.len())));
        }
        let notifier = if r.flags & control_flags::WANTS_WAKE != 0 && id != 0 {
            let n = self.ports.client_notifier(id);
            if n.is_none() {
                tracing::warn!(pid = r.pid, "client asked for wake-ups but its wake-up service cannot be opened");
            }
            n
        } else {
            None
        };
        let held = self.clients.get(&id).map_or(0, |c| c.held);
        self.clients.insert(id, ClientState { pid: r.pid, notifier, held, registered: Instant::now() });
        tracing::info!(pid = r.pid, clients = self.clients.len(), "client connected");
        Ok(())
    }

    fn begin(&mut self, r: &ControlRequest, response: &mut ControlResponse) -> Result<(), CheckRefusal> {
        if self.shutting_down {
            return Err((error_code::SHUTTING_DOWN, "sentineld is shutting down".into()));
        }
        if self.episodes.len() >= self.config.service.max_episodes {
            return Err((
                error_code::CAPACITY,
                format!("{} episodes open (service.max_episodes)", self.episodes.len()),
            ));
        }
        let text = |field: &[u8], name: &str| {
            decode_text(field).map(str::to_owned).map_err(|e| (error_code::BAD_REQUEST, format!("{name}: {e}")))
        };
        let task = text(&r.task, "task")?;
        // The name becomes a file name (task settings, recordings): no separators, no dot files.
        let plain = |c: char| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.');
        if task.is_empty() || task.starts_with('.') || !task.chars().all(plain) {
            return Err((
                error_code::BAD_REQUEST,
                format!("task name {task:?} must be [A-Za-z0-9_.-]+, not starting with '.'"),
            ));
        }
        let description = text(&r.description, "description")?;
        let names_text = text(&r.scalar_names, "scalar_names")?;
        let (h, k, b, a, s) = (
            r.horizon as usize,
            r.exec_horizon as usize,
            r.batch as usize,
            r.action_dim as usize,
            r.scalar_count as usize,
        );
        let l = &self.config.limits;
        for (name, value, max) in
            [("B", b, l.max_batch), ("h", h, l.max_horizon), ("|A|", a, l.max_action_dim), ("S", s, l.max_scalars)]
        {
            if value > max {
                return Err((
                    error_code::LIMIT_EXCEEDED,
                    format!("{name} = {value} is above this daemon's maximum {max}"),
                ));
            }
        }
        if b < 2 || a == 0 || k == 0 || k >= h {
            return Err((
                error_code::BAD_REQUEST,
                format!("need B >= 2, |A| >= 1, 0 < k < h; got B={b} |A|={a} h={h} k={k}"),
            ));
        }
        let scalars: Vec<String> = if names_text.is_empty() {
            (0..s).map(|i| format!("s{i}")).collect()
        } else {
            names_text.split(',').map(str::to_owned).collect()
        };
        if scalars.len() != s {
            return Err((error_code::BAD_REQUEST, format!("{} scalar names for scalar_count {s}", scalars.len())));
        }
        let plan = self.catalog.plan(&task).map_err(|e| (error_code::BAD_REQUEST, e.to_string()))?;
        if let Some((th, tk, ta)) = plan.shape
            && (th, tk, ta) != (h, k, a)
        {
            return Err((
                error_code::DIMS_MISMATCH,
                format!("task {task} is configured for h={th} k={tk} |A|={ta}; got h={h} k={k} |A|={a}"),
            ));
        }
        let geometry = OverlapGeometry::new(h, k, a, plan.stac.mask.as_deref())
            .map_err(|e| (error_code::DIMS_MISMATCH, e.to_string()))?;
        let slot_of = |name: &str| -> Option<usize> {
            detector::FIXED_NAMES.iter().position(|n| *n == name).or_else(|| {
                let scalar = name.strip_prefix("scalar_")?;
                scalars.iter().position(|n| n == scalar).map(|i| detector::SCALAR_BASE + i)
            })
        };
        let mut thresholds = [f64::INFINITY; MAX_DETECTORS];
        if let Some((_, map)) = &plan.calibration {
            for (name, &t) in map {
                if let Some(slot) = slot_of(name) {
                    thresholds[slot] = t;
                }
            }
        }
        let mut alarm_detectors = 0u32;
        for name in &plan.stac.alarm {
            match slot_of(name) {
                Some(slot) => alarm_detectors |= 1 << slot,
                None if name == sentinel_core::task::VLM_ALARM => {} // the VLM monitor's own alarm
                None => tracing::warn!(task, detector = name, "alarm detector not computed in this episode"),
            }
        }
        let scoring = EpisodeScoring {
            settings: plan.stac.settings(),
            thresholds,
            alarm_detectors,
            rule: plan.calibration.as_ref().map(|(rule, _)| *rule),
        };

        let client = r.node_id();
        if !self.clients.contains_key(&client) {
            if self.clients.len() >= self.config.service.max_clients {
                return Err((error_code::CAPACITY, format!("{} clients connected", self.clients.len())));
            }
            // A client that skipped HELLO: served, but without wake-ups.
            self.clients
                .insert(client, ClientState { pid: r.pid, notifier: None, held: 0, registered: Instant::now() });
        }
        let id = ((self.instance as u64) << 32) | self.next_counter as u64;
        self.next_counter = self.next_counter.wrapping_add(1).max(1);
        let positive = |v: f64| (v.is_finite() && v > 0.0).then_some(v);
        let rate_hz = positive(r.rate_hz).or(plan.rate_hz).unwrap_or(10.0);
        let time_limit_s = positive(r.time_limit_s);
        let recording = self.config.records(&task).then(|| {
            let mut meta = EpisodeMeta::new(task.clone(), h, k, a, rate_hz);
            meta.description = (!description.is_empty()).then(|| description.clone());
            meta.time_limit_s = time_limit_s;
            meta.scalars = scalars.clone();
            meta.extra.insert("episode_id".into(), serde_json::json!(format!("{id:016x}")));
            meta.extra.insert("recorded_by".into(), serde_json::json!("sentineld"));
            let expected = time_limit_s.map_or(256, |t| ((t * rate_hz / k as f64).ceil() as usize + 2).min(100_000));
            let millis = unix_nanos() / 1_000_000;
            let dir: PathBuf = self.config.recording.dir.join(&task).join(format!("{millis}-{id:016x}"));
            Recording::new(meta, b, expected, dir, self.config.recording.frames)
        });
        let uncalibrated = scoring.rule.is_none();
        let vlm = self.vlm.as_ref().and_then(|hub| match hub.begin(&task, &description, time_limit_s, rate_hz, k) {
            Ok(v) => Some(v),
            Err(e) => {
                tracing::warn!(task, error = %e, "episode runs without the VLM monitor");
                None
            }
        });
        if vlm.is_some() {
            response.flags |= control_flags::VLM;
        }
        let setup = EpisodeSetup { id, client, task: task.clone(), geometry, batch: b, scalar_count: s };
        let mut state = EpisodeState::new(setup, scoring, recording);
        state.vlm = vlm;
        self.episodes.insert(id, state);
        self.episodes_begun += 1;
        response.episode_id = id;
        if uncalibrated {
            response.flags |= control_flags::UNCALIBRATED;
        }
        tracing::info!(episode = format!("{id:016x}"), task, b, h, k, a, pid = r.pid, uncalibrated, "episode begun");
        Ok(())
    }

    fn episode_gone(&self, id: u64) -> CheckRefusal {
        let counter = id & 0xffff_ffff;
        if (id >> 32) as u32 == self.instance && counter > 0 && counter < self.next_counter as u64 {
            (error_code::EPISODE_ENDED, format!("episode {id:016x} has ended"))
        } else {
            (error_code::UNKNOWN_EPISODE, format!("episode {id:016x} is unknown to this sentineld"))
        }
    }

    fn end(&mut self, r: &ControlRequest, response: &mut ControlResponse) -> Result<(), CheckRefusal> {
        // Frames published before the END belong to the episode.
        self.drain_frames();
        if !self.episodes.contains_key(&r.episode_id) {
            return Err(self.episode_gone(r.episode_id));
        }
        let success = match r.success {
            success_label::SUCCESS => Some(true),
            success_label::FAILURE => Some(false),
            success_label::UNKNOWN => None,
            other => return Err((error_code::BAD_REQUEST, format!("success label {other} is not 0, 1 or 2"))),
        };
        self.finalise(r.episode_id, success, false, "ended by client");
        response.episode_id = r.episode_id;
        Ok(())
    }

    fn bye(&mut self, r: &ControlRequest) -> Result<(), CheckRefusal> {
        let id = r.node_id();
        self.abort_client_episodes(id, "client left without ending it");
        if let Some(c) = self.clients.remove(&id) {
            tracing::info!(pid = c.pid, clients = self.clients.len(), "client disconnected");
        }
        Ok(())
    }

    fn abort_client_episodes(&mut self, client: u128, why: &str) {
        let ids: Vec<u64> = self.episodes.values().filter(|e| e.client == client).map(|e| e.id).collect();
        for id in ids {
            self.finalise(id, None, true, why);
        }
    }

    /// Closes an episode: releases its borrowed request and hands its recording to the writer.
    fn finalise(&mut self, id: u64, success: Option<bool>, aborted: bool, why: &str) {
        let Some(mut episode) = self.episodes.remove(&id) else { return };
        if episode.release_previous()
            && let Some(c) = self.clients.get_mut(&episode.client)
        {
            c.held = c.held.saturating_sub(1);
        }
        tracing::info!(
            episode = format!("{id:016x}"),
            task = episode.task,
            queries = episode.next_query,
            ?success,
            aborted,
            why,
            "episode finalised"
        );
        let vlm = episode.vlm.take().map(|link| {
            link.episode.end();
            if let Some(hub) = self.vlm.as_mut() {
                hub.ended(id, &episode.task, link.episode.clone());
            }
            let wait = self.vlm.as_ref().map_or(0.0, VlmHub::answer_wait_s);
            VlmAnswers {
                task: episode.task.clone(),
                episode: link.episode,
                wait_until: Instant::now() + Duration::from_secs_f64(wait),
            }
        });
        if let (Some(recording), Some(recorder)) = (episode.recording.take(), self.recorder.as_ref()) {
            let (dir, recorded) = recording.finish(success, aborted);
            recorder.submit(dir, recorded, vlm);
        }
    }

    fn handle_check(&mut self, active: CheckRequest) {
        let start = Instant::now();
        let header = *active.user_header();
        let mut verdict =
            Verdict { episode_id: header.episode_id, query_index: header.query_index, ..Verdict::default() };
        let result = self.score_check(&header, active.payload(), &mut verdict);
        verdict.compute_us = start.elapsed().as_secs_f64() * 1e6;
        if let Err((code, message)) = &result {
            verdict.error = *code;
            encode_text(&mut verdict.message, message);
        }
        self.checks_served += 1;
        self.history.record(verdict.compute_us);
        if let Err(e) = active.send_copy(verdict) {
            tracing::warn!(error = ?e, "cannot answer a check");
        }
        let Some(episode) = self.episodes.get_mut(&header.episode_id) else {
            return; // unknown episode: nobody to wake but the sender, who polls on its slice
        };
        let client_id = episode.client;
        if result.is_ok() {
            let limit = self.config.service.held_requests_per_client;
            let client = self.clients.get_mut(&client_id);
            let held = client.as_ref().map_or(0, |c| c.held);
            let hold = episode.holds_request() || held < limit;
            let (was, now) = episode.keep_previous(active, hold);
            if let Some(c) = client {
                c.held = c.held + now as usize - was as usize;
            }
        } else {
            drop(active);
        }
        self.notify_client(client_id);
        tracing::trace!(
            compute_us = verdict.compute_us,
            total_us = start.elapsed().as_secs_f64() * 1e6,
            "check served"
        );
    }

    fn score_check(
        &mut self,
        header: &CheckHeader,
        payload: &[f32],
        verdict: &mut Verdict,
    ) -> Result<(), CheckRefusal> {
        if header.protocol_version != PROTOCOL_VERSION {
            return Err((
                error_code::PROTOCOL_VERSION,
                format!("client speaks protocol {}, sentineld {PROTOCOL_VERSION}", header.protocol_version),
            ));
        }
        let l = &self.config.limits;
        for (name, value, max) in [
            ("B", header.batch as usize, l.max_batch),
            ("h", header.horizon as usize, l.max_horizon),
            ("|A|", header.action_dim as usize, l.max_action_dim),
            ("S", header.scalar_count as usize, l.max_scalars),
        ] {
            if value > max {
                return Err((
                    error_code::LIMIT_EXCEEDED,
                    format!("{name} = {value} is above this daemon's maximum {max}"),
                ));
            }
        }
        if !self.episodes.contains_key(&header.episode_id) {
            return Err(self.episode_gone(header.episode_id));
        }
        let episode = self.episodes.get_mut(&header.episode_id).expect("checked");
        episode.last_activity = Instant::now();
        let layout = episode.accept(header, payload.len())?;
        if let Some(i) = first_bad_value(payload) {
            let chunk = episode.geometry.chunk_len();
            let a = episode.geometry.action_dim();
            let place = if i < layout.batch_len {
                format!("sample {}, step {}, dim {}", i / chunk, (i % chunk) / a, i % a)
            } else if i < layout.batch_len + layout.executed_len {
                let j = i - layout.batch_len;
                format!("executed chunk step {}, dim {}", j / a, j % a)
            } else {
                format!("scalar {}", i - layout.batch_len - layout.executed_len)
            };
            return Err((error_code::NON_FINITE, format!("{} at {place} (limit 1e15)", payload[i])));
        }
        episode.score(&layout, payload, verdict)?;
        if let Some(vlm) = &episode.vlm {
            vlm.on_check(header.query_index, verdict);
        }
        Ok(())
    }

    /// A client asks for the VLM answers of an episode (open, or recently ended).
    fn handle_vlm(&mut self, active: VlmRequestIn) {
        let request = *active.payload();
        let id = request.episode_id;
        let body = match (&self.vlm, self.episodes.get(&id)) {
            _ if request.protocol_version != PROTOCOL_VERSION => crate::vlm_link::reply(
                id,
                Err((
                    error_code::PROTOCOL_VERSION,
                    format!("client speaks protocol {}, sentineld {PROTOCOL_VERSION}", request.protocol_version),
                )),
            ),
            _ if request.op != op::VLM_ANSWERS => crate::vlm_link::reply(
                id,
                Err((error_code::BAD_REQUEST, format!("op {} on the vlm service (expected 6)", request.op))),
            ),
            (None, _) => crate::vlm_link::reply(
                id,
                Err((error_code::BAD_REQUEST, "this sentineld runs no VLM monitor (vlm.config)".into())),
            ),
            (Some(_), Some(episode)) => match &episode.vlm {
                Some(link) => crate::vlm_link::reply(id, Ok((&episode.task, &link.episode, true))),
                None => crate::vlm_link::reply(
                    id,
                    Err((error_code::BAD_REQUEST, format!("the VLM monitor does not watch episode {id:016x}"))),
                ),
            },
            (Some(hub), None) => match hub.ended_episode(id) {
                Some((task, ended)) => crate::vlm_link::reply(id, Ok((task, ended, false))),
                None => {
                    let (code, message) = self.episode_gone(id);
                    crate::vlm_link::reply(id, Err((code, message)))
                }
            },
        };
        match active.loan_slice_uninit(body.len()) {
            Ok(slice) => {
                if let Err(e) = slice.write_from_slice(&body).send() {
                    tracing::warn!(error = ?e, "cannot answer a VLM answers request");
                }
            }
            Err(e) => tracing::warn!(error = ?e, len = body.len(), "cannot loan the VLM answers response"),
        }
        self.notify_client(request.node_id());
    }

    fn drain_frames(&mut self) -> usize {
        let mut n = 0;
        loop {
            let sample = match self.ports.frames.receive() {
                Ok(Some(sample)) => sample,
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = ?e, "cannot receive frames");
                    break;
                }
            };
            n += 1;
            let header = *sample.user_header();
            let pixels: &[u8] = sample.payload();
            let ok = header.protocol_version == PROTOCOL_VERSION
                && header.payload_len() == pixels.len()
                && !pixels.is_empty()
                && pixels.len() <= self.config.limits.max_frame_bytes;
            tracing::trace!(step = header.step, len = pixels.len(), "frame received");
            match self.episodes.get_mut(&header.episode_id) {
                Some(episode) if ok => {
                    episode.store_frame(&header, pixels);
                    if let Some(vlm) = &episode.vlm {
                        vlm.frame(&header, pixels);
                    }
                }
                _ => {
                    self.frames_refused += 1;
                    tracing::debug!(
                        episode = format!("{:016x}", header.episode_id),
                        len = pixels.len(),
                        "frame refused"
                    );
                }
            }
        }
        n
    }

    /// Liveness, idle timeouts, calibration reloads.
    pub fn housekeeping(&mut self) {
        if let Some(report) = self.liveness.latest() {
            let dead: Vec<u128> = self
                .clients
                .iter()
                .filter(|(id, c)| **id != 0 && c.registered < report.started && !report.alive.contains(id))
                .map(|(id, _)| *id)
                .collect();
            for id in dead {
                self.abort_client_episodes(id, "client died");
                if let Some(c) = self.clients.remove(&id) {
                    tracing::warn!(pid = c.pid, "client died; its episodes were finalised as aborted");
                }
            }
        }
        let idle = self.config.service.idle_timeout_s;
        if idle > 0.0 {
            let limit = Duration::from_secs_f64(idle);
            let stale: Vec<u64> =
                self.episodes.values().filter(|e| e.last_activity.elapsed() > limit).map(|e| e.id).collect();
            for id in stale {
                self.finalise(id, None, true, "idle timeout");
            }
        }
        let forced = self.signals.reload.swap(false, Ordering::Relaxed);
        let poll = Duration::from_secs_f64(self.config.tasks.reload_poll_s);
        if forced || self.last_reload_scan.elapsed() >= poll {
            self.last_reload_scan = Instant::now();
            if forced || self.catalog.changed() {
                match self.catalog.reload() {
                    Ok(n) => tracing::info!(calibrated_tasks = n, forced, "calibrations reloaded"),
                    Err(e) => {
                        self.catalog.accept_current_stamps();
                        tracing::error!(error = %e, "calibrations not reloaded; the previous ones stay in force");
                    }
                }
            }
        }
    }

    /// Whether a termination signal arrived.
    pub fn terminate_requested(&self) -> bool {
        self.signals.terminate.load(Ordering::Relaxed)
    }

    /// Finalises every open episode as aborted and writes the recordings.
    pub fn shutdown(&mut self) {
        self.shutting_down = true;
        // Answer what is already queued, so no client waits for its timeout.
        self.drain();
        let ids: Vec<u64> = self.episodes.keys().copied().collect();
        for id in ids {
            self.finalise(id, None, true, "daemon shutdown");
        }
        let saved = self.recorder.as_mut().map_or(0, Recorder::shutdown);
        tracing::info!(
            checks = self.checks_served,
            episodes = self.episodes_begun,
            recordings_written = saved,
            frames_refused = self.frames_refused,
            "sentineld stopped"
        );
    }

    /// The wake-up mode.
    pub fn wake_mode(&self) -> WakeMode {
        self.config.service.wake
    }

    /// The housekeeping period.
    pub fn tick(&self) -> Duration {
        Duration::from_millis(self.config.service.tick_ms)
    }
}

/// Runs the daemon until SIGTERM or SIGINT.
pub fn run(config: DaemonConfig, signals: SignalFlags) -> Result<(), StartError> {
    let (mut daemon, wake) = Daemon::start(config, signals)?;
    let tick = daemon.tick();
    match daemon.wake_mode() {
        WakeMode::Event => {
            let waitset = WaitSetBuilder::new()
                .signal_handling_mode(SignalHandlingMode::Disabled)
                .create::<ipc::Service>()
                .map_err(|e| StartError::WaitSet(format!("{e:?}")))?;
            let _listener_guard =
                waitset.attach_notification(&wake).map_err(|e| StartError::WaitSet(format!("{e:?}")))?;
            let _tick_guard = waitset.attach_interval(tick).map_err(|e| StartError::WaitSet(format!("{e:?}")))?;
            let mut last_tick = Instant::now();
            while !daemon.terminate_requested() {
                if let Err(e) = waitset.wait_and_process_once(|_| CallbackProgression::Continue) {
                    tracing::debug!(error = ?e, "WaitSet wait interrupted");
                }
                // Drain the notifications so the WaitSet does not fire again for them.
                let _ = wake.try_wait(|_| {});
                daemon.drain();
                if last_tick.elapsed() >= tick {
                    last_tick = Instant::now();
                    daemon.housekeeping();
                }
            }
        }
        WakeMode::BusyPoll => {
            let mut last_tick = Instant::now();
            while !daemon.terminate_requested() {
                let _ = wake.try_wait(|_| {});
                if daemon.drain() == 0 {
                    std::hint::spin_loop();
                }
                if last_tick.elapsed() >= tick {
                    last_tick = Instant::now();
                    daemon.housekeeping();
                }
            }
        }
    }
    tracing::info!("termination requested");
    daemon.shutdown();
    Ok(())
}
