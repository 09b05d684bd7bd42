//! The opt-in Prometheus endpoint (`[metrics]`, `docs/metrics.md`): `GET /metrics` in the
//! Prometheus text exposition format (0.0.4), encoded by `prometheus-client`, served by a
//! thread of its own (`sentineld-metrics`, a one-thread tokio runtime with hyper).
//!
//! The daemon's thread only adds to atomics. Every label handle is resolved before the check
//! path needs it: per task at the first BEGIN of the task (then cached), per episode at BEGIN
//! (the detector counters of its calibrated detectors, an [`EpisodeMetrics`] kept in the
//! episode's [`crate::episode_record::EpisodeRecord`]), and the handles of checks that name no
//! known episode at start. A check then costs a few relaxed atomic adds through the handles of
//! the episode it names: no lookup of its own, no lock, no allocation, and never a wait for a
//! scrape. The compute-time and VLM-latency
//! histograms are this module's [`AtomicHistogram`] (prometheus-client's own takes a mutex).
//!
//! What the daemon's thread does not see per event is read when it is cheap: the recorder's
//! counters at scrape time ([`crate::recorder::StatsReader`]), the VLM monitor's finished
//! requests at the housekeeping tick (from each watched episode's answers).
//!
//! Bounds, so that a local user cannot block the daemon through the endpoint: at most
//! `metrics.max_connections` connections at once (further ones are closed at once), one request
//! per connection, a request header of at most [`MAX_REQUEST_BYTES`], `metrics.timeout_s` for a
//! whole connection, and at most `metrics.max_tasks` tasks with series of their own.

use std::collections::HashMap;
use std::convert::Infallible;
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use http_body_util::Full;
use hyper::body::Bytes;
use hyper::{Method, Request, Response, StatusCode};
use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeLabelSet, EncodeMetric, MetricEncoder, NoLabelSet};
use prometheus_client::metrics::counter::{ConstCounter, Counter};
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::{ConstGauge, Gauge};
use prometheus_client::metrics::{MetricType, TypedMetric};
use prometheus_client::registry::Registry;
use sentinel_core::wire::{ErrorCode, MAX_DETECTORS, Verdict};
use sentinel_vlm::VlmEpisodeMonitor;

use crate::config::MetricsConfig;
use crate::recorder::StatsReader;

/// The largest request header the endpoint reads (hyper's smallest buffer).
pub const MAX_REQUEST_BYTES: usize = 8192;
/// Most header lines a request may have.
pub const MAX_REQUEST_HEADERS: usize = 32;
/// The path served.
pub const PATH: &str = "/metrics";
/// The `task` label of checks that name no episode this daemon knows (no task name is empty).
pub const NO_TASK: &str = "";
/// The `task` label of every task past `metrics.max_tasks` (no task name can be `*`).
pub const OVERFLOW_TASK: &str = "*";
/// The `detector` label of the VLM monitor's alarm in `sentinel_alarms_total`.
pub const VLM_DETECTOR: &str = "vlm";

/// Upper bounds (seconds) of `sentinel_check_compute_seconds`: 10 µs to 1 s.
pub const COMPUTE_BUCKETS_S: [f64; 17] = [
    1e-5,
    2.5e-5,
    5e-5,
    1e-4,
    2.5e-4,
    5e-4,
    1e-3,
    2.5e-3,
    5e-3,
    1e-2,
    2.5e-2,
    5e-2,
    0.1,
    0.25,
    0.5,
    1.0,
    f64::INFINITY,
];
/// Upper bounds (seconds) of `sentinel_vlm_request_seconds`: 100 ms to 5 min.
pub const VLM_BUCKETS_S: [f64; 13] =
    [0.1, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 15.0, 30.0, 60.0, 120.0, 300.0, f64::INFINITY];

/// `outcome` label values: `ok`, then every refusal code's name in wire order.
pub fn outcome_names() -> [&'static str; OUTCOMES] {
    let mut names = ["ok"; OUTCOMES];
    for (i, code) in ErrorCode::ALL.iter().enumerate() {
        names[i + 1] = code.name();
    }
    names
}

/// Number of `outcome` values.
pub const OUTCOMES: usize = ErrorCode::ALL.len() + 1;

/// The `outcome` index of a verdict's error code (an unknown code counts as `internal`).
fn outcome_index(error: u32) -> usize {
    match ErrorCode::from_code(error) {
        Ok(None) => 0,
        Ok(Some(code)) => ErrorCode::ALL.iter().position(|c| *c == code).map_or(0, |i| i + 1),
        Err(_) => ErrorCode::ALL.iter().position(|c| *c == ErrorCode::Internal).map_or(0, |i| i + 1),
    }
}

