//! Recording, streamed: each recorded episode owns a few fixed blocks of memory, reserved at
//! BEGIN. The check path copies each query into the current block and, when it is full, hands
//! it to the writer thread, which appends it to the episode's files on disk (the
//! `sentinel.episode.v1` arrays, written by [`EpisodeWriter`]) and gives the block back. Memory
//! per episode is therefore bounded and independent of the episode's length. At the end the
//! finisher thread syncs, writes `episode.json` and renames the folder into place (atomically, as
//! [`EpisodeWriter::finish`] does), with the VLM monitor's answers (`vlm.json`) once its last
//! query is in, then applies retention (total size, age; oldest finished recordings first).
//!
//! A failed write (full disk, permissions) or a writer that fell behind by all of an episode's
//! blocks fails that episode's recording: its partial folder is removed, the failure counted in
//! [`RecordingStats`], and its verdicts carry `verdict_flags::RECORDING_FAILED` from then on.

use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, SyncSender, TrySendError, channel, sync_channel};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime};

use sentinel_core::episode::{EpisodeMeta, EpisodeWriter, META_FILE};
use sentinel_vlm::VlmEpisodeMonitor;

use crate::config::RecordingConfig;

/// Blocks each recorded episode owns: one being filled, the others in flight to the disk.
pub const BLOCKS_PER_EPISODE: usize = 4;
/// How often the finisher looks at episodes waiting for a VLM answer.
const VLM_POLL: Duration = Duration::from_millis(50);
/// How often retention by age is applied when nothing else happens.
const AGE_SWEEP: Duration = Duration::from_secs(10);

/// The VLM answers the recorder saves with an episode (`vlm.json`): the monitor's handle, and
/// until when to wait for a query in flight. (Clients read answers as `sentinel_client::VlmAnswers`.)
pub struct RecordedVlmAnswers {
    /// The task.
    pub task: String,
    /// The ended VLM episode.
    pub episode: Arc<VlmEpisodeMonitor>,
    /// Write without the query in flight after this.
    pub wait_until: Instant,
}

/// What the recorder has done since the daemon started, for `sentinel status` (STATUS_DETAIL).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct RecordingStats {
    /// Bytes written to recording files (all episodes, finished or not).
    pub bytes_written: u64,
    /// Episodes completely recorded (renamed into place).
    pub recordings_written: u64,
    /// Episodes whose recording failed (a write, a sync or the rename; also the writer falling behind).
    pub failures: u64,
    /// The last failure, with the path at fault.
    pub last_error: Option<String>,
    /// Finished recordings deleted by retention (`recording.max_total_bytes`, `recording.max_age_s`).
    pub deleted_by_retention: u64,
    /// Bytes those deleted recordings held.
    pub deleted_bytes: u64,
    /// Recordings being written now (open episodes, and finished ones waiting for their VLM answers).
    pub open_recordings: u64,
    /// Bytes the recording folder holds now as far as this daemon knows: the finished
    /// recordings (found at start or written since) and the partial folders it is writing.
    pub disk_bytes: u64,
    /// Retention budget, `recording.max_total_bytes` (0: none).
    pub max_total_bytes: u64,
}

/// The memory a recorded episode reserves: `blocks` blocks of `queries_per_block` queries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecordingLayout {
    /// Queries each block holds (at least 1).
    pub queries_per_block: usize,
    /// Floats per query: `B*h*|A|` sampled, `h*|A|` executed, S scalars.
    pub floats_per_query: usize,
    /// Frame bytes each block holds, reserved at the episode's first frame (0: no frames).
    pub frame_bytes_per_block: usize,
}

impl RecordingLayout {
    /// The layout for `batch` samples of `chunk_len` floats and `scalars` scalars per query
    /// within `buffer_bytes`, with `frames` whether frames are recorded.
    pub fn new(buffer_bytes: usize, batch: usize, chunk_len: usize, scalars: usize, frames: bool) -> Self {
        let floats_per_query = batch.saturating_mul(chunk_len).saturating_add(chunk_len).saturating_add(scalars);
        let per_block = buffer_bytes / BLOCKS_PER_EPISODE / if frames { 2 } else { 1 };
        let queries_per_block = (per_block / floats_per_query.saturating_mul(4).max(1)).max(1);
        Self { queries_per_block, floats_per_query, frame_bytes_per_block: if frames { per_block } else { 0 } }
    }

    /// Bytes reserved at BEGIN plus the frame allowance (a frame larger than the allowance
    /// takes one frame's room per block instead).
    pub fn memory_bytes(&self) -> u64 {
        let per_block = self.queries_per_block as u64 * self.floats_per_query as u64 * 4
            + self.frame_bytes_per_block as u64
            + (self.frame_bytes_per_block / 1024) as u64 * 8;
        per_block * BLOCKS_PER_EPISODE as u64
    }
}

