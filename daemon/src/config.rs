//! `sentineld.toml`: serde data whose defaults are the sections' `impl Default` (the values of
//! the shipped `config/sentineld.toml`, proven equal by a test), validated once at start-up.

use std::path::{Path, PathBuf};

use sentinel_core::config_file::ConfigFileError;
use sentinel_core::wire::{MAX_SCALARS, ServiceNames};
use serde::{Deserialize, Serialize};

/// The shipped `config/sentineld.toml`: every key with its default value and its documentation
/// (`sentineld --print-default-config`). It parses to exactly [`DaemonConfig::default`].
pub const DEFAULT_CONFIG: &str = include_str!("../../config/sentineld.toml");

/// How the daemon waits for requests.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WakeMode {
    /// WaitSet, woken by client notifications.
    Event,
    /// Spin over the ports.
    BusyPoll,
}

/// `[service]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceConfig {
    /// Service-name prefix.
    pub prefix: String,
    /// Wake-up mode.
    pub wake: WakeMode,
    /// Most clients.
    pub max_clients: usize,
    /// Most open episodes.
    pub max_episodes: usize,
    /// Housekeeping tick, ms.
    pub tick_ms: u64,
    /// Liveness watcher period, ms.
    pub liveness_ms: u64,
    /// Idle timeout of an episode, s (0: never).
    pub idle_timeout_s: f64,
    /// Previous requests held zero-copy per client.
    pub held_requests_per_client: usize,
    /// The private iceoryx2 domain's directory ("": `$SENTINEL_RUNTIME_DIR`, else iceoryx2's
    /// own domain); see [`crate::runtime`].
    pub runtime_dir: PathBuf,
    /// Scheduling niceness the daemon gives itself at start (-20..=19; lower runs first), so
    /// that it keeps the CPU it needs when many client processes exit or start at once. A
    /// value below the current one needs `CAP_SYS_NICE` or `RLIMIT_NICE` (systemd: `Nice=`);
    /// without, the daemon logs once and runs at the niceness it has.
    pub nice: i32,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            prefix: "sentinel".into(),
            wake: WakeMode::Event,
            max_clients: 128,
            max_episodes: 256,
            tick_ms: 100,
            liveness_ms: 250,
            idle_timeout_s: 600.0,
            held_requests_per_client: 8,
            runtime_dir: PathBuf::new(),
            nice: -5,
        }
    }
}

/// `[limits]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LimitsConfig {
    /// Largest B.
    pub max_batch: usize,
    /// Largest h.
    pub max_horizon: usize,
    /// Largest |A|.
    pub max_action_dim: usize,
    /// Largest S.
    pub max_scalars: usize,
    /// Largest frame in bytes.
    pub max_frame_bytes: usize,
    /// Compute times kept for the percentiles.
    pub compute_history: usize,
    /// Most multiply-adds one check may cost (`crate::admission::check_madds`).
    pub max_check_madds: u64,
    /// Most bytes one open episode may hold (STAC workspace, previous-batch copy, recording buffers).
    pub max_episode_bytes: u64,
    /// Most bytes all open episodes together may hold.
    pub max_open_bytes: u64,
}

impl Default for LimitsConfig {
    fn default() -> Self {
        LimitsConfig {
            max_batch: 1024,
            max_horizon: 256,
            max_action_dim: 64,
            max_scalars: MAX_SCALARS,
            max_frame_bytes: 8 << 20,
            compute_history: 4096,
            max_check_madds: 500_000_000,
            max_episode_bytes: 256 << 20,
            max_open_bytes: 1 << 30,
        }
    }
}

/// `[tasks]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TasksConfig {
    /// Folder of task settings files (`<task>.toml`) that add tasks or override the built-in
    /// presets, which are embedded in the binary ("" none: the default; the presets alone).
    pub dir: PathBuf,
    /// Calibration folder ("" none).
    pub calibration_dir: PathBuf,
    /// Seconds between calibration folder scans.
    pub reload_poll_s: f64,
}

