//! The event loop: each wake-up receives and serves control requests, checks, frames and
//! VLM requests fairly; housekeeping and shutdown. The requests are served in rooms of their
//! own: `control` (HELLO, END, STATUS, BYE, the vlm service), `begin` (BEGIN's steps),
//! `catalog_policy` (what BEGIN decides from the task catalog) and `check` (the check and
//! frame path). Every refusal is a [`crate::refusal::Refusal`].

mod begin;
mod catalog_policy;
mod check;
mod control;

use std::collections::{HashMap, VecDeque};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use iceoryx2::active_request::ActiveRequest;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use sentinel_core::wire::{ControlRequest, ControlResponse, ErrorCode};

use crate::catalog::TaskCatalog;
use crate::compute_stats::ComputeHistory;
use crate::config::{DaemonConfig, WakeMode, optional_dir};
use crate::episode_state::{CheckRequest, EpisodeState};
use crate::liveness::LivenessWatcher;
use crate::ports::Ports;
use crate::recorder::{RecordedVlmAnswers, Recorder};
use crate::refusal::Refusal;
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
    /// Episodes whose next query's precompute is due, oldest verdict first (preallocated for
    /// every open episode; each is queued once, see `EpisodeState::prepare_queued`).
    awaiting_prepare: VecDeque<u64>,
    /// Checks dropped unserved because their client had given up on them.
    checks_abandoned: u64,
    /// Alarms per task (STATUS_DETAIL), and per open episode what already alarmed.
    alarms: crate::alarm_counts::AlarmCounts,
    /// The Prometheus endpoint's handles (`[metrics]`; off: every call does nothing).
    metrics: crate::metrics::Metrics,
    /// The observation stream `<prefix>/events` (`[events]`; off: every publish does nothing).
    events: crate::events::EventPublisher,
}

/// Why the daemon could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// Services.
    #[error(transparent)]
    Ports(#[from] crate::ports::PortsError),
    /// Threads.
    #[error("cannot start a thread")]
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

/// [`Daemon::episode_gone`] from the daemon's `instance` and the `next_counter` of its ids.
fn episode_gone(instance: u32, next_counter: u32, id: u64) -> Refusal {
    let counter = id & 0xffff_ffff;
    if (id >> 32) as u32 == instance && counter > 0 && counter < next_counter as u64 {
        Refusal::new(ErrorCode::EpisodeEnded, format!("episode {id:016x} has ended"))
    } else {
        Refusal::new(ErrorCode::UnknownEpisode, format!("episode {id:016x} is unknown to this sentineld"))
    }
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
        let compute = crate::compute::ComputePool::new(config.compute.threads, config.compute.keep_ready)?
            .with_min_parallel_work(config.compute.min_parallel_work);
        let (ports, wake) = Ports::create(&config)?;
        let events = crate::events::EventPublisher::create(&ports.node, ports.names(), &config.events);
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
            events = events.enabled(),
            "sentineld ready"
        );
        let (pending_checks, pending_control) = (ports.max_pending_checks, ports.max_pending_control);
        let max_episodes = config.service.max_episodes;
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
            awaiting_prepare: VecDeque::with_capacity(max_episodes),
            checks_abandoned: 0,
            alarms: crate::alarm_counts::AlarmCounts::default(),
            metrics,
            events,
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
                // Idle: one episode's precompute, then look for requests again, so a request
                // arriving meanwhile waits for at most one.
                if !self.shutting_down && self.prepare_one() {
                    continue;
                }
                return served;
            }
            served += round;
        }
    }

    /// Runs the oldest due precompute ([`EpisodeState::prepare_next`]); false when none is due.
    /// An episode whose next check came first took the full path and is prepared for the check
    /// after it; an ended episode has left the queue (`finalise`).
    fn prepare_one(&mut self) -> bool {
        let Some(id) = self.awaiting_prepare.pop_front() else { return false };
        if let Some(episode) = self.episodes.get_mut(&id) {
            episode.prepare_queued = false;
            episode.prepare_next();
        }
        true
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

    /// The refusal of a request naming an episode that is not open: `episode_ended` when this
    /// daemon issued the id, `unknown_episode` otherwise.
    fn episode_gone(&self, id: u64) -> Refusal {
        episode_gone(self.instance, self.next_counter, id)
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
        if episode.prepare_queued {
            // Out of the idle-time queue too, so it never holds more than the open episodes
            // (its preallocated capacity) however many episodes come and go between idle rounds.
            self.awaiting_prepare.retain(|&queued| queued != id);
        }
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
        crate::events::publish_end(&mut self.events, &episode, success, aborted, why);
        self.metrics.episode_finalised(id, episode.record.into_metrics(), success, aborted, why);
        let vlm = episode.vlm.take().map(|link| {
            link.episode.end();
            if let Some(hub) = self.vlm.as_mut() {
                hub.ended(id, &episode.task, link.episode.clone());
            }
            let wait = self.vlm.as_ref().map_or(0.0, VlmHub::answer_wait_s);
            RecordedVlmAnswers {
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
                crate::events::publish_reload(&mut self.events, &report, forced);
                self.metrics.calibration_reloaded(forced, report.calibrated, report.rejected);
            }
        }
        self.events.connect_new_subscribers();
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