/// A frame's pixels as [`Recording::push_frame`] gets them.
#[derive(Debug)]
pub enum FramePixels<'a> {
    /// Borrowed from the client's shared memory: copied into the recording's block.
    Borrowed(&'a [u8]),
    /// Already copied once into shared ownership (for the VLM monitor's frame window): the
    /// block keeps a reference, and the frame is not copied again.
    Shared(Arc<[u8]>),
}

impl FramePixels<'_> {
    /// Bytes of the frame.
    pub fn len(&self) -> usize {
        match self {
            FramePixels::Borrowed(p) => p.len(),
            FramePixels::Shared(p) => p.len(),
        }
    }

    /// Whether the frame has no bytes.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Queries (and frames) on their way to the disk.
#[derive(Debug, Default)]
struct Block {
    queries: usize,
    actions: Vec<f32>,
    executed: Vec<f32>,
    /// Whether every query of the block carried its executed chunk.
    executed_complete: bool,
    scalars: Vec<f32>,
    frame_height: usize,
    frame_width: usize,
    /// Frames copied into the block, one after the other.
    pixels: Vec<u8>,
    /// Frames shared with the VLM monitor (not copied again), in order; a block holds frames
    /// of one kind only (see [`FramePixels`]).
    shared_pixels: Vec<Arc<[u8]>>,
    /// Bytes of `shared_pixels`.
    shared_bytes: usize,
    frame_steps: Vec<i64>,
}

impl Block {
    fn reserve(layout: &RecordingLayout, batch: usize, chunk_len: usize, scalars: usize) -> Option<Block> {
        let q = layout.queries_per_block;
        let mut block = Block { executed_complete: true, ..Block::default() };
        block.actions.try_reserve_exact(q.checked_mul(batch)?.checked_mul(chunk_len)?).ok()?;
        block.executed.try_reserve_exact(q.checked_mul(chunk_len)?).ok()?;
        block.scalars.try_reserve_exact(q.checked_mul(scalars)?).ok()?;
        Some(block)
    }

    fn clear(&mut self) {
        self.queries = 0;
        self.actions.clear();
        self.executed.clear();
        self.executed_complete = true;
        self.scalars.clear();
        self.pixels.clear();
        self.shared_pixels.clear();
        self.shared_bytes = 0;
        self.frame_steps.clear();
    }

    /// Frame bytes the block holds (copied or shared).
    fn frame_bytes(&self) -> usize {
        self.pixels.len() + self.shared_bytes
    }

    fn is_empty(&self) -> bool {
        self.queries == 0 && self.frame_steps.is_empty()
    }
}

/// Blocks the writer has written, waiting to be filled again.
type Pool = Arc<Mutex<Vec<Block>>>;

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

enum Msg {
    Open { key: u64, dir: PathBuf, meta: Box<EpisodeMeta>, batch: usize, failed: Arc<AtomicBool> },
    Data { key: u64, block: Block, pool: Pool },
    Finish { key: u64, success: Option<bool>, aborted: bool, failure: Option<String>, vlm: Option<RecordedVlmAnswers> },
}

/// State shared by the daemon thread, the writer and the finisher.
struct Shared {
    stats: Mutex<RecordingStats>,
    retention: Mutex<Retention>,
    max_total_bytes: u64,
    max_age: Option<Duration>,
}

impl Shared {
    fn fail(&self, failed: &AtomicBool, error: String) {
        if !failed.swap(true, Ordering::Relaxed) {
            tracing::error!(error, "episode recording failed");
            let mut s = lock(&self.stats);
            s.failures += 1;
            s.last_error = Some(error);
        }
    }

    fn wrote(&self, bytes: u64) {
        lock(&self.stats).bytes_written += bytes;
        let mut r = lock(&self.retention);
        r.open_bytes += bytes;
        if self.max_total_bytes > 0 && r.total() > self.max_total_bytes {
            let deleted = r.enforce(self.max_total_bytes, None);
            drop(r);
            self.deleted(deleted);
        }
    }

    fn deleted(&self, (count, bytes): (u64, u64)) {
        if count > 0 {
            let mut s = lock(&self.stats);
            s.deleted_by_retention += count;
            s.deleted_bytes += bytes;
        }
    }
}

/// The finished recordings retention may delete, oldest first, and the bytes of open ones.
#[derive(Debug, Default)]
struct Retention {
    finished: VecDeque<(SystemTime, PathBuf, u64)>,
    finished_bytes: u64,
    open_bytes: u64,
}

impl Retention {
    fn total(&self) -> u64 {
        self.finished_bytes + self.open_bytes
    }

    /// Deletes the oldest finished recordings while the total is above `max_bytes` (0: no
    /// limit) or they are older than `max_age`. Returns (recordings, bytes) deleted.
    fn enforce(&mut self, max_bytes: u64, max_age: Option<Duration>) -> (u64, u64) {
        let now = SystemTime::now();
        let (mut count, mut bytes) = (0, 0);
        while let Some((time, _, _)) = self.finished.front() {
            let too_big = max_bytes > 0 && self.total() > max_bytes;
            let too_old = max_age.is_some_and(|age| now.duration_since(*time).is_ok_and(|d| d > age));
            if !(too_big || too_old) {
                break;
            }
            let (_, dir, size) = self.finished.pop_front().expect("front exists");
            match std::fs::remove_dir_all(&dir) {
                Ok(()) => {
                    tracing::info!(dir = %dir.display(), bytes = size, too_big, too_old, "recording deleted by retention");
                    count += 1;
                    bytes += size;
                }
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => tracing::warn!(dir = %dir.display(), error = %e, "retention cannot delete a recording"),
            }
            self.finished_bytes -= size;
        }
        (count, bytes)
    }