impl Default for TasksConfig {
    fn default() -> Self {
        TasksConfig { dir: PathBuf::new(), calibration_dir: "calibration".into(), reload_poll_s: 2.0 }
    }
}

/// `[recording]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecordingConfig {
    /// Recording folder ("" none).
    pub dir: PathBuf,
    /// Tasks recorded (`"*"`: all).
    pub tasks: Vec<String>,
    /// Record frames too.
    pub frames: bool,
    /// Queued episodes above which the writer's backlog is logged.
    pub queue: usize,
    /// In-memory buffers per recorded episode, bytes (at least one query's worth is kept).
    pub buffer_bytes: usize,
    /// Retention: most bytes the finished recordings may hold (0: no limit).
    pub max_total_bytes: u64,
    /// Retention: finished recordings older than this many seconds are deleted (0: never).
    pub max_age_s: f64,
}

impl Default for RecordingConfig {
    fn default() -> Self {
        RecordingConfig {
            dir: PathBuf::new(),
            tasks: vec!["*".into()],
            frames: true,
            queue: 64,
            buffer_bytes: 8 << 20,
            max_total_bytes: 20 << 30,
            max_age_s: 0.0,
        }
    }
}

/// How the VLM monitor's alarm combines with STAC's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Combine {
    /// Alarm when STAC or the VLM alarms (the paper's Sentinel).
    Or,
    /// Alarm only when both have alarmed.
    And,
}

/// `[vlm.tasks.NAME]` of `sentineld.toml`: per-task overrides of `[vlm]` (the VLM monitor's own
/// per-task settings are `[tasks.NAME]` of its file, `sentinel_vlm::TaskVlmConfig`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SentineldVlmTaskSection {
    /// Overrides `vlm.combine`.
    pub combine: Option<Combine>,
    /// A folder holding this task's recorded episodes (episode folders directly inside).
    pub references_dir: Option<PathBuf>,
}

/// `[vlm]` of `sentineld.toml`: whether and how the daemon runs the VLM task-progress monitor
/// (the monitor's own settings are in the file `config` names, `sentinel_vlm::VlmConfig`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SentineldVlmSection {
    /// The VLM monitor's configuration file (`docs/vlm.md`; "" none: no VLM monitor).
    pub config: PathBuf,
    /// How the VLM alarm combines with STAC's.
    pub combine: Combine,
    /// Recorded episodes (`<dir>/<task>/<episode>/`) to take reference frames from ("": the
    /// recording folder).
    pub references_dir: PathBuf,
    /// Most successful episodes of a task read for its reference frames (newest first).
    pub reference_episodes: usize,
    /// Seconds the recorder waits, after END, for a VLM query still in flight before it writes
    /// `vlm.json` without it.
    pub answer_wait_s: f64,
    /// Ended episodes whose answers stay retrievable by clients.
    pub keep_ended: usize,
    /// Per-task overrides.
    pub tasks: std::collections::BTreeMap<String, SentineldVlmTaskSection>,
}

impl Default for SentineldVlmSection {
    fn default() -> Self {
        SentineldVlmSection {
            config: PathBuf::new(),
            combine: Combine::Or,
            references_dir: PathBuf::new(),
            reference_episodes: 4,
            answer_wait_s: 120.0,
            keep_ended: 64,
            tasks: std::collections::BTreeMap::new(),
        }
    }
}

impl SentineldVlmSection {
    /// The combination rule of `task`.
    pub fn combine_of(&self, task: &str) -> Combine {
        self.tasks.get(task).and_then(|t| t.combine).unwrap_or(self.combine)
    }
}

/// `[metrics]`: the opt-in Prometheus endpoint (`docs/metrics.md`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MetricsConfig {
    /// `IP:PORT` the HTTP endpoint `/metrics` listens on ("": no endpoint, the default).
    pub listen: String,
    /// Most HTTP connections served at once; further ones are closed at once.
    pub max_connections: usize,
    /// Seconds one connection may take, request and answer together.
    pub timeout_s: f64,
    /// Most tasks with their own series; episodes of further tasks are counted under `task="*"`.
    pub max_tasks: usize,
}

