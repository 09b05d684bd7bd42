//! The monitor the daemon embeds: its own tokio runtime threads, and per episode a handle whose
//! methods return at once (short uncontended locks, no I/O, no encoding, no waiting).

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

use crate::config::{TaskVlmConfig, VlmConfig};
use crate::error::{FrameError, VlmError};
use crate::frames::{Frame, FrameStore};
use crate::query::{self, EncodeCache, EpisodeInfo, QueryInput};
use crate::schedule::ScheduleState;
use crate::secret::ApiKey;
use crate::status::{VlmQueryRecord, VlmState, VlmStatus};
use crate::transport::{GlobalLimits, Transport};

/// The VLM monitor: one per daemon. Dropping it stops its threads (queries in flight are abandoned).
pub struct VlmMonitor {
    runtime: Option<tokio::runtime::Runtime>,
    shared: Arc<MonitorShared>,
}

struct MonitorShared {
    config: VlmConfig,
    transport: Transport,
}

impl std::fmt::Debug for VlmMonitor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VlmMonitor").field("provider", &self.shared.config.provider).finish_non_exhaustive()
    }
}

impl VlmMonitor {
    /// Validates `config`, reads the key from the variable it names, and starts the runtime threads.
    pub fn start(config: VlmConfig) -> Result<VlmMonitor, VlmError> {
        config.validate()?;
        let key = config.provider.api_key()?;
        VlmMonitor::start_with_key(config, key)
    }

    /// As [`VlmMonitor::start`], with the key given rather than read from the environment.
    pub fn start_with_key(config: VlmConfig, key: Option<ApiKey>) -> Result<VlmMonitor, VlmError> {
        config.validate()?;
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(config.limits.worker_threads)
            .thread_name("sentinel-vlm")
            .enable_all()
            .build()
            .map_err(VlmError::Runtime)?;
        let limits = Arc::new(GlobalLimits::new(&config.limits));
        let transport = {
            // reqwest's client needs no runtime to be built, but entering one keeps that true across versions.
            let _guard = runtime.enter();
            Transport::new(config.provider.clone(), config.retry.clone(), key, limits)?
        };
        Ok(VlmMonitor { runtime: Some(runtime), shared: Arc::new(MonitorShared { config, transport }) })
    }

    /// The configuration in force.
    pub fn config(&self) -> &VlmConfig {
        &self.shared.config
    }

    /// Starts monitoring an episode. Fails when the episode lacks what the task's prompts need.
    pub fn begin(&self, info: EpisodeInfo) -> Result<VlmEpisodeMonitor, VlmError> {
        let task = self.shared.config.task_for(&info.task);
        info.validate(&task)?;
        let stride = info.stride(&task);
        let episode = EpisodeShared {
            frames: Mutex::new(FrameStore::new(stride)),
            schedule: Mutex::new(ScheduleState::new(task.schedule.clone(), info.time_limit_s)),
            in_flight: AtomicBool::new(false),
            ended: AtomicBool::new(false),
            calls: AtomicU32::new(0),
            queries_started: AtomicU32::new(0),
            status: Mutex::new(VlmStatus::default()),
            records: Mutex::new(Vec::new()),
            cache: Mutex::new(HashMap::new()),
            task,
            info,
        };
        let runtime = self.runtime.as_ref().expect("runtime lives as long as the monitor").handle().clone();
        Ok(VlmEpisodeMonitor { episode: Arc::new(episode), monitor: self.shared.clone(), runtime })
    }
}

impl Drop for VlmMonitor {
    fn drop(&mut self) {
        // Never blocks (safe inside another runtime, e.g. the daemon's or a test's).
        if let Some(runtime) = self.runtime.take() {
            runtime.shutdown_background();
        }
    }
}

struct EpisodeShared {
    info: EpisodeInfo,
    task: TaskVlmConfig,
    frames: Mutex<FrameStore>,
    schedule: Mutex<ScheduleState>,
    in_flight: AtomicBool,
    ended: AtomicBool,
    calls: AtomicU32,
    queries_started: AtomicU32,
    status: Mutex<VlmStatus>,
    records: Mutex<Vec<VlmQueryRecord>>,
    cache: EncodeCache,
}

/// The monitor's side of one episode (the daemon links it to its episode state through
/// `sentineld::vlm_link::VlmLinkEpisode`). All methods return at once; queries run on the
/// monitor's threads.
pub struct VlmEpisodeMonitor {
    episode: Arc<EpisodeShared>,
    monitor: Arc<MonitorShared>,
    runtime: tokio::runtime::Handle,
}

