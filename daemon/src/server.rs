//! The event loop: control requests, checks, frames, housekeeping and shutdown.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use iceoryx2::active_request::ActiveRequest;
use iceoryx2::identifiers::UniqueClientId;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use sentinel_core::calibration::ThresholdBand;
use sentinel_core::episode::EpisodeMeta;
use sentinel_core::score::Detector;
use sentinel_core::stac::OverlapGeometry;
use sentinel_core::wire::{
    CheckHeader, ControlRequest, ControlResponse, MAX_DETECTORS, PROTOCOL_VERSION, Verdict, check_flags, control_flags,
    decode_text, encode_text, error_code, op, success_label,
};

use crate::catalog::TaskCatalog;
use crate::compute_stats::ComputeHistory;
use crate::config::{DaemonConfig, WakeMode, optional_dir};
use crate::episode_state::{
    Accepted, CheckRefusal, CheckRequest, EpisodeScoring, EpisodeSetup, EpisodeState, first_bad_value,
};
use crate::liveness::LivenessWatcher;
use crate::ports::Ports;
use crate::recorder::{Recorder, VlmAnswers};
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
    /// The threads a check's STAC computation is split over (`[compute] threads`).
    compute: crate::compute::ComputePool,
    checks_served: u64,
    episodes_begun: u64,
    frames_refused: u64,
    started: Instant,
    recorder: Option<Recorder>,
    /// Bytes each open episode was admitted with (`crate::admission`), and their sum.
    admitted: HashMap<u64, u64>,
    open_bytes: u64,
    liveness: LivenessWatcher,
    signals: SignalFlags,
    last_reload_scan: Instant,
    shutting_down: bool,
    vlm: Option<VlmHub>,
    /// Checks received in this wake-up, served in arrival order (preallocated: every request
    /// the check service can have in flight).
    pending_checks: Vec<CheckRequest>,
    /// Control requests received in this wake-up.
    pending_control: Vec<ControlRequestIn>,
    /// Checks dropped unserved because their client had given up on them.
    checks_abandoned: u64,
    /// Alarms per task (STATUS_DETAIL), and per open episode what already alarmed.
    alarms: crate::alarm_counts::AlarmCounts,
    /// The Prometheus endpoint's handles (`[metrics]`; off: every call does nothing).
    metrics: crate::metrics::Metrics,
}