impl Default for MetricsConfig {
    fn default() -> Self {
        MetricsConfig { listen: String::new(), max_connections: 4, timeout_s: 5.0, max_tasks: 64 }
    }
}

impl MetricsConfig {
    /// The address to listen on, when the endpoint is on (validated at start-up).
    pub fn address(&self) -> Option<std::net::SocketAddr> {
        self.listen.parse().ok()
    }
}

/// `[compute]`: the threads a check's STAC computation is split over, and whether idle loop
/// time precomputes each episode's next query (`docs/sentineld.md`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ComputeConfig {
    /// Threads per check, the event-loop thread included (1: no pool, the loop thread alone).
    pub threads: usize,
    /// Whether the loop, when it finds nothing to serve, precomputes what each episode's next
    /// check needs from its last batch alone (shorter checks, some more CPU per check).
    pub precompute: bool,
    /// With `threads > 1`: whether the other threads are kept ready for a check (spinning
    /// while one runs and around each episode's expected next check, parked otherwise:
    /// `crate::compute::keeper`) instead of sleeping in rayon between parallel sections.
    pub keep_ready: bool,
    /// With `threads > 1`: the least work a check must have, `n^2 D` (`n = 2 B` pooled samples,
    /// `D` the overlap dimension), to be split over the threads; smaller ones run on the
    /// event-loop thread alone ([`sentinel_core::stac::DEFAULT_MIN_PARALLEL_WORK`]; 0 splits
    /// every check of at least 128 pooled samples).
    pub min_parallel_work: usize,
}

impl Default for ComputeConfig {
    fn default() -> Self {
        ComputeConfig {
            threads: 1,
            precompute: true,
            keep_ready: false,
            min_parallel_work: sentinel_core::stac::DEFAULT_MIN_PARALLEL_WORK,
        }
    }
}

/// `[events]`: the observation stream `<prefix>/events` (`docs/observe.md`, `docs/wire.md`).
/// The publisher never blocks: a full subscriber buffer loses its oldest event.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EventsConfig {
    /// Whether the daemon publishes events at all.
    pub enabled: bool,
    /// Most subscribers at once (a further one is refused by iceoryx2 when it connects).
    pub max_subscribers: usize,
    /// Events each subscriber's queue holds before the oldest is overwritten.
    pub buffer: usize,
    /// Recent events a subscriber receives when it connects.
    pub history: usize,
}

impl Default for EventsConfig {
    fn default() -> Self {
        EventsConfig { enabled: true, max_subscribers: 8, buffer: 256, history: 64 }
    }
}

/// `[log]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LogConfig {
    /// tracing env filter.
    pub filter: String,
}

impl Default for LogConfig {
    fn default() -> Self {
        LogConfig { filter: "info".into() }
    }
}

/// The whole configuration. Every section may be left out of a user file, and every key of a
/// section: what is left out takes the section's `impl Default`, the value in
/// [`DEFAULT_CONFIG`].
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DaemonConfig {
    /// `[service]`.
    pub service: ServiceConfig,
    /// `[limits]`.
    pub limits: LimitsConfig,
    /// `[tasks]`.
    pub tasks: TasksConfig,
    /// `[recording]`.
    pub recording: RecordingConfig,
    /// `[log]`.
    pub log: LogConfig,
    /// `[vlm]`.
    pub vlm: SentineldVlmSection,
    /// `[metrics]`.
    pub metrics: MetricsConfig,
    /// `[compute]`.
    pub compute: ComputeConfig,
    /// `[events]`.
    pub events: EventsConfig,
}

impl DaemonConfig {
    /// Reads and validates a file; keys it leaves out keep their default. Relative paths the
    /// file sets ([`RELATIVE_PATH_KEYS`]) are taken relative to the file's folder.
    pub fn load(path: &Path) -> Result<DaemonConfig, ConfigFileError> {
        let text = std::fs::read_to_string(path).map_err(|cause| ConfigFileError::read(path, cause))?;
        let absolute = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
        let folder = absolute.parent().unwrap_or(Path::new("/"));
        Self::parse_in(&text, &path.display().to_string(), Some(folder))
    }