    fn add(&mut self, dir: PathBuf, bytes: u64) {
        self.finished.push_back((SystemTime::now(), dir, bytes));
        self.finished_bytes += bytes;
    }
}

fn dir_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .map(|entries| entries.flatten().filter_map(|e| e.metadata().ok()).map(|m| m.len()).sum())
        .unwrap_or(0)
}

/// Whether a `.partial-<pid>` folder belongs to a process that no longer runs (Linux: /proc).
fn stale_partial(name: &str) -> bool {
    let Some(pid) = name.rsplit_once(".partial-").and_then(|(_, p)| p.parse::<u32>().ok()) else { return false };
    cfg!(target_os = "linux") && pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists()
}

/// The finished recordings under `root` (`<root>/<task>/<episode>/` with `episode.json`),
/// oldest first; partial folders of dead processes are removed.
fn scan(root: &Path) -> Retention {
    let mut found = Vec::new();
    for task in std::fs::read_dir(root).into_iter().flatten().flatten() {
        if !task.file_type().is_ok_and(|t| t.is_dir()) {
            continue;
        }
        for ep in std::fs::read_dir(task.path()).into_iter().flatten().flatten() {
            let (path, name) = (ep.path(), ep.file_name().to_string_lossy().into_owned());
            if name.contains(".partial-") {
                if stale_partial(&name) {
                    tracing::info!(dir = %path.display(), "removing a partial recording left by a dead process");
                    let _ = std::fs::remove_dir_all(&path);
                }
                continue;
            }
            let Ok(meta) = std::fs::metadata(path.join(META_FILE)) else { continue };
            let time = meta.modified().unwrap_or(SystemTime::UNIX_EPOCH);
            found.push((time, path.clone(), dir_bytes(&path)));
        }
    }
    found.sort();
    let mut r = Retention::default();
    for (time, dir, bytes) in found {
        r.finished_bytes += bytes;
        r.finished.push_back((time, dir, bytes));
    }
    r
}

/// What an open episode records, on the daemon thread: the block being filled and the way
/// to the writer. Dropping it without [`Recording::finish`] records the episode as aborted.
pub struct Recording {
    key: u64,
    batch: usize,
    chunk_len: usize,
    scalars: usize,
    layout: RecordingLayout,
    current: Option<Block>,
    pool: Pool,
    sender: SyncSender<Msg>,
    shared: Arc<Shared>,
    failed: Arc<AtomicBool>,
    /// Why the daemon side stopped recording (writer behind, out of memory).
    failure: Option<String>,
    frame_size: Option<(usize, usize)>,
    finished: bool,
}

impl Recording {
    /// Whether the episode's recording has failed (its verdicts carry `RECORDING_FAILED`).
    pub fn failed(&self) -> bool {
        self.failed.load(Ordering::Relaxed)
    }

    fn stop(&mut self, why: String) {
        if self.failure.is_none() {
            self.shared.fail(&self.failed, why.clone());
            self.failure = Some(why);
        }
        self.current = None;
    }

    /// Hands the current block to the writer and takes an empty one; false when the writer
    /// is behind by every block (the recording then fails).
    fn flush(&mut self) -> bool {
        if self.current.as_ref().is_some_and(|b| b.is_empty()) {
            return true;
        }
        self.hand_over() && self.take_free_block()
    }

