//! Recording: per-episode buffers filled on the check path (one copy per query, into memory
//! reserved at begin) and a writer thread that saves finished episodes atomically, with the VLM
//! monitor's answers (`vlm.json`) once its last query is in.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use sentinel_core::episode::{Episode, EpisodeMeta, Frames};
use sentinel_vlm::VlmEpisode;

/// The VLM answers to save with an episode: its handle, and until when to wait for a query in flight.
pub struct VlmAnswers {
    /// The task.
    pub task: String,
    /// The ended VLM episode.
    pub episode: Arc<VlmEpisode>,
    /// Write without the query in flight after this.
    pub wait_until: Instant,
}

struct Job {
    dir: PathBuf,
    episode: Episode,
    vlm: Option<VlmAnswers>,
}

impl Job {
    fn ready(&self, now: Instant) -> bool {
        self.vlm.as_ref().is_none_or(|v| !v.episode.status().in_flight || now >= v.wait_until)
    }
}

/// How often the writer looks at episodes waiting for a VLM answer.
const VLM_POLL: Duration = Duration::from_millis(50);

/// What an open episode has recorded so far.
#[derive(Debug)]
pub struct Recording {
    meta: EpisodeMeta,
    batch: usize,
    chunk_len: usize,
    queries: usize,
    actions: Vec<f32>,
    executed: Vec<f32>,
    executed_complete: bool,
    scalars: Vec<f32>,
    frames: Option<FrameTrack>,
    dir: PathBuf,
}

#[derive(Debug)]
struct FrameTrack {
    height: usize,
    width: usize,
    pixels: Vec<u8>,
    steps: Vec<i64>,
}

impl Recording {
    /// A recording for an episode of `meta`'s shape with `batch` samples per query, reserving
    /// room for `expected_queries`, saved to `dir`; `frames` whether frames are kept.
    pub fn new(meta: EpisodeMeta, batch: usize, expected_queries: usize, dir: PathBuf, frames: bool) -> Self {
        let chunk_len = meta.h * meta.action_dim;
        let scalars = meta.scalars.len();
        Self {
            batch,
            chunk_len,
            queries: 0,
            actions: Vec::with_capacity(expected_queries * batch * chunk_len),
            executed: Vec::with_capacity(expected_queries * chunk_len),
            executed_complete: true,
            scalars: Vec::with_capacity(expected_queries * scalars),
            frames: frames.then(|| FrameTrack { height: 0, width: 0, pixels: Vec::new(), steps: Vec::new() }),
            meta,
            dir,
        }
    }

    /// Appends one accepted query.
    pub fn push_query(&mut self, batch: &[f32], executed: Option<&[f32]>, scalars: &[f32]) {
        debug_assert_eq!(batch.len(), self.batch * self.chunk_len);
        self.actions.extend_from_slice(batch);
        match executed {
            Some(e) if self.executed_complete => self.executed.extend_from_slice(e),
            _ => self.executed_complete = false,
        }
        self.scalars.extend_from_slice(scalars);
        self.queries += 1;
    }

    /// Appends an RGB frame; frames of another size than the first are skipped (logged once).
    pub fn push_frame(&mut self, height: usize, width: usize, channels: usize, step: u64, pixels: &[u8]) {
        let Some(track) = self.frames.as_mut() else { return };
        if channels != 3 {
            return;
        }
        if track.steps.is_empty() {
            track.height = height;
            track.width = width;
        } else if (track.height, track.width) != (height, width) {
            tracing::warn!(height, width, "frame of another size than the episode's first: not recorded");
            return;
        }
        track.pixels.extend_from_slice(pixels);
        track.steps.push(step as i64);
    }

    /// The finished episode, labelled, ready for the writer.
    pub fn finish(mut self, success: Option<bool>, aborted: bool) -> (PathBuf, Episode) {
        self.meta.success = success;
        self.meta.aborted = aborted;
        let frames = self.frames.filter(|f| !f.steps.is_empty()).map(|f| Frames {
            height: f.height,
            width: f.width,
            pixels: f.pixels,
            steps: f.steps,
        });
        let has_executed = self.executed_complete && self.queries > 0;
        let has_scalars = !self.meta.scalars.is_empty();
        let episode = Episode {
            meta: self.meta,
            batch: self.batch,
            queries: self.queries,
            actions: self.actions,
            executed: has_executed.then_some(self.executed),
            scalars: has_scalars.then_some(self.scalars),
            frames,
        };
        (self.dir, episode)
    }
}