    /// Parses TOML text (keys it leaves out keep their default), then validates it. Relative
    /// paths stay relative to the working directory (as in the default).
    pub fn parse(text: &str, origin: &str) -> Result<DaemonConfig, ConfigFileError> {
        Self::parse_in(text, origin, None)
    }

    /// [`DaemonConfig::parse`], with the relative paths `text` sets for
    /// [`RELATIVE_PATH_KEYS`] joined onto `folder` when there is one. Keys `text` leaves out
    /// keep the default's value, relative to the working directory.
    pub fn parse_in(text: &str, origin: &str, folder: Option<&Path>) -> Result<DaemonConfig, ConfigFileError> {
        let parse_err = |cause: toml::de::Error| ConfigFileError::toml(origin, cause);
        let mut user: toml::Table = text.parse().map_err(parse_err)?;
        if let Some(folder) = folder {
            resolve_relative_paths(&mut user, folder);
        }
        let config: DaemonConfig = toml::Value::Table(user).try_into().map_err(parse_err)?;
        config.validate(origin)?;
        Ok(config)
    }

    fn validate(&self, origin: &str) -> Result<(), ConfigFileError> {
        let invalid = |key: &'static str, reason: String| Err(ConfigFileError::invalid(origin, key, reason));
        let s = &self.service;
        if let Err(e) = ServiceNames::new(&s.prefix) {
            return invalid("service.prefix", e.to_string());
        }
        if !(1..=4096).contains(&s.max_clients) {
            return invalid("service.max_clients", format!("must be 1..=4096, got {}", s.max_clients));
        }
        if !(1..=65536).contains(&s.max_episodes) {
            return invalid("service.max_episodes", format!("must be 1..=65536, got {}", s.max_episodes));
        }
        if !(1..=10_000).contains(&s.tick_ms) {
            return invalid("service.tick_ms", format!("must be 1..=10000, got {}", s.tick_ms));
        }
        if !(10..=60_000).contains(&s.liveness_ms) {
            return invalid("service.liveness_ms", format!("must be 10..=60000, got {}", s.liveness_ms));
        }
        if !(s.idle_timeout_s.is_finite() && s.idle_timeout_s >= 0.0) {
            return invalid("service.idle_timeout_s", format!("must be finite and >= 0, got {}", s.idle_timeout_s));
        }
        if s.held_requests_per_client > 256 {
            return invalid(
                "service.held_requests_per_client",
                format!("must be 0..=256, got {}", s.held_requests_per_client),
            );
        }
        if !s.runtime_dir.as_os_str().is_empty() && !s.runtime_dir.is_absolute() {
            return invalid("service.runtime_dir", format!("must be an absolute path, got {:?}", s.runtime_dir));
        }
        if !(-20..=19).contains(&s.nice) {
            return invalid("service.nice", format!("must be -20..=19, got {}", s.nice));
        }
        if !(1..=256).contains(&self.compute.threads) {
            return invalid("compute.threads", format!("must be 1..=256, got {}", self.compute.threads));
        }
        let l = &self.limits;
        for (key, value, max) in [
            ("limits.max_batch", l.max_batch, 1 << 16),
            ("limits.max_horizon", l.max_horizon, 1 << 16),
            ("limits.max_action_dim", l.max_action_dim, 1 << 16),
            ("limits.compute_history", l.compute_history, 1 << 24),
            ("limits.max_frame_bytes", l.max_frame_bytes, 1 << 30),
        ] {
            if !(1..=max).contains(&value) {
                return invalid(key, format!("must be 1..={max}, got {value}"));
            }
        }
        if l.max_horizon < 2 {
            return invalid("limits.max_horizon", "must be at least 2 (k < h)".into());
        }
        if l.max_scalars > MAX_SCALARS {
            return invalid("limits.max_scalars", format!("must be 0..={MAX_SCALARS}, got {}", l.max_scalars));
        }
        if !(self.tasks.reload_poll_s.is_finite() && self.tasks.reload_poll_s > 0.0) {
            return invalid("tasks.reload_poll_s", format!("must be finite and > 0, got {}", self.tasks.reload_poll_s));
        }
        if l.max_check_madds == 0 {
            return invalid("limits.max_check_madds", "must be at least 1".into());
        }
        if l.max_episode_bytes < 1 << 20 {
            return invalid(
                "limits.max_episode_bytes",
                format!("must be at least 1048576, got {}", l.max_episode_bytes),
            );
        }
        if l.max_open_bytes < l.max_episode_bytes {
            return invalid(
                "limits.max_open_bytes",
                format!(
                    "must be at least limits.max_episode_bytes = {}, got {}",
                    l.max_episode_bytes, l.max_open_bytes
                ),
            );
        }
        let r = &self.recording;
        if !(64 * 1024..=1 << 32).contains(&r.buffer_bytes) {
            return invalid("recording.buffer_bytes", format!("must be 65536..=4294967296, got {}", r.buffer_bytes));
        }
        if !(r.max_age_s.is_finite() && r.max_age_s >= 0.0) {
            return invalid("recording.max_age_s", format!("must be finite and >= 0, got {}", r.max_age_s));
        }
        if !r.dir.as_os_str().is_empty()
            && let Ok(meta) = std::fs::metadata(&r.dir)
            && !meta.is_dir()
        {
            return invalid("recording.dir", format!("{} exists and is not a directory", r.dir.display()));
        }
        if self.recording.queue == 0 {
            return invalid("recording.queue", "must be at least 1".into());
        }
        if self.recording.tasks.iter().any(|t| t.is_empty()) {
            return invalid("recording.tasks", "holds an empty task name".into());
        }
        let v = &self.vlm;
        if !(v.answer_wait_s.is_finite() && (0.0..=3600.0).contains(&v.answer_wait_s)) {
            return invalid("vlm.answer_wait_s", format!("must be 0..=3600 seconds, got {}", v.answer_wait_s));
        }
        if !(1..=1000).contains(&v.reference_episodes) {
            return invalid("vlm.reference_episodes", format!("must be 1..=1000, got {}", v.reference_episodes));
        }
        if v.keep_ended > 65536 {
            return invalid("vlm.keep_ended", format!("must be 0..=65536, got {}", v.keep_ended));
        }
        if !v.tasks.is_empty() && v.config.as_os_str().is_empty() {
            return invalid("vlm.tasks", "set, but no VLM monitor is configured (vlm.config is empty)".into());
        }
        let m = &self.metrics;
        if !m.listen.is_empty() && m.address().is_none() {
            return invalid(
                "metrics.listen",
                format!("must be IP:PORT (e.g. \"127.0.0.1:9464\") or \"\" for none, got {:?}", m.listen),
            );
        }
        if !(1..=1024).contains(&m.max_connections) {
            return invalid("metrics.max_connections", format!("must be 1..=1024, got {}", m.max_connections));
        }
        if !(m.timeout_s.is_finite() && (0.01..=600.0).contains(&m.timeout_s)) {
            return invalid("metrics.timeout_s", format!("must be 0.01..=600 seconds, got {}", m.timeout_s));
        }
        if !(1..=100_000).contains(&m.max_tasks) {
            return invalid("metrics.max_tasks", format!("must be 1..=100000, got {}", m.max_tasks));
        }
        let e = &self.events;
        for (key, value, range) in [
            ("events.max_subscribers", e.max_subscribers, 1..=64),
            ("events.buffer", e.buffer, 1..=65536),
            ("events.history", e.history, 0..=65536),
        ] {
            if !range.contains(&value) {
                return invalid(key, format!("must be {}..={}, got {value}", range.start(), range.end()));
            }
        }
        if let Err(e) = tracing_subscriber::EnvFilter::try_new(&self.log.filter) {
            return invalid("log.filter", format!("is not a tracing filter: {e}"));
        }
        Ok(())
    }