    /// Hands the current block (if it holds anything) to the writer; false when the writer's
    /// queue is full or gone (the recording then fails).
    fn hand_over(&mut self) -> bool {
        let Some(block) = self.current.take() else { return false };
        if block.is_empty() {
            self.current = Some(block);
            return true;
        }
        match self.sender.try_send(Msg::Data { key: self.key, block, pool: self.pool.clone() }) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                self.stop("the recording writer's queue is full (disk too slow)".into());
                return false;
            }
            Err(TrySendError::Disconnected(_)) => {
                self.stop("the recording writer thread is gone".into());
                return false;
            }
        }
        true
    }

    /// Takes an empty block for the next queries; false when the writer is behind by every
    /// block (the recording then fails).
    fn take_free_block(&mut self) -> bool {
        let free = lock(&self.pool).pop();
        match free {
            Some(block) => {
                self.current = Some(block);
                true
            }
            None => {
                let n = BLOCKS_PER_EPISODE;
                self.stop(format!("the recording writer is {n} blocks behind (disk too slow): recording stopped"));
                false
            }
        }
    }

    /// Appends one accepted query (no allocation: the block was reserved at BEGIN).
    pub fn push_query(&mut self, batch: &[f32], executed: Option<&[f32]>, scalars: &[f32]) {
        if self.failed() {
            return;
        }
        if self.current.as_ref().is_some_and(|b| b.queries == self.layout.queries_per_block) && !self.flush() {
            return;
        }
        let Some(block) = self.current.as_mut() else { return };
        debug_assert_eq!(batch.len(), self.batch * self.chunk_len);
        block.actions.extend_from_slice(batch);
        match executed {
            Some(e) if block.executed_complete => block.executed.extend_from_slice(e),
            _ => {
                block.executed_complete = false;
                block.executed.clear();
            }
        }
        debug_assert_eq!(scalars.len(), self.scalars);
        block.scalars.extend_from_slice(scalars);
        block.queries += 1;
    }

    /// Appends an RGB frame; frames of another size than the first are skipped (logged).
    /// Borrowed pixels are copied into the block (reserved at the block's first frame); shared
    /// ones are kept by reference, counted against the same frame room.
    pub fn push_frame(&mut self, height: usize, width: usize, channels: usize, step: u64, pixels: FramePixels<'_>) {
        if self.layout.frame_bytes_per_block == 0 || channels != 3 || self.current.is_none() || self.failed() {
            return;
        }
        match self.frame_size {
            None => self.frame_size = Some((height, width)),
            Some(size) if size != (height, width) => {
                tracing::warn!(height, width, "frame of another size than the episode's first: not recorded");
                return;
            }
            Some(_) => {}
        }
        let len = pixels.len();
        let room = self.layout.frame_bytes_per_block.max(len);
        if self.current.as_ref().is_some_and(|b| b.frame_bytes() + len > room) && !self.flush() {
            return;
        }
        let Some(block) = self.current.as_mut() else { return };
        let steps = room / len.max(1) + 1;
        // One kind of frame per block (the daemon sends one kind per episode, shared when the
        // VLM monitor watches it): a frame of the other kind is stored as the block's kind.
        let keep_shared = match &pixels {
            FramePixels::Shared(_) => block.pixels.is_empty(),
            FramePixels::Borrowed(_) => !block.shared_pixels.is_empty(),
        };
        let reserved = if keep_shared {
            block.shared_pixels.capacity() >= steps
                || (block.shared_pixels.try_reserve_exact(steps).is_ok()
                    && block.frame_steps.try_reserve_exact(steps).is_ok())
        } else {
            block.pixels.capacity() >= room
                || (block.pixels.try_reserve_exact(room - block.pixels.len()).is_ok()
                    && block.frame_steps.try_reserve_exact(steps).is_ok())
        };
        if !reserved {
            self.stop(format!("cannot reserve {room} bytes for frames"));
            return;
        }
        block.frame_height = height;
        block.frame_width = width;
        match (pixels, keep_shared) {
            (FramePixels::Shared(p), true) => {
                block.shared_bytes += p.len();
                block.shared_pixels.push(p);
            }
            (FramePixels::Borrowed(p), true) => {
                block.shared_bytes += p.len();
                block.shared_pixels.push(Arc::from(p));
            }
            (FramePixels::Shared(p), false) => block.pixels.extend_from_slice(&p),
            (FramePixels::Borrowed(p), false) => block.pixels.extend_from_slice(p),
        }
        block.frame_steps.push(step as i64);
    }

    /// Ends the recording with its label; the writer completes it (with `vlm` if given).
    pub fn finish(mut self, success: Option<bool>, aborted: bool, vlm: Option<RecordedVlmAnswers>) {
        self.close(success, aborted, vlm);
    }

    fn close(&mut self, success: Option<bool>, aborted: bool, vlm: Option<RecordedVlmAnswers>) {
        if std::mem::replace(&mut self.finished, true) {
            return;
        }
        // The last block needs no empty one after it: a writer still busy with the others
        // (a slow disk) finishes them all before it reads the Finish.
        if self.failure.is_none() {
            self.hand_over();
        }
        let msg = Msg::Finish { key: self.key, success, aborted, failure: self.failure.clone(), vlm };
        // Blocking: the queue only fills when the disk is far behind; an END must not be lost.
        if self.sender.send(msg).is_err() {
            tracing::error!("recording writer thread is gone; episode not saved");
        }
    }
}

impl Drop for Recording {
    fn drop(&mut self) {
        self.close(None, true, None);
    }
}

/// Why a recording could not start.
#[derive(Debug, thiserror::Error)]
pub enum RecordingRefusal {
    /// Its buffers could not be reserved.
    #[error("cannot reserve {bytes} bytes for the recording buffers")]
    OutOfMemory {
        /// What was asked for.
        bytes: u64,
    },
}

/// Reads a recorder's [`RecordingStats`] from any thread (short locks the recorder's threads
/// also take; never the check path's).
#[derive(Clone)]
pub struct StatsReader(Arc<Shared>);

impl std::fmt::Debug for StatsReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StatsReader").finish_non_exhaustive()
    }
}