/// `reason` label values of `sentinel_episodes_aborted_total`.
pub const ABORT_REASONS: [&str; 5] = ["client_died", "client_left", "idle_timeout", "shutdown", "other"];

/// The `reason` index of the daemon's own words for an abort.
fn abort_reason(why: &str) -> usize {
    match why {
        "client died" => 0,
        "client left without ending it" => 1,
        "idle timeout" => 2,
        "daemon shutdown" => 3,
        _ => 4,
    }
}

/// `success` label values of `sentinel_episodes_ended_total`.
pub const SUCCESS_LABELS: [&str; 3] = ["true", "false", "unknown"];

/// A histogram of atomics: `observe` is a binary search and three relaxed atomic operations
/// (the sum by compare-and-swap), so it can be used on the check path.
#[derive(Debug, Clone)]
pub struct AtomicHistogram {
    inner: Arc<HistogramInner>,
}

#[derive(Debug)]
struct HistogramInner {
    /// Upper bounds, increasing, the last one +inf.
    bounds: &'static [f64],
    /// Observations per bucket (not cumulative).
    counts: Box<[AtomicU64]>,
    /// The sum's f64 bits.
    sum_bits: AtomicU64,
}

impl AtomicHistogram {
    /// A histogram with these upper bounds (increasing, ending with `f64::INFINITY`).
    pub fn new(bounds: &'static [f64]) -> AtomicHistogram {
        assert!(bounds.last() == Some(&f64::INFINITY), "the last bucket bound is +inf");
        let counts = bounds.iter().map(|_| AtomicU64::new(0)).collect();
        AtomicHistogram { inner: Arc::new(HistogramInner { bounds, counts, sum_bits: AtomicU64::new(0) }) }
    }

    /// Counts one value (NaN is ignored).
    pub fn observe(&self, v: f64) {
        if v.is_nan() {
            return;
        }
        let i = self.inner.bounds.partition_point(|&b| b < v).min(self.inner.counts.len() - 1);
        self.inner.counts[i].fetch_add(1, Ordering::Relaxed);
        let _ = self
            .inner
            .sum_bits
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |bits| Some((f64::from_bits(bits) + v).to_bits()));
    }

    /// `(sum, count, per-bucket (upper bound, count))`; the count is the buckets' total.
    pub fn snapshot(&self) -> (f64, u64, Vec<(f64, u64)>) {
        let buckets: Vec<(f64, u64)> = self
            .inner
            .bounds
            .iter()
            .zip(self.inner.counts.iter())
            .map(|(b, c)| (*b, c.load(Ordering::Relaxed)))
            .collect();
        let count = buckets.iter().map(|(_, c)| c).sum();
        (f64::from_bits(self.inner.sum_bits.load(Ordering::Relaxed)), count, buckets)
    }
}

impl TypedMetric for AtomicHistogram {
    const TYPE: MetricType = MetricType::Histogram;
}

impl EncodeMetric for AtomicHistogram {
    fn encode(&self, mut encoder: MetricEncoder) -> Result<(), std::fmt::Error> {
        let (sum, count, buckets) = self.snapshot();
        encoder.encode_histogram::<NoLabelSet>(sum, count, &buckets, None)
    }