    /// Whether episodes of `task` are recorded.
    pub fn records(&self, task: &str) -> bool {
        !self.recording.dir.as_os_str().is_empty() && self.recording.tasks.iter().any(|t| t == "*" || t == task)
    }
}

/// The keys holding a file or folder that a configuration file may give relative to its own
/// folder (`vlm.tasks.*.references_dir` too). `service.runtime_dir` must be absolute.
pub const RELATIVE_PATH_KEYS: [&str; 5] =
    ["tasks.dir", "tasks.calibration_dir", "recording.dir", "vlm.config", "vlm.references_dir"];

/// Joins every non-empty relative path of [`RELATIVE_PATH_KEYS`] (and of
/// `vlm.tasks.*.references_dir`) in `user` onto `folder`. Values of the wrong type are left for
/// serde to name.
fn resolve_relative_paths(user: &mut toml::Table, folder: &Path) {
    fn resolve(value: Option<&mut toml::Value>, folder: &Path) {
        if let Some(toml::Value::String(path)) = value
            && !path.is_empty()
            && Path::new(path.as_str()).is_relative()
        {
            *path = folder.join(path.as_str()).to_string_lossy().into_owned();
        }
    }
    for key in RELATIVE_PATH_KEYS {
        let (section, name) = key.split_once('.').expect("dotted keys");
        if let Some(toml::Value::Table(table)) = user.get_mut(section) {
            resolve(table.get_mut(name), folder);
        }
    }
    if let Some(toml::Value::Table(vlm)) = user.get_mut("vlm")
        && let Some(toml::Value::Table(tasks)) = vlm.get_mut("tasks")
    {
        for (_, task) in tasks.iter_mut() {
            if let toml::Value::Table(task) = task {
                resolve(task.get_mut("references_dir"), folder);
            }
        }
    }
}