impl StatsReader {
    /// What the recorder has done so far.
    pub fn read(&self) -> RecordingStats {
        let mut s = lock(&self.0.stats).clone();
        s.disk_bytes = lock(&self.0.retention).total();
        s
    }
}

/// The writer and finisher threads. Dropping it (or [`Recorder::shutdown`]) completes what is
/// queued, then joins.
pub struct Recorder {
    sender: Option<SyncSender<Msg>>,
    writer: Option<JoinHandle<()>>,
    finisher: Option<JoinHandle<usize>>,
    shared: Arc<Shared>,
    config: RecordingConfig,
}

impl Recorder {
    /// Starts the threads for `config.dir`, scanning it for retention (and applying it);
    /// `max_episodes` sizes the writer's queue.
    pub fn start(config: &RecordingConfig, max_episodes: usize) -> std::io::Result<Recorder> {
        let mut retention = scan(&config.dir);
        let max_age = (config.max_age_s > 0.0).then(|| Duration::from_secs_f64(config.max_age_s));
        let deleted = retention.enforce(config.max_total_bytes, max_age);
        let shared = Arc::new(Shared {
            stats: Mutex::new(RecordingStats { max_total_bytes: config.max_total_bytes, ..Default::default() }),
            retention: Mutex::new(retention),
            max_total_bytes: config.max_total_bytes,
            max_age,
        });
        shared.deleted(deleted);
        let capacity = 1024 + max_episodes.saturating_mul(BLOCKS_PER_EPISODE + 2);
        let (sender, receiver) = sync_channel::<Msg>(capacity);
        let (to_finisher, finisher_in) = channel::<Finishing>();
        let s = shared.clone();
        let warn_above = config.queue;
        let finisher = std::thread::Builder::new()
            .name("sentineld-recording-finisher".into())
            .spawn(move || finish_loop(finisher_in, s, warn_above))?;
        let s = shared.clone();
        let writer = std::thread::Builder::new()
            .name("sentineld-recorder".into())
            .spawn(move || write_loop(receiver, to_finisher, s))?;
        Ok(Recorder {
            sender: Some(sender),
            writer: Some(writer),
            finisher: Some(finisher),
            shared,
            config: config.clone(),
        })
    }

    /// The memory an episode of this shape reserves for its recording.
    pub fn layout(&self, batch: usize, chunk_len: usize, scalars: usize) -> RecordingLayout {
        RecordingLayout::new(self.config.buffer_bytes, batch, chunk_len, scalars, self.config.frames)
    }

    /// Starts recording episode `key` of `meta`'s shape (`batch` samples per query) into
    /// `dir`: reserves its blocks (fallibly) and tells the writer to create its files.
    pub fn open(&self, key: u64, dir: PathBuf, meta: EpisodeMeta, batch: usize) -> Result<Recording, RecordingRefusal> {
        let chunk_len = meta.h * meta.action_dim;
        let scalars = meta.scalars.len();
        let layout = self.layout(batch, chunk_len, scalars);
        let oom = || RecordingRefusal::OutOfMemory { bytes: layout.memory_bytes() };
        let mut blocks = Vec::new();
        blocks.try_reserve_exact(BLOCKS_PER_EPISODE).map_err(|_| oom())?;
        for _ in 0..BLOCKS_PER_EPISODE {
            blocks.push(Block::reserve(&layout, batch, chunk_len, scalars).ok_or_else(oom)?);
        }
        let current = blocks.pop();
        let sender = self.sender.clone().expect("recorder running");
        let failed = Arc::new(AtomicBool::new(false));
        let mut recording = Recording {
            key,
            batch,
            chunk_len,
            scalars,
            layout,
            current,
            pool: Arc::new(Mutex::new(blocks)),
            sender,
            shared: self.shared.clone(),
            failed: failed.clone(),
            failure: None,
            frame_size: None,
            finished: false,
        };
        lock(&self.shared.stats).open_recordings += 1;
        let msg = Msg::Open { key, dir, meta: Box::new(meta), batch, failed };
        if let Err(e) = recording.sender.try_send(msg) {
            let why = match e {
                TrySendError::Full(_) => "the recording writer's queue is full (disk too slow)",
                TrySendError::Disconnected(_) => "the recording writer thread is gone",
            };
            recording.stop(why.into());
            recording.finished = true; // the writer never heard of it
            lock(&self.shared.stats).open_recordings -= 1;
        }
        Ok(recording)
    }

    /// What the recorder has done so far.
    pub fn stats(&self) -> RecordingStats {
        StatsReader(self.shared.clone()).read()
    }

    /// A handle that reads [`Recorder::stats`] from another thread (the metrics endpoint).
    pub fn stats_reader(&self) -> StatsReader {
        StatsReader(self.shared.clone())
    }