impl std::fmt::Debug for VlmEpisodeMonitor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VlmEpisodeMonitor")
            .field("task", &self.episode.info.task)
            .field("status", &self.status())
            .finish()
    }
}

/// Locks, recovering from a poisoned lock (a panicking query must not take the daemon down).
fn lock<T>(mutex: &Mutex<T>) -> MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

impl VlmEpisodeMonitor {
    /// Hands over the camera frame of environment step `step` (steps must increase). The pixels are
    /// shared, not copied; only frames a video can use are kept (one per nu * k steps and the newest).
    pub fn frame(&self, step: i64, frame: Frame) -> Result<(), FrameError> {
        if self.episode.ended.load(Ordering::Acquire) {
            return Ok(());
        }
        lock(&self.episode.frames).push(step, frame)
    }

    /// Lets the schedule fire at environment step `step` (call it at every policy query). Starts a
    /// query when one is due, none of this episode is in flight, the budget allows it and there is
    /// a frame; returns whether it did. A due query that cannot start stays due for later ticks.
    pub fn tick(&self, step: i64) -> bool {
        let ep = &*self.episode;
        if ep.ended.load(Ordering::Acquire) || ep.in_flight.load(Ordering::Acquire) {
            return false;
        }
        let now_s = step as f64 / ep.info.rate_hz;
        let mut schedule = lock(&ep.schedule);
        if !schedule.due(now_s) {
            return false;
        }
        let cost = ep.task.variants.len() as u32;
        let calls = ep.calls.load(Ordering::Acquire);
        if calls + cost > ep.task.calls_per_episode {
            return false;
        }
        // The video: frames up to now (frames of later steps cannot be there yet in a live episode).
        let video: Vec<_> = {
            let frames = lock(&ep.frames);
            if frames.newest_step().is_none() {
                return false;
            }
            frames.video(ep.task.max_frames).into_iter().filter(|f| f.step <= step).collect()
        };
        if video.is_empty() {
            return false;
        }
        schedule.fired(now_s);
        drop(schedule);
        ep.in_flight.store(true, Ordering::Release);
        ep.calls.store(calls + cost, Ordering::Release);
        let index = ep.queries_started.fetch_add(1, Ordering::AcqRel);
        {
            let mut status = lock(&ep.status);
            status.in_flight = true;
            status.calls = calls + cost;
            if status.state == VlmState::None {
                status.state = VlmState::Pending;
            }
        }
        let episode = self.episode.clone();
        let monitor = self.monitor.clone();
        self.runtime.spawn(async move {
            let input = QueryInput { index, step, time_s: now_s, video };
            let record =
                query::run_query(&monitor.transport, &episode.task, &episode.info, &episode.cache, input).await;
            episode.finish(record);
        });
        true
    }

    /// The episode's VLM status (a copy, under a very short lock).
    pub fn status(&self) -> VlmStatus {
        *lock(&self.episode.status)
    }

    /// Every finished query with its full answers (the chain of thought), for the recording.
    pub fn answers(&self) -> Vec<VlmQueryRecord> {
        lock(&self.episode.records).clone()
    }

    /// Ends the episode: no more queries start and the frames are dropped. A query in flight still
    /// finishes and lands in [`VlmEpisodeMonitor::answers`] (watch `status().in_flight`).
    pub fn end(&self) {
        self.episode.ended.store(true, Ordering::Release);
        lock(&self.episode.frames).clear();
        lock(&self.episode.cache).clear();
    }
}

impl EpisodeShared {
    fn finish(&self, record: VlmQueryRecord) {
        // Record first: whoever sees the status change finds the answers already there.
        let (state, time_s, counts_as_failure) = (record.state, record.time_s, record.counts_as_failure);
        let unparsable = record.answers.iter().filter(|a| a.text.is_some() && a.assessment.is_none()).count() as u32;
        lock(&self.records).push(record);
        {
            let mut status = lock(&self.status);
            status.state = state;
            status.answered_at_s = Some(time_s);
            status.queries += 1;
            status.unparsable_answers += unparsable;
            status.answered_unix_ns = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos() as u64)
                .max(1);
            if counts_as_failure && !status.alarm {
                status.alarm = true;
                status.alarm_at_s = Some(time_s);
            }
            status.in_flight = false;
        }
        self.in_flight.store(false, Ordering::Release);
    }
}

// The daemon moves episodes between threads and shares the monitor.
const _: () = {
    const fn send_sync<T: Send + Sync>() {}
    send_sync::<VlmMonitor>();
    send_sync::<VlmEpisodeMonitor>();
};