/// An empty path means "none".
pub fn optional_dir(path: &Path) -> Option<&Path> {
    (!path.as_os_str().is_empty()).then_some(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_file_parses_to_the_default() {
        let shipped = DaemonConfig::parse(DEFAULT_CONFIG, "config/sentineld.toml").unwrap();
        assert_eq!(shipped, DaemonConfig::default(), "config/sentineld.toml and the impl Default values differ");
    }

    #[test]
    fn the_shipped_file_documents_every_key() {
        // Every key of the code's default, with its value, is written out in the shipped file
        // (and no other: unknown keys are refused).
        let shipped: toml::Table = DEFAULT_CONFIG.parse().unwrap();
        let mut code = toml::Table::try_from(DaemonConfig::default()).unwrap();
        // `[vlm.tasks.NAME]` tables are examples (commented out): none by default.
        let vlm = code.get_mut("vlm").and_then(toml::Value::as_table_mut).unwrap();
        assert_eq!(vlm.remove("tasks"), Some(toml::Value::Table(toml::Table::new())));
        assert_eq!(code, shipped);
        let c = DaemonConfig::default();
        assert_eq!(c.service.prefix, "sentinel");
        assert_eq!(c.service.wake, WakeMode::Event);
        assert_eq!(c.limits.max_scalars, MAX_SCALARS);
        assert!(!c.records("pusht"), "no recording folder by default");
        assert!(c.vlm.config.as_os_str().is_empty(), "no VLM monitor by default");
        assert_eq!(c.vlm.combine, Combine::Or);
    }

    #[test]
    fn user_file_overrides_single_keys() {
        let c = DaemonConfig::parse(
            "[service]\nprefix = \"t/1\"\n[recording]\ndir = \"/tmp/r\"\ntasks = [\"pusht\"]",
            "test",
        )
        .unwrap();
        assert_eq!(c.service.prefix, "t/1");
        assert_eq!(c.service.max_clients, 128, "other keys keep the default");
        assert!(c.records("pusht") && !c.records("close_box"));
    }

    #[test]
    fn vlm_combine_per_task() {
        let c = DaemonConfig::parse(
            "[vlm]\nconfig = \"v.toml\"\ncombine = \"or\"\n[vlm.tasks.pusht]\ncombine = \"and\"",
            "test",
        )
        .unwrap();
        assert_eq!((c.vlm.combine_of("pusht"), c.vlm.combine_of("close_box")), (Combine::And, Combine::Or));
        assert_eq!(c.vlm.answer_wait_s, 120.0, "other [vlm] keys keep the default");
    }

    #[test]
    fn relative_paths_of_a_file_are_relative_to_its_folder() {
        let dir = tempfile::tempdir().unwrap();
        let folder = dir.path().join("etc");
        std::fs::create_dir(&folder).unwrap();
        let path = folder.join("sentineld.toml");
        std::fs::write(
            &path,
            "[tasks]\ndir = \"tasks\"\ncalibration_dir = \"../cal\"\n[recording]\ndir = \"/abs/rec\"\n\
             [vlm]\nconfig = \"vlm.toml\"\nreferences_dir = \"refs\"\n[vlm.tasks.pusht]\nreferences_dir = \"p\"\n\
             [vlm.tasks.close_box]\ncombine = \"and\"\n",
        )
        .unwrap();
        let c = DaemonConfig::load(&path).unwrap();
        assert_eq!(c.tasks.dir, folder.join("tasks"));
        assert_eq!(c.tasks.calibration_dir, folder.join("../cal"));
        assert_eq!(c.recording.dir, Path::new("/abs/rec"), "absolute paths are kept");
        assert_eq!(c.vlm.config, folder.join("vlm.toml"));
        assert_eq!(c.vlm.references_dir, folder.join("refs"));
        assert_eq!(c.vlm.tasks["pusht"].references_dir.as_deref(), Some(folder.join("p").as_path()));
        assert_eq!(c.vlm.tasks["close_box"].references_dir, None);

        // Keys the file leaves out keep the default, relative to the working
        // directory; an empty path stays "none".
        std::fs::write(&path, "[recording]\ndir = \"\"\n").unwrap();
        let c = DaemonConfig::load(&path).unwrap();
        let default = DaemonConfig::default();
        // No task folder by default: the built-in presets need none, wherever the daemon runs.
        assert_eq!(default.tasks.dir, Path::new(""));
        assert_eq!(c.tasks.dir, default.tasks.dir);
        assert_eq!(c.tasks.calibration_dir, default.tasks.calibration_dir);
        assert_eq!(c.recording.dir, Path::new(""));

        // A file named relative to the working directory still resolves against its folder.
        let relative = path.strip_prefix(std::env::current_dir().unwrap()).unwrap_or(&path);
        std::fs::write(&path, "[tasks]\ndir = \"tasks\"\n").unwrap();
        assert_eq!(DaemonConfig::load(relative).unwrap().tasks.dir, folder.join("tasks"));
        // Text parsed without a file keeps its paths as written.
        assert_eq!(DaemonConfig::parse("[tasks]\ndir = \"tasks\"", "t").unwrap().tasks.dir, Path::new("tasks"));
    }

    #[test]
    fn bad_keys_are_named() {
        let e = DaemonConfig::parse("[service]\nmax_clientz = 3", "f.toml").unwrap_err().to_string();
        assert!(e.contains("max_clientz"), "{e}");
        let e = DaemonConfig::parse("[servic]\nprefix = \"x\"", "f.toml").unwrap_err().to_string();
        assert!(e.contains("servic"), "{e}");
        let e = DaemonConfig::parse("[limits]\nmax_batch = 0", "f.toml").unwrap_err().to_string();
        assert!(e.contains("limits.max_batch") && e.contains("f.toml"), "{e}");
        let e = DaemonConfig::parse("[limits]\nmax_batch = \"big\"", "f.toml").unwrap_err().to_string();
        assert!(e.contains("max_batch"), "{e}");
        let e = DaemonConfig::parse("[service]\nwake = \"sometimes\"", "f.toml").unwrap_err().to_string();
        assert!(e.contains("sometimes") || e.contains("wake"), "{e}");
        let e = DaemonConfig::parse("[service]\nprefix = \"a b\"", "f.toml").unwrap_err().to_string();
        assert!(e.contains("service.prefix"), "{e}");
        let e = DaemonConfig::parse("[vlm]\ncombine = \"xor\"", "f.toml").unwrap_err().to_string();
        assert!(e.contains("xor") || e.contains("combine"), "{e}");
        let e = DaemonConfig::parse("[vlm]\nconfig = \"v.toml\"\n[vlm.tasks.pusht]\ncombin = \"and\"", "f.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("combin"), "{e}");
        let e = DaemonConfig::parse("[limits]\nmax_open_bytes = 5", "f.toml").unwrap_err().to_string();
        assert!(e.contains("limits.max_open_bytes"), "{e}");
        let e = DaemonConfig::parse("[recording]\nbuffer_bytes = 10", "f.toml").unwrap_err().to_string();
        assert!(e.contains("recording.buffer_bytes"), "{e}");
        let e = DaemonConfig::parse("[recording]\nmax_age_s = -1.0", "f.toml").unwrap_err().to_string();
        assert!(e.contains("recording.max_age_s"), "{e}");
        let e = DaemonConfig::parse("[vlm]\nanswer_wait_s = -1", "f.toml").unwrap_err().to_string();
        assert!(e.contains("vlm.answer_wait_s"), "{e}");
        for bad in ["localhost:9464", "127.0.0.1", "9464", "127.0.0.1:99999", "[::1]"] {
            let e = DaemonConfig::parse(&format!("[metrics]\nlisten = \"{bad}\""), "f.toml").unwrap_err().to_string();
            assert!(e.contains("metrics.listen") && e.contains("f.toml"), "{bad}: {e}");
        }
        let e = DaemonConfig::parse("[metrics]\nmax_connections = 0", "f.toml").unwrap_err().to_string();
        assert!(e.contains("metrics.max_connections"), "{e}");
        let e = DaemonConfig::parse("[metrics]\nlistn = \"127.0.0.1:1\"", "f.toml").unwrap_err().to_string();
        assert!(e.contains("listn"), "{e}");
        let c = DaemonConfig::parse("[metrics]\nlisten = \"[::1]:9464\"", "f.toml").unwrap();
        assert_eq!(c.metrics.address(), Some("[::1]:9464".parse().unwrap()));
        assert_eq!(DaemonConfig::default().metrics.address(), None, "off by default");
        for bad in ["0", "257"] {
            let e = DaemonConfig::parse(&format!("[compute]\nthreads = {bad}"), "f.toml").unwrap_err().to_string();
            assert!(e.contains("compute.threads") && e.contains("f.toml"), "{bad}: {e}");
        }
        let e = DaemonConfig::parse("[compute]\nthread = 2", "f.toml").unwrap_err().to_string();
        assert!(e.contains("thread"), "{e}");
        assert_eq!(DaemonConfig::default().compute.threads, 1);
        assert!(DaemonConfig::default().compute.precompute);
        assert!(!DaemonConfig::parse("[compute]\nprecompute = false", "f.toml").unwrap().compute.precompute);
        assert_eq!(DaemonConfig::parse("[compute]\nthreads = 2", "f.toml").unwrap().compute.threads, 2);
        assert!(!DaemonConfig::default().compute.keep_ready);
        assert!(DaemonConfig::parse("[compute]\nkeep_ready = true", "f.toml").unwrap().compute.keep_ready);
        assert_eq!(DaemonConfig::default().compute.min_parallel_work, 1 << 25);
        assert_eq!(
            DaemonConfig::parse("[compute]\nmin_parallel_work = 0", "f.toml").unwrap().compute.min_parallel_work,
            0
        );
    }
}