/// The writer thread. Dropping it (or [`Recorder::shutdown`]) writes what is queued, then joins.
pub struct Recorder {
    sender: Option<Sender<Job>>,
    thread: Option<JoinHandle<usize>>,
    warn_above: usize,
    queued: std::sync::Arc<std::sync::atomic::AtomicUsize>,
}

impl Recorder {
    /// Starts the writer; a warning is logged while more than `warn_above` episodes wait.
    pub fn start(warn_above: usize) -> std::io::Result<Recorder> {
        let (sender, receiver) = channel::<Job>();
        let queued = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let q = queued.clone();
        let thread =
            std::thread::Builder::new().name("sentineld-recorder".into()).spawn(move || write_loop(receiver, q))?;
        Ok(Recorder { sender: Some(sender), thread: Some(thread), warn_above, queued })
    }

    /// Queues a finished episode (never blocks, never drops: the queue is unbounded), with its
    /// VLM answers if the monitor watched it.
    pub fn submit(&self, dir: PathBuf, episode: Episode, vlm: Option<VlmAnswers>) {
        let waiting = self.queued.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
        if waiting > self.warn_above {
            tracing::warn!(waiting, "recording writer is behind");
        }
        if let Some(s) = &self.sender
            && s.send(Job { dir, episode, vlm }).is_err()
        {
            tracing::error!("recording writer thread is gone; episode not saved");
        }
    }

    /// Writes everything queued and stops the thread; returns the number of episodes saved.
    pub fn shutdown(&mut self) -> usize {
        self.sender.take();
        self.thread.take().map(|t| t.join().unwrap_or(0)).unwrap_or(0)
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        self.shutdown();
    }
}

fn write_loop(receiver: Receiver<Job>, queued: std::sync::Arc<std::sync::atomic::AtomicUsize>) -> usize {
    let mut saved = 0;
    let mut waiting: Vec<Job> = Vec::new();
    let mut open = true;
    while open || !waiting.is_empty() {
        if open {
            let received = if waiting.is_empty() {
                receiver.recv().map_err(|_| RecvTimeoutError::Disconnected)
            } else {
                receiver.recv_timeout(VLM_POLL)
            };
            match received {
                Ok(job) => waiting.push(job),
                Err(RecvTimeoutError::Disconnected) => open = false,
                Err(RecvTimeoutError::Timeout) => {}
            }
            while let Ok(job) = receiver.try_recv() {
                waiting.push(job);
            }
        }
        // Shutting down (the channel closed): the monitor stops with the daemon, so waiting is pointless.
        let now = Instant::now();
        let (ready, still): (Vec<Job>, Vec<Job>) = waiting.drain(..).partition(|j| !open || j.ready(now));
        waiting = still;
        for job in ready {
            saved += save(job) as usize;
            queued.fetch_sub(1, std::sync::atomic::Ordering::Relaxed);
        }
    }
    saved
}

fn save(job: Job) -> bool {
    let Job { dir, episode, vlm } = job;
    if let Some(parent) = dir.parent()
        && let Err(e) = std::fs::create_dir_all(parent)
    {
        tracing::error!(dir = %parent.display(), error = %e, "cannot create the recording folder");
    }
    match episode.save_atomic(&dir) {
        Ok(()) => {
            tracing::info!(dir = %dir.display(), queries = episode.queries, aborted = episode.meta.aborted, "episode recorded");
        }
        Err(e) => {
            tracing::error!(dir = %dir.display(), error = %e, "episode not recorded");
            return false;
        }
    }
    if let Some(v) = vlm {
        let record = crate::vlm_link::record_of(&v.task, &v.episode);
        if record.status.in_flight {
            tracing::warn!(dir = %dir.display(), "VLM query still in flight: vlm.json written without it");
        }
        match record.save(&dir) {
            Ok(()) => tracing::debug!(dir = %dir.display(), queries = record.queries.len(), "VLM answers recorded"),
            Err(e) => tracing::error!(error = %e, "VLM answers not recorded"),
        }
    }
    true
}