    fn metric_type(&self) -> MetricType {
        MetricType::Histogram
    }
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct TaskLabel {
    task: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct TaskOutcome {
    task: String,
    outcome: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct TaskDetector {
    task: String,
    detector: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct TaskSuccess {
    task: String,
    success: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct TaskReason {
    task: String,
    reason: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct ProviderLabel {
    provider: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct ProviderStatus {
    provider: String,
    status: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct ProviderState {
    provider: String,
    state: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct TriggerLabel {
    trigger: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct VersionLabel {
    version: String,
}

type HistogramFamily<S> = Family<S, AtomicHistogram, fn() -> AtomicHistogram>;

fn compute_histogram() -> AtomicHistogram {
    AtomicHistogram::new(&COMPUTE_BUCKETS_S)
}

fn vlm_histogram() -> AtomicHistogram {
    AtomicHistogram::new(&VLM_BUCKETS_S)
}

/// Every family the daemon's thread writes to (handles: clones share the series).
struct Families {
    checks: Family<TaskOutcome, Counter>,
    compute: HistogramFamily<TaskLabel>,
    alarms: Family<TaskDetector, Counter>,
    alarmed: Family<TaskLabel, Counter>,
    begun: Family<TaskLabel, Counter>,
    ended: Family<TaskSuccess, Counter>,
    aborted: Family<TaskReason, Counter>,
    checks_abandoned: Counter,
    open_episodes: Gauge,
    clients: Gauge,
    vlm_requests: Family<ProviderStatus, Counter>,
    vlm_seconds: HistogramFamily<ProviderLabel>,
    vlm_queries: Family<ProviderState, Counter>,
    reloads: Family<TriggerLabel, Counter>,
    calibrated: Gauge,
    rejected: Gauge,
}

impl Families {
    fn register(registry: &mut Registry) -> Families {
        let f = Families {
            checks: Family::default(),
            compute: Family::new_with_constructor(compute_histogram as fn() -> AtomicHistogram),
            alarms: Family::default(),
            alarmed: Family::default(),
            begun: Family::default(),
            ended: Family::default(),
            aborted: Family::default(),
            checks_abandoned: Counter::default(),
            open_episodes: Gauge::default(),
            clients: Gauge::default(),
            vlm_requests: Family::default(),
            vlm_seconds: Family::new_with_constructor(vlm_histogram as fn() -> AtomicHistogram),
            vlm_queries: Family::default(),
            reloads: Family::default(),
            calibrated: Gauge::default(),
            rejected: Gauge::default(),
        };
        let r = registry;
        r.register("checks", "Checks answered, by task and outcome (ok or the refusal code's name)", f.checks.clone());
        r.register(
            "check_compute_seconds",
            "Time to validate and score one check, from receiving it to the verdict (scored checks only)",
            f.compute.clone(),
        );
        r.register(
            "alarms",
            "Episodes in which a detector's cumulative score first crossed its calibrated threshold, by task and \
             detector (detector vlm: the VLM monitor's alarm)",
            f.alarms.clone(),
        );
        r.register(
            "alarmed_episodes",
            "Episodes that raised the combined alarm (the verdict's ALARM flag)",
            f.alarmed.clone(),
        );
        r.register("episodes_begun", "Episodes begun", f.begun.clone());
        r.register("episodes_ended", "Episodes ended by their client (END), by its success label", f.ended.clone());
        r.register(
            "episodes_aborted",
            "Episodes the daemon finalised as aborted, by reason (client_died, client_left, idle_timeout, shutdown)",
            f.aborted.clone(),
        );
        r.register(
            "checks_abandoned",
            "Checks dropped unserved because their client had given up on them",
            f.checks_abandoned.clone(),
        );
        r.register("open_episodes", "Episodes open now", f.open_episodes.clone());
        r.register("clients", "Clients connected now", f.clients.clone());
        r.register(
            "vlm_requests",
            "VLM requests finished, by provider and status (ok, unparsable: an answer without a readable \
             assessment, error: no answer after the retries)",
            f.vlm_requests.clone(),
        );
        r.register(
            "vlm_request_seconds",
            "Time of one VLM request, retries included, by provider",
            f.vlm_seconds.clone(),
        );
        r.register(
            "vlm_queries",
            "VLM queries decided (one per schedule firing, over the prompt variants), by provider and decision",
            f.vlm_queries.clone(),
        );
        r.register(
            "calibration_reloads",
            "Calibration folder re-reads, by trigger (poll: a file changed, sighup)",
            f.reloads.clone(),
        );
        r.register("calibrated_tasks", "Tasks with a calibration in force", f.calibrated.clone());
        r.register(
            "calibration_rejected_files",
            "Calibration files rejected (their task is uncalibrated)",
            f.rejected.clone(),
        );
        f
    }
}

/// The series of one task, resolved at its first BEGIN.
#[derive(Debug)]
struct TaskHandles {
    outcomes: [Counter; OUTCOMES],
    compute: AtomicHistogram,
    alarmed: Counter,
    vlm_alarm: Counter,
    begun: Counter,
    ended: [Counter; SUCCESS_LABELS.len()],
    aborted: [Counter; ABORT_REASONS.len()],
}

/// The series one open episode counts into, resolved at BEGIN ([`Metrics::episode_begun`]);
/// which alarms are first is decided by its [`crate::episode_record::EpisodeRecord`].
#[derive(Debug)]
pub struct EpisodeMetrics {
    task: Arc<TaskHandles>,
    /// The counter of each verdict slot with a calibrated threshold.
    detectors: [Option<Counter>; MAX_DETECTORS],
}

impl EpisodeMetrics {
    /// A check of the episode answered (`verdict.error` its outcome); `scored`: a fresh query
    /// scored, whose compute time counts.
    pub fn answered(&self, verdict: &Verdict, scored: bool) {
        self.task.outcomes[outcome_index(verdict.error)].inc();
        if scored {
            self.task.compute.observe(verdict.compute_us * 1e-6);
        }
    }

    /// The episode's first crossings `new` (one bit per verdict slot), and whether this verdict
    /// brought its first combined alarm and its first VLM alarm.
    pub fn alarms(&self, new: u32, first_alarm: bool, first_vlm_alarm: bool) {
        for (slot, counter) in self.detectors.iter().enumerate() {
            if new & (1 << slot) != 0
                && let Some(c) = counter
            {
                c.inc();
            }
        }
        if first_alarm {
            self.task.alarmed.inc();
        }
        if first_vlm_alarm {
            self.task.vlm_alarm.inc();
        }
    }
}

/// A VLM episode whose finished requests are still to be counted.
struct WatchedVlm {
    id: u64,
    episode: Arc<VlmEpisodeMonitor>,
    /// Queries already counted.
    seen: usize,
    ended: bool,
}

/// Why the endpoint could not start. Each OS error is written once: in the message (`Bind`,
/// whose `cause` is not a `source`), or as the source only (`Start`), since `sentineld` prints
/// a message and its sources joined by `: `.
#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    /// The address is taken or not this machine's.
    #[error("metrics.listen {address}: cannot listen: {cause}")]
    Bind {
        /// The address.
        address: SocketAddr,
        /// The cause (in the message, not the source chain).
        cause: std::io::Error,
    },
    /// The runtime or the thread.
    #[error("metrics endpoint: cannot start its runtime or thread")]
    Start(#[from] std::io::Error),
}

/// The recorder's counters, read at every scrape.
#[derive(Debug)]
struct RecordingCollector(StatsReader);

impl Collector for RecordingCollector {
    fn encode(&self, mut encoder: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        let s = self.0.read();
        let counters = [
            ("recording_bytes_written", "Bytes written to recording files.", s.bytes_written),
            ("recordings_written", "Episodes completely recorded (renamed into place).", s.recordings_written),
            (
                "recording_failures",
                "Episodes whose recording failed (a write, a sync, the rename, or the writer falling behind).",
                s.failures,
            ),
            ("recordings_deleted", "Finished recordings deleted by retention.", s.deleted_by_retention),
            ("recording_deleted_bytes", "Bytes of the recordings retention deleted.", s.deleted_bytes),
        ];
        for (name, help, value) in counters {
            let counter = ConstCounter::new(value);
            counter.encode(encoder.encode_descriptor(name, help, None, counter.metric_type())?)?;
        }
        let gauges = [
            ("recordings_open", "Recordings being written now.", s.open_recordings),
            ("recording_disk_bytes", "Bytes the recording folder holds as far as the daemon knows.", s.disk_bytes),
        ];
        for (name, help, value) in gauges {
            let gauge = ConstGauge::new(value.min(i64::MAX as u64) as i64);
            gauge.encode(encoder.encode_descriptor(name, help, None, gauge.metric_type())?)?;
        }
        Ok(())
    }
}

/// The endpoint's thread.
struct Server {
    address: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<JoinHandle<()>>,
}

impl Drop for Server {
    fn drop(&mut self) {
        self.stop.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

struct Enabled {
    families: Families,
    max_tasks: usize,
    tasks: HashMap<String, Arc<TaskHandles>>,
    overflow: Option<Arc<TaskHandles>>,
    /// Outcome counters of checks naming no known episode.
    no_episode: [Counter; OUTCOMES],
    /// Alarm counters by (task label, detector).
    detectors: HashMap<(String, String), Counter>,
    provider: String,
    vlm: Vec<WatchedVlm>,
    server: Server,
}

/// The daemon's metrics: off (every call does nothing) or an endpoint and its handles.
pub struct Metrics {
    on: Option<Enabled>,
}

impl std::fmt::Debug for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Metrics").field("address", &self.address()).finish_non_exhaustive()
    }
}

impl Metrics {
    /// No endpoint.
    pub fn off() -> Metrics {
        Metrics { on: None }
    }

    /// Starts the endpoint when `config.listen` is set (binding before returning, so a taken
    /// address is a start-up error); `recording` is read at every scrape, `vlm_provider` labels
    /// the VLM series.
    pub fn start(
        config: &MetricsConfig,
        recording: Option<StatsReader>,
        vlm_provider: Option<String>,
    ) -> Result<Metrics, MetricsError> {
        let Some(address) = config.address() else { return Ok(Metrics::off()) };
        let mut registry = Registry::with_prefix("sentinel");
        let families = Families::register(&mut registry);
        let build = Family::<VersionLabel, Gauge>::default();
        build.get_or_create(&VersionLabel { version: env!("CARGO_PKG_VERSION").into() }).set(1);
        registry.register("build_info", "Always 1, labelled with the daemon's version", build);
        let started = Gauge::<f64, AtomicU64>::default();
        started.set(SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64()));
        registry.register("start_time_seconds", "When the daemon started (Unix seconds)", started);
        let refused = Counter::default();
        registry.register(
            "metrics_connections_refused",
            "Connections to this endpoint closed at once because metrics.max_connections were open",
            refused.clone(),
        );
        if let Some(reader) = recording {
            registry.register_collector(Box::new(RecordingCollector(reader)));
        }
        let no_episode = outcome_counters(&families.checks, NO_TASK);
        let server = serve(address, config, Arc::new(registry), refused)?;
        if !server.address.ip().is_loopback() {
            tracing::warn!(
                address = %server.address,
                "the metrics endpoint is reachable from other machines and has no authentication"
            );
        }
        tracing::info!(address = %server.address, "metrics endpoint listening on http://{}{PATH}", server.address);
        Ok(Metrics {
            on: Some(Enabled {
                families,
                max_tasks: config.max_tasks,
                tasks: HashMap::new(),
                overflow: None,
                no_episode,
                detectors: HashMap::new(),
                provider: vlm_provider.unwrap_or_default(),
                vlm: Vec::new(),
                server,
            }),
        })
    }

    /// The address the endpoint listens on (port 0 resolved), when on.
    pub fn address(&self) -> Option<SocketAddr> {
        self.on.as_ref().map(|m| m.server.address)
    }

    /// An episode begun: resolves its task's series (first BEGIN of a task) and a counter for
    /// each slot with a finite threshold, returned for the episode's record (`None` when the
    /// endpoint is off); `vlm` is watched for finished requests.
    pub fn episode_begun(
        &mut self,
        id: u64,
        task: &str,
        slot_names: &[Option<String>],
        thresholds: &[f64; MAX_DETECTORS],
        vlm: Option<Arc<VlmEpisodeMonitor>>,
    ) -> Option<EpisodeMetrics> {
        let m = self.on.as_mut()?;
        let handles = m.task(task);
        handles.begun.inc();
        let label = m.label_of(task).to_owned();
        let mut detectors: [Option<Counter>; MAX_DETECTORS] = Default::default();
        for (slot, name) in slot_names.iter().enumerate().take(MAX_DETECTORS) {
            if let Some(name) = name
                && thresholds[slot].is_finite()
            {
                let key = (label.clone(), name.clone());
                let counter = m.detectors.entry(key).or_insert_with(|| {
                    m.families.alarms.get_or_create_owned(&TaskDetector { task: label.clone(), detector: name.clone() })
                });
                detectors[slot] = Some(counter.clone());
            }
        }
        if let Some(episode) = vlm {
            m.vlm.push(WatchedVlm { id, episode, seen: 0, ended: false });
        }
        Some(EpisodeMetrics { task: handles, detectors })
    }

    /// A check answered that names no open episode (`verdict.error` its outcome); checks of an
    /// open episode count through its [`EpisodeMetrics`].
    pub fn check_without_episode(&self, verdict: &Verdict) {
        if let Some(m) = &self.on {
            m.no_episode[outcome_index(verdict.error)].inc();
        }
    }

    /// A check dropped unserved (its client gave up on it).
    pub fn check_abandoned(&self) {
        if let Some(m) = &self.on {
            m.families.checks_abandoned.inc();
        }
    }

    /// Episode `id` finalised: ended by its client with `success`, or `aborted` for `why` (the
    /// daemon's words: "client died", "idle timeout", ...); `episode` its handles.
    pub fn episode_finalised(
        &mut self,
        id: u64,
        episode: Option<EpisodeMetrics>,
        success: Option<bool>,
        aborted: bool,
        why: &str,
    ) {
        let Some(m) = &mut self.on else { return };
        if let Some(w) = m.vlm.iter_mut().find(|w| w.id == id) {
            w.ended = true;
        }
        let Some(e) = episode else { return };
        if aborted {
            e.task.aborted[abort_reason(why)].inc();
        } else {
            let i = match success {
                Some(true) => 0,
                Some(false) => 1,
                None => 2,
            };
            e.task.ended[i].inc();
        }
    }

    /// Clients connected and episodes open now.
    pub fn set_counts(&self, clients: usize, open_episodes: usize) {
        if let Some(m) = &self.on {
            m.families.clients.set(clients as i64);
            m.families.open_episodes.set(open_episodes as i64);
        }
    }

    /// The calibrations in force (at start and after every reload).
    pub fn calibrations(&self, calibrated: usize, rejected: usize) {
        if let Some(m) = &self.on {
            m.families.calibrated.set(calibrated as i64);
            m.families.rejected.set(rejected as i64);
        }
    }

    /// The calibration folder was re-read (`forced`: by SIGHUP).
    pub fn calibration_reloaded(&self, forced: bool, calibrated: usize, rejected: usize) {
        if let Some(m) = &self.on {
            let trigger = if forced { "sighup" } else { "poll" };
            m.families.reloads.get_or_create(&TriggerLabel { trigger: trigger.into() }).inc();
        }
        self.calibrations(calibrated, rejected);
    }

    /// The housekeeping tick: counts the VLM requests finished since the last tick.
    pub fn housekeeping(&mut self) {
        let Some(m) = &mut self.on else { return };
        if m.vlm.is_empty() {
            return;
        }
        let provider = m.provider.clone();
        let f = &m.families;
        m.vlm.retain_mut(|w| {
            let status = w.episode.status();
            if status.queries as usize > w.seen {
                let answers = w.episode.answers();
                for record in answers.iter().skip(w.seen) {
                    let state = ProviderState { provider: provider.clone(), state: record.state.name().into() };
                    f.vlm_queries.get_or_create(&state).inc();
                    for answer in &record.answers {
                        let status = match (&answer.text, &answer.assessment) {
                            (None, _) => "error",
                            (Some(_), None) => "unparsable",
                            (Some(_), Some(_)) => "ok",
                        };
                        let label = ProviderStatus { provider: provider.clone(), status: status.into() };
                        f.vlm_requests.get_or_create(&label).inc();
                        f.vlm_seconds
                            .get_or_create(&ProviderLabel { provider: provider.clone() })
                            .observe(answer.latency_s);
                    }
                }
                w.seen = w.seen.max(answers.len());
            }
            !(w.ended && !status.in_flight && w.seen >= status.queries as usize)
        });
    }
}

impl Enabled {
    /// The `task` label of `task`: itself, or [`OVERFLOW_TASK`] past `max_tasks`.
    fn label_of<'a>(&self, task: &'a str) -> &'a str {
        if self.tasks.contains_key(task) || self.tasks.len() < self.max_tasks { task } else { OVERFLOW_TASK }
    }

    /// The series of `task` (created at its first BEGIN).
    fn task(&mut self, task: &str) -> Arc<TaskHandles> {
        if let Some(h) = self.tasks.get(task) {
            return h.clone();
        }
        if self.tasks.len() >= self.max_tasks {
            if self.overflow.is_none() {
                self.overflow = Some(Arc::new(self.new_task(OVERFLOW_TASK)));
            }
            return self.overflow.clone().expect("set");
        }
        let h = Arc::new(self.new_task(task));
        self.tasks.insert(task.to_owned(), h.clone());
        h
    }

    fn new_task(&self, task: &str) -> TaskHandles {
        let f = &self.families;
        let label = || TaskLabel { task: task.to_owned() };
        TaskHandles {
            outcomes: outcome_counters(&f.checks, task),
            compute: f.compute.get_or_create_owned(&label()),
            alarmed: f.alarmed.get_or_create_owned(&label()),
            vlm_alarm: f.alarms.get_or_create_owned(&TaskDetector { task: task.into(), detector: VLM_DETECTOR.into() }),
            begun: f.begun.get_or_create_owned(&label()),
            ended: SUCCESS_LABELS
                .map(|s| f.ended.get_or_create_owned(&TaskSuccess { task: task.into(), success: s.into() })),
            aborted: ABORT_REASONS
                .map(|r| f.aborted.get_or_create_owned(&TaskReason { task: task.into(), reason: r.into() })),
        }
    }
}

fn outcome_counters(checks: &Family<TaskOutcome, Counter>, task: &str) -> [Counter; OUTCOMES] {
    outcome_names().map(|o| checks.get_or_create_owned(&TaskOutcome { task: task.into(), outcome: o.into() }))
}

/// Binds `address` and starts the endpoint's thread.
fn serve(
    address: SocketAddr,
    config: &MetricsConfig,
    registry: Arc<Registry>,
    refused: Counter,
) -> Result<Server, MetricsError> {
    let listener = std::net::TcpListener::bind(address).map_err(|cause| MetricsError::Bind { address, cause })?;
    listener.set_nonblocking(true)?;
    let bound = listener.local_addr()?;
    let runtime = tokio::runtime::Builder::new_current_thread().enable_io().enable_time().build()?;
    let (stop, stopped) = tokio::sync::oneshot::channel();
    let limits = (config.max_connections, Duration::from_secs_f64(config.timeout_s));
    let thread = std::thread::Builder::new().name("sentineld-metrics".into()).spawn(move || {
        runtime.block_on(accept_loop(listener, registry, refused, limits, stopped));
    })?;
    Ok(Server { address: bound, stop: Some(stop), thread: Some(thread) })
}

async fn accept_loop(
    listener: std::net::TcpListener,
    registry: Arc<Registry>,
    refused: Counter,
    (max_connections, timeout): (usize, Duration),
    mut stopped: tokio::sync::oneshot::Receiver<()>,
) {
    let listener = match tokio::net::TcpListener::from_std(listener) {
        Ok(l) => l,
        Err(e) => {
            tracing::error!(error = %e, "metrics endpoint: cannot use the listening socket");
            return;
        }
    };
    let permits = Arc::new(tokio::sync::Semaphore::new(max_connections));
    loop {
        let (stream, _) = tokio::select! {
            _ = &mut stopped => return,
            accepted = listener.accept() => match accepted {
                Ok(a) => a,
                Err(e) => {
                    // Out of file descriptors and the like: wait a little rather than spin.
                    tracing::debug!(error = %e, "metrics endpoint: accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
        };
        let Ok(permit) = permits.clone().try_acquire_owned() else {
            refused.inc();
            drop(stream);
            continue;
        };
        let registry = registry.clone();
        tokio::spawn(async move {
            let _permit = permit;
            let service = hyper::service::service_fn(move |request| {
                let registry = registry.clone();
                async move { Ok::<_, Infallible>(respond(&request, &registry)) }
            });
            let connection = hyper::server::conn::http1::Builder::new()
                .timer(hyper_util::rt::TokioTimer::new())
                .header_read_timeout(timeout)
                .max_buf_size(MAX_REQUEST_BYTES)
                .max_headers(MAX_REQUEST_HEADERS)
                .keep_alive(false)
                .serve_connection(hyper_util::rt::TokioIo::new(stream), service);
            match tokio::time::timeout(timeout, connection).await {
                Ok(Err(e)) => tracing::debug!(error = %e, "metrics endpoint: connection failed"),
                Err(_) => tracing::debug!("metrics endpoint: connection timed out"),
                Ok(Ok(())) => {}
            }
        });
    }
}

/// The answer to one request: the exposition for `GET /metrics`, 404 elsewhere, 405 for other
/// methods.
fn respond<B>(request: &Request<B>, registry: &Registry) -> Response<Full<Bytes>> {
    let plain = |status: StatusCode, text: &str| {
        let mut r = Response::new(Full::new(Bytes::from(text.to_owned())));
        *r.status_mut() = status;
        r.headers_mut().insert(hyper::header::CONTENT_TYPE, hyper::header::HeaderValue::from_static("text/plain"));
        r
    };
    if request.uri().path() != PATH {
        return plain(StatusCode::NOT_FOUND, "not found: this endpoint serves GET /metrics\n");
    }
    if request.method() != Method::GET && request.method() != Method::HEAD {
        let mut r = plain(StatusCode::METHOD_NOT_ALLOWED, "only GET and HEAD\n");
        r.headers_mut().insert(hyper::header::ALLOW, hyper::header::HeaderValue::from_static("GET, HEAD"));
        return r;
    }
    let mut body = String::with_capacity(16 * 1024);
    if let Err(e) = prometheus_client::encoding::prometheus_text::encode(&mut body, registry) {
        return plain(StatusCode::INTERNAL_SERVER_ERROR, &format!("cannot encode the metrics: {e}\n"));
    }
    let mut r = Response::new(Full::new(Bytes::from(body)));
    r.headers_mut().insert(
        hyper::header::CONTENT_TYPE,
        hyper::header::HeaderValue::from_static(prometheus_client::encoding::prometheus_text::CONTENT_TYPE),
    );
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_sum_and_count() {
        let h = AtomicHistogram::new(&COMPUTE_BUCKETS_S);
        for v in [5e-6, 1e-5, 2e-5, 0.3, 7.0, f64::NAN] {
            h.observe(v);
        }
        let (sum, count, buckets) = h.snapshot();
        assert_eq!(count, 5);
        assert!((sum - (5e-6 + 1e-5 + 2e-5 + 0.3 + 7.0)).abs() < 1e-12, "{sum}");
        // le is inclusive: 5e-6 and 1e-5 in the first bucket, 2e-5 in the second.
        assert_eq!(buckets[0], (1e-5, 2));
        assert_eq!(buckets[1], (2.5e-5, 1));
        assert_eq!(buckets[14], (0.5, 1));
        assert_eq!(*buckets.last().unwrap(), (f64::INFINITY, 1));
    }

    /// Figures, not assertions on time: what one check costs the daemon's thread with the
    /// endpoint on, and the size and encoding time of a scrape at `max_tasks` tasks.
    /// `cargo test -p sentineld --lib metrics::tests::figures -- --nocapture`
    #[test]
    fn figures_per_check_cost_and_scrape_size() {
        let config = MetricsConfig { listen: "127.0.0.1:0".into(), max_connections: 1, timeout_s: 1.0, max_tasks: 64 };
        let mut m = Metrics::start(&config, None, None).unwrap();
        let names: Vec<Option<String>> = sentinel_core::wire::detector::FIXED_NAMES.map(|n| Some(n.to_owned())).into();
        let mut thresholds = [f64::INFINITY; MAX_DETECTORS];
        thresholds[0] = 1.0;
        thresholds[4] = 1.0;
        let mut status = crate::alarm_counts::AlarmCounts::default();
        let mut episodes: Vec<crate::episode_record::EpisodeRecord> = (0..80u64)
            .map(|id| {
                let task = format!("task{id}");
                let metrics = m.episode_begun(id, &task, &names, &thresholds, None);
                crate::episode_record::EpisodeRecord::new(status.begun(&task, &names, false), metrics)
            })
            .collect();
        let mut verdict = Verdict { compute_us: 420.0, ..Verdict::default() };
        let checks = 400_000u64;
        let start = std::time::Instant::now();
        for i in 0..checks {
            verdict.alarm_mask = ((i / 80) % 2) as u32;
            episodes[(i % 80) as usize].answered(std::hint::black_box(&verdict), true);
        }
        let per_check = start.elapsed().as_secs_f64() / checks as f64;
        use std::io::{Read, Write};
        let start = std::time::Instant::now();
        let mut stream = std::net::TcpStream::connect(m.address().unwrap()).unwrap();
        write!(stream, "GET {PATH} HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
        let mut text = String::new();
        stream.read_to_string(&mut text).unwrap();
        let scrape = start.elapsed().as_secs_f64();
        assert!(text.starts_with("HTTP/1.1 200"), "{text}");
        // 64 tasks of their own, the other 16 under "*": 5000 checks each.
        assert!(text.contains("sentinel_checks_total{task=\"task0\",outcome=\"ok\"} 5000\n"), "{text}");
        assert!(text.contains("sentinel_checks_total{task=\"*\",outcome=\"ok\"} 80000\n"));
        assert!(text.contains("sentinel_alarms_total{task=\"task0\",detector=\"stac_mmd\"} 1\n"));
        assert!(!text.contains("task79"));
        eprintln!(
            "metrics: {:.0} ns per check (outcome, histogram, alarm check, status counts); a scrape of 65 tasks: {} KiB, {:.2} ms",
            per_check * 1e9,
            text.len() / 1024,
            scrape * 1e3
        );
    }

    #[test]
    fn outcomes_and_reasons() {
        let names = outcome_names();
        assert_eq!(names[0], "ok");
        assert_eq!(names[outcome_index(0)], "ok");
        assert_eq!(names[outcome_index(sentinel_core::wire::error_code::OUT_OF_ORDER)], "out_of_order");
        assert_eq!(names[outcome_index(sentinel_core::wire::error_code::NOT_OWNER)], "not_owner");
        assert_eq!(names[outcome_index(999)], "internal");
        assert_eq!(ABORT_REASONS[abort_reason("idle timeout")], "idle_timeout");
        assert_eq!(ABORT_REASONS[abort_reason("something new")], "other");
    }
}