    /// Completes everything queued and stops the threads; returns the number of episodes saved.
    pub fn shutdown(&mut self) -> usize {
        self.sender.take();
        if let Some(w) = self.writer.take() {
            let _ = w.join();
        }
        self.finisher.take().map(|t| t.join().unwrap_or(0)).unwrap_or(0)
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// An episode the writer is appending to.
struct Open {
    writer: Option<EpisodeWriter>,
    failed: Arc<AtomicBool>,
}

/// An ended episode on its way into place.
struct Finishing {
    writer: EpisodeWriter,
    vlm: Option<RecordedVlmAnswers>,
}

impl Finishing {
    fn ready(&self, now: Instant) -> bool {
        self.vlm.as_ref().is_none_or(|v| !v.episode.status().in_flight || now >= v.wait_until)
    }
}

fn write_loop(receiver: Receiver<Msg>, finisher: Sender<Finishing>, shared: Arc<Shared>) {
    let mut open: HashMap<u64, Open> = HashMap::new();
    let closed = |shared: &Shared| lock(&shared.stats).open_recordings -= 1;
    while let Ok(msg) = receiver.recv() {
        match msg {
            Msg::Open { key, dir, meta, batch, failed } => {
                let writer = match EpisodeWriter::create(&dir, *meta, batch) {
                    Ok(w) => {
                        shared.wrote(w.bytes_written());
                        Some(w)
                    }
                    Err(e) => {
                        shared.fail(&failed, e.to_string());
                        None
                    }
                };
                open.insert(key, Open { writer, failed });
            }
            Msg::Data { key, mut block, pool } => {
                if let Some(ep) = open.get_mut(&key)
                    && let Some(w) = ep.writer.as_mut()
                {
                    let before = w.bytes_written();
                    let executed = block.executed_complete.then_some(&block.executed[..]);
                    let result =
                        w.append_queries(block.queries, &block.actions, executed, &block.scalars).and_then(|()| {
                            let (h, wd) = (block.frame_height, block.frame_width);
                            if block.shared_pixels.is_empty() {
                                w.append_frames(h, wd, &block.pixels, &block.frame_steps)
                            } else {
                                block.shared_pixels.iter().zip(&block.frame_steps).try_for_each(|(pixels, step)| {
                                    w.append_frames(h, wd, pixels, std::slice::from_ref(step))
                                })
                            }
                        });
                    shared.wrote(w.bytes_written() - before);
                    if let Err(e) = result {
                        let w = ep.writer.take().expect("writing");
                        lock(&shared.retention).open_bytes -= w.bytes_written();
                        w.abandon();
                        shared.fail(&ep.failed, e.to_string());
                    }
                }
                block.clear();
                lock(&pool).push(block);
            }
            Msg::Finish { key, success, aborted, failure, vlm } => {
                let Some(ep) = open.remove(&key) else { continue };
                let Some(mut writer) = ep.writer else {
                    closed(&shared);
                    continue;
                };
                if failure.is_some() {
                    lock(&shared.retention).open_bytes -= writer.bytes_written();
                    writer.abandon();
                    closed(&shared);
                    continue;
                }
                let meta = writer.meta_mut();
                meta.success = success;
                meta.aborted = aborted;
                if finisher.send(Finishing { writer, vlm }).is_err() {
                    tracing::error!("recording finisher thread is gone; episode not saved");
                }
            }
        }
    }
    // Shutting down: episodes never finished (a Recording leaked) are removed.
    for (_, ep) in open {
        if let Some(w) = ep.writer {
            lock(&shared.retention).open_bytes -= w.bytes_written();
            w.abandon();
        }
    }
}

fn finish_loop(receiver: Receiver<Finishing>, shared: Arc<Shared>, warn_above: usize) -> usize {
    let mut saved = 0;
    let mut waiting: Vec<Finishing> = Vec::new();
    let mut open = true;
    let mut last_sweep = Instant::now();
    while open || !waiting.is_empty() {
        if open {
            let received = if waiting.is_empty() && shared.max_age.is_none() {
                receiver.recv().map_err(|_| RecvTimeoutError::Disconnected)
            } else if waiting.is_empty() {
                receiver.recv_timeout(AGE_SWEEP)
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
            if waiting.len() > warn_above {
                tracing::warn!(waiting = waiting.len(), "recording finisher is behind");
            }
        }
        // Shutting down (the channel closed): the monitor stops with the daemon, so waiting is pointless.
        let now = Instant::now();
        let (ready, still): (Vec<Finishing>, Vec<Finishing>) = waiting.drain(..).partition(|j| !open || j.ready(now));
        waiting = still;
        let finished = !ready.is_empty();
        for job in ready {
            saved += save(job, &shared) as usize;
            lock(&shared.stats).open_recordings -= 1;
        }
        // A burst of episodes saved, none waiting: their buffers are free, give them back.
        if finished && waiting.is_empty() {
            crate::heap::give_memory_back();
        }
        if shared.max_age.is_some() && last_sweep.elapsed() >= AGE_SWEEP {
            last_sweep = Instant::now();
            let deleted = lock(&shared.retention).enforce(shared.max_total_bytes, shared.max_age);
            shared.deleted(deleted);
        }
    }
    saved
}

fn save(job: Finishing, shared: &Shared) -> bool {
    let Finishing { writer, vlm } = job;
    let dir = writer.dir().to_path_buf();
    let (queries, aborted, streamed) = (writer.queries(), writer.meta().aborted, writer.bytes_written());
    let result = writer.finish();
    lock(&shared.retention).open_bytes -= streamed;
    let bytes = match result {
        Ok(bytes) => bytes,
        Err(e) => {
            shared.fail(&AtomicBool::new(false), e.to_string());
            return false;
        }
    };
    tracing::info!(dir = %dir.display(), queries, aborted, bytes, "episode recorded");
    let mut vlm_bytes = 0;
    if let Some(v) = vlm {
        let record = crate::vlm_link::record_of(&v.task, &v.episode);
        if record.status.in_flight {
            tracing::warn!(dir = %dir.display(), "VLM query still in flight: vlm.json written without it");
        }
        match record.save(&dir) {
            Ok(()) => {
                vlm_bytes = std::fs::metadata(dir.join(sentinel_core::vlm::VLM_FILE)).map_or(0, |m| m.len());
                tracing::debug!(dir = %dir.display(), queries = record.queries.len(), "VLM answers recorded");
            }
            Err(e) => tracing::error!(error = %e, "VLM answers not recorded"),
        }
    }
    {
        let mut s = lock(&shared.stats);
        s.recordings_written += 1;
        s.bytes_written += bytes.saturating_sub(streamed) + vlm_bytes;
    }
    let deleted = {
        let mut r = lock(&shared.retention);
        r.add(dir, bytes + vlm_bytes);
        r.enforce(shared.max_total_bytes, shared.max_age)
    };
    shared.deleted(deleted);
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_keeps_at_least_one_query_per_block() {
        // pusht with frames: 8 MiB over 4 blocks, half for frames: 1 MiB of queries per block.
        let l = RecordingLayout::new(8 << 20, 256, 32, 1, true);
        assert_eq!(l.floats_per_query, 256 * 32 + 32 + 1);
        assert_eq!(l.queries_per_block, (1 << 20) / (4 * l.floats_per_query));
        // A query larger than a block still fits one per block.
        let big = RecordingLayout::new(1 << 20, 1024, 16384, 0, false);
        assert_eq!(big.queries_per_block, 1);
        assert_eq!(big.memory_bytes(), 4 * (1024 * 16384 + 16384) as u64 * 4);
    }

    #[test]
    fn retention_deletes_the_oldest_finished_first_and_counts_the_open_bytes() {
        let tmp = tempfile::tempdir().unwrap();
        let mut r = Retention::default();
        for i in 0..4 {
            let dir = tmp.path().join(format!("ep{i}"));
            std::fs::create_dir(&dir).unwrap();
            r.add(dir, 100);
        }
        r.open_bytes = 150;
        // 400 finished + 150 open over a 449 budget: the two oldest go.
        assert_eq!(r.enforce(449, None), (2, 200));
        assert!(!tmp.path().join("ep0").exists() && !tmp.path().join("ep1").exists());
        assert!(tmp.path().join("ep2").exists() && tmp.path().join("ep3").exists());
        assert_eq!(r.total(), 350);
        // An open episode over the budget on its own: every finished one goes, it stays.
        r.open_bytes = 1000;
        assert_eq!(r.enforce(449, None), (2, 200));
        assert_eq!((r.finished.len(), r.total()), (0, 1000));
        // By age.
        let dir = tmp.path().join("old");
        std::fs::create_dir(&dir).unwrap();
        r.finished.push_back((SystemTime::now() - Duration::from_secs(100), dir.clone(), 10));
        r.finished_bytes += 10;
        assert_eq!(r.enforce(0, Some(Duration::from_secs(50))), (1, 10));
        assert!(!dir.exists());
    }

    /// Every task recorded with frames, `buffer_bytes` of blocks, no retention limits.
    fn streaming_config(dir: &Path, buffer_bytes: usize) -> RecordingConfig {
        RecordingConfig {
            dir: dir.to_path_buf(),
            tasks: vec!["*".into()],
            frames: true,
            queue: 64,
            buffer_bytes,
            max_total_bytes: 0,
            max_age_s: 0.0,
        }
    }

    #[test]
    fn a_recording_streams_through_its_blocks_and_reads_back() {
        let tmp = tempfile::tempdir().unwrap();
        let config = streaming_config(tmp.path(), 64 * 1024);
        let mut recorder = Recorder::start(&config, 4).unwrap();
        let meta = EpisodeMeta::new("t", 4, 2, 3, 10.0);
        let dir = tmp.path().join("t").join("ep");
        let mut rec = recorder.open(1, dir.clone(), meta, 8).unwrap();
        // 8 KiB of queries per block: 20 queries of 8 x 12 + 12 floats (432 bytes) per block.
        let per_block = rec.layout.queries_per_block;
        assert!(per_block > 1 && per_block < 100);
        for q in 0..100 {
            // Paced like a policy: the writer has handed a block back before the next is due.
            // Waited for before every query, not only at query-block boundaries: the frames
            // fill their part of a block at their own pace, and a full one flushes it too.
            let handed_back = |rec: &Recording| {
                while lock(&rec.pool).is_empty() {
                    std::thread::sleep(Duration::from_millis(1));
                }
            };
            handed_back(&rec);
            let batch = vec![q as f32; 96];
            rec.push_query(&batch, Some(&batch[..12]), &[]);
            handed_back(&rec);
            rec.push_frame(2, 2, 3, q, FramePixels::Borrowed(&[q as u8; 12]));
        }
        assert!(!rec.failed());
        rec.finish(Some(true), false, None);
        // A writer behind by every block: that recording fails, nothing of it is left.
        let lost = tmp.path().join("t").join("lost");
        let mut behind = recorder.open(2, lost.clone(), EpisodeMeta::new("t", 4, 2, 3, 10.0), 8).unwrap();
        let taken: Vec<Block> = lock(&behind.pool).drain(..).collect();
        for q in 0..=per_block {
            behind.push_query(&[0.5; 96], None, &[]);
            assert_eq!(behind.failed(), q == per_block, "query {q}");
        }
        behind.finish(None, false, None);
        // A writer behind by every block when the last one is handed over: that last block
        // needs no empty one after it, so the recording is saved.
        let last = tmp.path().join("t").join("last");
        let mut closing = recorder.open(3, last.clone(), EpisodeMeta::new("t", 4, 2, 3, 10.0), 8).unwrap();
        let taken_too: Vec<Block> = lock(&closing.pool).drain(..).collect();
        for _ in 0..per_block {
            closing.push_query(&[0.25; 96], None, &[]);
        }
        assert!(!closing.failed());
        closing.finish(Some(false), false, None);
        drop((taken, taken_too));
        assert_eq!(recorder.shutdown(), 2);
        assert_eq!(sentinel_core::episode::Episode::load(&last).unwrap().queries, per_block);
        assert!(!lost.exists());
        assert_eq!(std::fs::read_dir(tmp.path().join("t")).unwrap().count(), 2, "no partial folder left");
        let ep = sentinel_core::episode::Episode::load(&dir).unwrap();
        assert_eq!((ep.queries, ep.meta.success, ep.frames.as_ref().unwrap().len()), (100, Some(true), 100));
        assert_eq!(ep.query_batch(99)[0], 99.0);
        assert_eq!(ep.executed_chunk(57).unwrap()[0], 57.0);
        let stats = recorder.stats();
        assert_eq!((stats.recordings_written, stats.failures, stats.open_recordings), (2, 1, 0));
        assert!(stats.last_error.as_deref().is_some_and(|e| e.contains("behind")), "{stats:?}");
        assert_eq!(stats.disk_bytes, dir_bytes(&dir) + dir_bytes(&last), "{stats:?}");
        assert!(stats.bytes_written >= 100 * 4 * (96 + 12), "{stats:?}");
    }

    #[test]
    fn shared_frames_are_kept_by_reference_and_recorded_in_order() {
        let tmp = tempfile::tempdir().unwrap();
        let config = streaming_config(tmp.path(), 16 * 1024);
        let mut recorder = Recorder::start(&config, 4).unwrap();
        let dir = tmp.path().join("t").join("shared");
        let mut rec = recorder.open(1, dir.clone(), EpisodeMeta::new("t", 4, 2, 3, 10.0), 8).unwrap();
        // 2 KiB of frames per block (21 frames of 4 x 8 x 3 bytes): 60 frames span several blocks.
        let frames: Vec<Arc<[u8]>> = (0..60u8).map(|q| Arc::from(vec![q; 96])).collect();
        for q in 0..30usize {
            // Paced like a policy: a free block is there whenever the current one is full.
            while lock(&rec.pool).is_empty() {
                std::thread::sleep(Duration::from_millis(1));
            }
            rec.push_query(&[q as f32; 96], None, &[]);
            for i in [2 * q, 2 * q + 1] {
                if i == 7 {
                    // A borrowed frame in an episode of shared ones is kept as shared too.
                    rec.push_frame(4, 8, 3, i as u64, FramePixels::Borrowed(&frames[i][..]));
                    continue;
                }
                rec.push_frame(4, 8, 3, i as u64, FramePixels::Shared(frames[i].clone()));
                let kept = rec.current.as_ref().and_then(|b| b.shared_pixels.last()).unwrap();
                assert!(Arc::ptr_eq(kept, &frames[i]), "frame {i} is kept by reference, not copied");
            }
        }
        assert!(!rec.failed());
        rec.finish(Some(true), false, None);
        assert_eq!(recorder.shutdown(), 1);
        let ep = sentinel_core::episode::Episode::load(&dir).unwrap();
        let f = ep.frames.as_ref().unwrap();
        assert_eq!((f.height, f.width, f.steps.len()), (4, 8, 60));
        assert_eq!(f.steps, (0..60).collect::<Vec<i64>>());
        let want: Vec<u8> = (0..60u8).flat_map(|q| [q; 96]).collect();
        assert_eq!(f.pixels, want);
    }
}