/// Why the daemon could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// Services.
    #[error(transparent)]
    Ports(#[from] crate::ports::PortsError),
    /// Threads.
    #[error("cannot start a thread: {0}")]
    Thread(#[from] std::io::Error),
    /// WaitSet.
    #[error("iceoryx2 WaitSet: {0}")]
    WaitSet(String),
    /// The VLM monitor.
    #[error(transparent)]
    Vlm(#[from] crate::vlm_link::VlmStartError),
    /// The metrics endpoint.
    #[error(transparent)]
    Metrics(#[from] crate::metrics::MetricsError),
    /// The compute pool (`[compute] threads`).
    #[error(transparent)]
    Compute(#[from] crate::compute::ComputeError),
}

/// A task or scalar name: `[A-Za-z0-9_.-]+`, not starting with `.` (it becomes a file name).
fn plain_name(name: &str) -> bool {
    let plain = |c: char| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.');
    !name.is_empty() && !name.starts_with('.') && name.chars().all(plain)
}

fn unix_nanos() -> u128 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0)
}

/// Logs what a calibration (re)load found: every newly rejected file as an error (once per
/// file and reason; rejected files are retried at every poll), and a change of what is in force.
fn log_calibration_report(report: &crate::catalog::ReloadReport, forced: bool) {
    if let Some(e) = &report.folder_error {
        tracing::error!(error = %e, "no calibration is in force: every task is UNCALIBRATED");
    }
    for r in &report.newly_rejected {
        tracing::error!(
            task = r.task,
            file = %r.path.display(),
            error = %r.reason,
            "calibration file rejected: task {:?} is UNCALIBRATED (no STAC alarm) until it is fixed",
            r.task
        );
    }
    if report.changed || forced {
        tracing::info!(
            calibrated_tasks = report.calibrated,
            rejected_files = report.rejected,
            forced,
            "calibrations reloaded"
        );
    }
}

impl Daemon {
    /// Sets everything up: services, calibrations, the recorder and the liveness watcher.
    pub fn start(config: DaemonConfig, signals: SignalFlags) -> Result<(Daemon, Listener<ipc::Service>), StartError> {
        // Never fails: a bad calibration file leaves its task uncalibrated, the others are served.
        let (catalog, report) =
            TaskCatalog::load(optional_dir(&config.tasks.dir), optional_dir(&config.tasks.calibration_dir));
        log_calibration_report(&report, false);
        let vlm = VlmHub::start(&config.vlm, optional_dir(&config.recording.dir))?;
        // Built on the thread that serves checks, which becomes the pool's first member.
        let compute = crate::compute::ComputePool::new(config.compute.threads)?;
        let (ports, wake) = Ports::create(&config)?;
        let recorder = match optional_dir(&config.recording.dir) {
            Some(_) => Some(Recorder::start(&config.recording, config.service.max_episodes)?),
            None => None,
        };
        let liveness =
            LivenessWatcher::start(ports.node.config().clone(), Duration::from_millis(config.service.liveness_ms))?;
        let metrics = crate::metrics::Metrics::start(
            &config.metrics,
            recorder.as_ref().map(Recorder::stats_reader),
            vlm.as_ref().map(VlmHub::provider_name),
        )?;
        metrics.calibrations(report.calibrated, report.rejected);
        let instance = ((unix_nanos() as u64 ^ ((std::process::id() as u64) << 20)) as u32).max(1);
        tracing::info!(
            prefix = ports.names().prefix(),
            calibrated_tasks = catalog.calibrated_tasks(),
            rejected_calibrations = catalog.rejected().count(),
            recording = ?optional_dir(&config.recording.dir),
            wake = ?config.service.wake,
            vlm = vlm.is_some(),
            "sentineld ready"
        );
        let (pending_checks, pending_control) = (ports.max_pending_checks, ports.max_pending_control);
        let daemon = Daemon {
            compute,
            history: ComputeHistory::new(config.limits.compute_history),
            episodes: HashMap::with_capacity(config.service.max_episodes),
            clients: HashMap::with_capacity(config.service.max_clients),
            admitted: HashMap::with_capacity(config.service.max_episodes),
            open_bytes: 0,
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
            pending_checks: Vec::with_capacity(pending_checks),
            pending_control: Vec::with_capacity(pending_control),
            checks_abandoned: 0,
            alarms: crate::alarm_counts::AlarmCounts::default(),
            metrics,
        };
        Ok((daemon, wake))
    }

    fn daemon_node_id(&self) -> u128 {
        self.ports.node.id().value()
    }

    /// Serves every pending control request, check, frame and VLM request; returns how many.
    ///
    /// Fair to every client: iceoryx2 0.10's `Server::receive` scans the client connections
    /// from the first one every time, so taking one request per round lets early clients that
    /// send back to back starve a later one. Each round therefore first receives *every*
    /// request waiting on the control and check ports (into preallocated buffers), then serves
    /// them in that order; between two checks it also serves a waiting control request and the
    /// frames, so neither waits behind a whole round of checks.
    pub fn drain(&mut self) -> usize {
        let mut served = 0;
        loop {
            let mut round = self.serve_control();
            round += self.serve_checks();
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

    /// Receives every waiting control request, then serves them in arrival order.
    fn serve_control(&mut self) -> usize {
        let mut pending = std::mem::take(&mut self.pending_control);
        while pending.len() < pending.capacity() {
            match self.ports.control.receive() {
                Ok(Some(request)) => pending.push(request),
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = ?e, "cannot receive control requests");
                    break;
                }
            }
        }
        let n = pending.len();
        for request in pending.drain(..) {
            self.handle_control(request);
        }
        self.pending_control = pending;
        n
    }

    /// Receives every waiting check (at most one round's worth: what the service can hold in
    /// flight), then serves them in arrival order, with control requests and frames between.
    fn serve_checks(&mut self) -> usize {
        let mut pending = std::mem::take(&mut self.pending_checks);
        while pending.len() < pending.capacity() {
            match self.ports.check.receive() {
                Ok(Some(request)) => pending.push(request),
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = ?e, "cannot receive checks");
                    break;
                }
            }
        }
        let mut n = pending.len();
        let last = n.saturating_sub(1);
        for (i, request) in pending.drain(..).enumerate() {
            self.handle_check(request);
            if i < last {
                if let Ok(Some(request)) = self.ports.control.receive() {
                    self.handle_control(request);
                    n += 1;
                }
                n += self.drain_frames();
            }
        }
        self.pending_checks = pending;
        n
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
        let mut request = *active.payload();
        let mut response = ControlResponse { op: request.op, ..ControlResponse::default() };
        let identified = self.identify(&mut request, active.origin());
        let unknown_flags = request.flags & !control_flags::WANTS_WAKE;
        let result = if request.protocol_version != PROTOCOL_VERSION {
            Err((
                error_code::PROTOCOL_VERSION,
                format!("client speaks protocol {}, sentineld {PROTOCOL_VERSION}", request.protocol_version),
            ))
        } else if let Err(refusal) = identified {
            Err(refusal)
        } else if unknown_flags != 0 {
            Err((
                error_code::BAD_REQUEST,
                format!("unknown ControlRequest flag bits {unknown_flags:#x} (known: 1 = WANTS_WAKE)"),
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
        self.metrics.set_counts(self.clients.len(), self.episodes.len());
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

    /// Sets the request's node id to its sender's real one: the node of the control client port
    /// it came from (`node_id` 0 means "not stated"). Claiming another node's id is refused.
    /// When iceoryx2 cannot tell (the port just went away), the stated id stays.
    fn identify(&self, request: &mut ControlRequest, origin: UniqueClientId) -> Result<(), CheckRefusal> {
        let Some(real) = self.ports.control_sender(origin) else { return Ok(()) };
        let stated = request.node_id();
        if stated != 0 && stated != real {
            return Err((
                error_code::BAD_REQUEST,
                format!("node_id {stated:032x} is not the sender's node id {real:032x}"),
            ));
        }
        request.set_node_id(real);
        Ok(())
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
        if !plain_name(&task) {
            return Err((
                error_code::BAD_REQUEST,
                format!("task name {task:?} must be [A-Za-z0-9_.-]+, not starting with '.'"),
            ));
        }
        // 0 means "not given"; anything else must be a finite, positive number.
        for (name, value) in [("time_limit_s", r.time_limit_s), ("rate_hz", r.rate_hz)] {
            if !(value.is_finite() && value >= 0.0) {
                return Err((error_code::BAD_REQUEST, format!("{name} = {value} must be finite and >= 0 (0: none)")));
            }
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
        // Scalar names become detector names and recorded column names: plain, and unique.
        for (i, name) in scalars.iter().enumerate() {
            if !plain_name(name) {
                return Err((
                    error_code::BAD_REQUEST,
                    format!("scalar name {name:?} must be [A-Za-z0-9_.-]+, not starting with '.'"),
                ));
            }
            if scalars[..i].contains(name) {
                return Err((error_code::BAD_REQUEST, format!("scalar name {name:?} given twice")));
            }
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
        // Admission by cost: memory held while open, compute of the worst check.
        let recorder = self.recorder.as_ref().filter(|_| self.config.records(&task));
        let recording_bytes = recorder.map_or(0, |rec| rec.layout(b, h * a, s).memory_bytes());
        let cost = crate::admission::episode_cost(b as u64, h as u64, a as u64, geometry.dim() as u64, recording_bytes);
        crate::admission::admit(&cost, &self.config.limits, self.open_bytes)
            .map_err(|m| (error_code::LIMIT_EXCEEDED, m))?;
        // The workspace is allocated infallibly: make sure the memory is there first.
        let mut probe: Vec<u8> = Vec::new();
        if probe.try_reserve_exact(cost.workspace_bytes as usize).is_err() {
            return Err((
                error_code::LIMIT_EXCEEDED,
                format!("cannot allocate {} bytes for the STAC workspace", cost.workspace_bytes),
            ));
        }
        drop(probe);
        let slot_of = |name: &str| name.parse::<Detector>().ok()?.slot(&scalars);
        let mut thresholds = [f64::INFINITY; MAX_DETECTORS];
        let mut bands: [Option<Arc<ThresholdBand>>; MAX_DETECTORS] = Default::default();
        if let Some((_, map)) = &plan.calibration {
            for (name, &t) in map {
                if let Some(slot) = slot_of(name) {
                    thresholds[slot] = t;
                    bands[slot] = plan.bands.get(name).cloned();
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
            bands,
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
        let recording = match recorder {
            Some(recorder) => {
                let mut meta = EpisodeMeta::new(task.clone(), h, k, a, rate_hz);
                meta.description = (!description.is_empty()).then(|| description.clone());
                meta.time_limit_s = time_limit_s;
                meta.scalars = scalars.clone();
                meta.extra.insert("episode_id".into(), serde_json::json!(format!("{id:016x}")));
                meta.extra.insert("recorded_by".into(), serde_json::json!("sentineld"));
                let millis = unix_nanos() / 1_000_000;
                let dir: PathBuf = self.config.recording.dir.join(&task).join(format!("{millis}-{id:016x}"));
                Some(recorder.open(id, dir, meta, b).map_err(|e| (error_code::LIMIT_EXCEEDED, e.to_string()))?)
            }
            None => None,
        };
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
        if let (true, Some(problem)) = (uncalibrated, &plan.calibration_problem) {
            // Loud: the task was meant to be calibrated. The message travels with the success.
            tracing::error!(
                episode = format!("{id:016x}"),
                task,
                problem,
                "episode begun UNCALIBRATED: its calibration file is rejected"
            );
            encode_text(&mut response.message, &format!("uncalibrated: {problem}"));
        }
        let slot_names = Detector::slot_names(&scalars);
        let vlm_episode = self.episodes.get(&id).and_then(|e| e.vlm.as_ref()).map(|v| v.episode.clone());
        self.metrics.episode_begun(id, &task, &slot_names, &thresholds, vlm_episode);
        self.alarms.begun(id, &task, slot_names, uncalibrated);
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
        let Some(episode) = self.episodes.get(&r.episode_id) else {
            return Err(self.episode_gone(r.episode_id));
        };
        if episode.client != 0 && episode.client != r.node_id() {
            return Err((
                error_code::NOT_OWNER,
                format!("episode {:016x} belongs to the client that began it", r.episode_id),
            ));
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
        self.alarms.ended(id);
        self.metrics.episode_finalised(id, success, aborted, why);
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
        if let Some(recording) = episode.recording.take() {
            recording.finish(success, aborted, vlm);
        }
        if let Some(bytes) = self.admitted.remove(&id) {
            self.open_bytes -= bytes;
        }
    }

    fn handle_check(&mut self, active: CheckRequest) {
        let start = Instant::now();
        if !active.is_connected() {
            // Its client gave up on it (timed out and resent, or left): not scored, so that the
            // resend is, and nobody is answered.
            self.checks_abandoned += 1;
            self.metrics.check_abandoned();
            tracing::debug!(abandoned = self.checks_abandoned, "check abandoned by its client, dropped unserved");
            return;
        }
        let header = *active.user_header();
        let mut verdict =
            Verdict { episode_id: header.episode_id, query_index: header.query_index, ..Verdict::default() };
        let result = self.score_check(&header, active.payload(), active.origin(), &mut verdict);
        // A resend is answered with the verdict as first sent (flags, compute time included).
        let resend = matches!(result, Ok(Accepted::Resend));
        if resend {
            tracing::debug!(query = header.query_index, "check resent: answered with the verdict first sent");
        }
        if result.is_ok()
            && !resend
            && let Some(recording) = self.episodes.get(&header.episode_id).and_then(|e| e.recording.as_ref())
            && recording.failed()
        {
            verdict.flags |= sentinel_core::wire::verdict_flags::RECORDING_FAILED;
        }
        if !resend {
            verdict.compute_us = start.elapsed().as_secs_f64() * 1e6;
        }
        if let Err((code, message)) = &result {
            verdict.error = *code;
            encode_text(&mut verdict.message, message);
        }
        self.checks_served += 1;
        self.metrics.check(header.episode_id, &verdict, matches!(result, Ok(Accepted::Fresh(_))));
        if !resend {
            self.history.record(verdict.compute_us);
        }
        if let Err(e) = active.send_copy(verdict) {
            tracing::warn!(error = ?e, "cannot answer a check");
        }
        let Some(episode) = self.episodes.get_mut(&header.episode_id) else {
            return; // unknown episode: nobody to wake but the sender, who polls on its slice
        };
        let client_id = episode.client;
        if let Err((error_code::NOT_OWNER, _)) = result {
            return; // the owner asked nothing; the sender polls on its request
        }
        if let Ok(Accepted::Fresh(_)) = result {
            episode.remember_verdict(&verdict);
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

    /// Validates a check and scores it (`Fresh`), or answers a resend of the last scored query
    /// with its verdict (`Resend`).
    fn score_check(
        &mut self,
        header: &CheckHeader,
        payload: &[f32],
        origin: UniqueClientId,
        verdict: &mut Verdict,
    ) -> Result<Accepted, CheckRefusal> {
        if header.protocol_version != PROTOCOL_VERSION {
            return Err((
                error_code::PROTOCOL_VERSION,
                format!("client speaks protocol {}, sentineld {PROTOCOL_VERSION}", header.protocol_version),
            ));
        }
        let unknown_flags = header.flags & !check_flags::HAS_EXECUTED;
        if unknown_flags != 0 {
            return Err((
                error_code::BAD_REQUEST,
                format!("unknown CheckHeader flag bits {unknown_flags:#x} (known: 1 = HAS_EXECUTED)"),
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
        if episode.check_origin != Some(origin) {
            // A check port not seen on this episode yet: it must belong to the owner's node
            // (an episode begun by an unidentified node is bound to its first check port).
            let owned = match episode.client {
                0 => episode.check_origin.is_none(),
                owner => self.ports.check_sender(origin) == Some(owner),
            };
            if !owned {
                return Err((
                    error_code::NOT_OWNER,
                    format!("episode {:016x} belongs to the client that began it", header.episode_id),
                ));
            }
            episode.check_origin = Some(origin);
        }
        episode.last_activity = Instant::now();
        let layout = match episode.accept(header, payload.len())? {
            Accepted::Fresh(layout) => layout,
            Accepted::Resend => {
                *verdict = *episode.last_verdict();
                return Ok(Accepted::Resend);
            }
        };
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
        self.alarms.verdict(header.episode_id, verdict);
        Ok(Accepted::Fresh(layout))
    }

    /// The JSON answer to `STATUS_DETAIL` (`docs/wire.md`): version, uptime, counters, limits,
    /// calibrations in force and rejected, alarm counts, recording and VLM state. Holds no
    /// secret (the VLM key is never part of the daemon's state that is shown).
    fn status_detail(&self) -> serde_json::Value {
        let finite = |v: f64| if v.is_finite() { serde_json::json!(v) } else { serde_json::Value::Null };
        let [p50, p99, p999, max] = self.history.percentiles();
        let l = &self.config.limits;
        let uptime = self.started.elapsed().as_secs_f64();
        serde_json::json!({
            "error": 0,
            "message": "",
            "version": env!("CARGO_PKG_VERSION"),
            "protocol_version": PROTOCOL_VERSION,
            "prefix": self.ports.names().prefix(),
            "pid": std::process::id(),
            "uptime_s": uptime,
            "started_unix_s": (unix_nanos() as f64 / 1e9) - uptime,
            "clients": self.clients.len(),
            "open_episodes": self.episodes.len(),
            "episodes_begun": self.episodes_begun,
            "checks_served": self.checks_served,
            "frames_refused": self.frames_refused,
            "compute_us": {"p50": finite(p50), "p99": finite(p99), "p999": finite(p999), "max": finite(max),
                           "samples": self.history.len()},
            "limits": {"max_batch": l.max_batch, "max_horizon": l.max_horizon, "max_action_dim": l.max_action_dim,
                       "max_scalars": l.max_scalars, "max_frame_bytes": l.max_frame_bytes},
            "calibration": self.catalog.status_json(),
            "alarms": self.alarms.to_json(),
            "recording": self.recorder.as_ref().map(|r| serde_json::to_value(r.stats()).unwrap_or_default()),
            "vlm": self.vlm.as_ref().map(VlmHub::status_json),
        })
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
            _ if request.op == op::STATUS_DETAIL => serde_json::to_vec(&self.status_detail()).unwrap_or_else(|e| {
                format!(r#"{{"error":{},"message":"cannot encode the status: {e}"}}"#, error_code::INTERNAL)
                    .into_bytes()
            }),
            _ if request.op != op::VLM_ANSWERS => crate::vlm_link::reply(
                id,
                Err((error_code::BAD_REQUEST, format!("op {} on the vlm service (expected 6 or 7)", request.op))),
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
                let report = self.catalog.reload();
                log_calibration_report(&report, forced);
                self.metrics.calibration_reloaded(forced, report.calibrated, report.rejected);
            }
        }
        self.metrics.set_counts(self.clients.len(), self.episodes.len());
        self.metrics.housekeeping();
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

    /// Where the metrics endpoint listens (`[metrics] listen`, port 0 resolved), when it is on.
    pub fn metrics_address(&self) -> Option<std::net::SocketAddr> {
        self.metrics.address()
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
    // systemd (Type=notify): READY=1 once the loop can serve, WATCHDOG=1 from every tick.
    let mut systemd = crate::systemd::SystemdNotifier::from_env();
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
            systemd.ready("serving");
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
                    systemd.watchdog();
                }
            }
        }
        WakeMode::BusyPoll => {
            systemd.ready("serving");
            let mut last_tick = Instant::now();
            while !daemon.terminate_requested() {
                let _ = wake.try_wait(|_| {});
                if daemon.drain() == 0 {
                    std::hint::spin_loop();
                }
                if last_tick.elapsed() >= tick {
                    last_tick = Instant::now();
                    daemon.housekeeping();
                    systemd.watchdog();
                }
            }
        }
    }
    tracing::info!("termination requested");
    systemd.stopping();
    daemon.shutdown();
    Ok(())
}
