//! One open episode: its geometry and STAC workspace (allocated at begin, so a check
//! allocates nothing), its cumulative scores, and the previous query's batch.

use std::sync::Arc;
use std::time::Instant;

use iceoryx2::active_request::ActiveRequest;
use iceoryx2::identifiers::UniqueClientId;
use iceoryx2::prelude::ipc;
use sentinel_core::calibration::{QuantileRule, ThresholdBand};
use sentinel_core::score::{CumulativeScores, PreviousExecuted, QueryValues};
use sentinel_core::stac::{ChunkBatch, OverlapGeometry, StacError, StacSettings, StacWorkspace};
use sentinel_core::wire::{CheckHeader, CheckLayout, ErrorCode, FrameHeader, MAX_DETECTORS, Verdict, verdict_flags};

use crate::compute::ComputePool;
use crate::episode_record::EpisodeRecord;
use crate::recorder::{FramePixels, Recording};
use crate::refusal::Refusal;

/// A check request as the daemon receives it: header and payload in the client's shared memory.
pub type CheckRequest = ActiveRequest<ipc::Service, [f32], CheckHeader, Verdict, ()>;

/// The previous query's batch, needed by the next check's distances.
pub enum PrevBatch {
    /// Query 0 comes next.
    None,
    /// The previous request itself, still borrowed from the client's shared memory (no copy).
    Held(CheckRequest),
    /// A copy (batch, then executed chunk if any), when the client holds too many episodes
    /// for its share of borrowed requests.
    Copied {
        /// `B*h*|A|` floats, then `h*|A|` if `executed`.
        data: Vec<f32>,
        /// Whether the executed chunk follows the batch.
        executed: bool,
    },
}

/// What [`EpisodeState::accept`] made of a check that fits the episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Accepted {
    /// The next query: score it with this layout.
    Fresh(CheckLayout),
    /// A resend of the last scored query (its client missed the answer, e.g. after a timeout):
    /// answer with [`EpisodeState::last_verdict`], without scoring again.
    Resend,
}

/// Everything the daemon keeps per open episode.
pub struct EpisodeState {
    /// The episode id.
    pub id: u64,
    /// The client's node id.
    pub client: u128,
    /// Task name.
    pub task: String,
    /// Overlap geometry (h, k, |A|, mask).
    pub geometry: OverlapGeometry,
    /// B.
    pub batch: usize,
    /// S.
    pub scalar_count: usize,
    settings: StacSettings,
    workspace: StacWorkspace,
    /// Where the distances are computed (`[compute] threads`); the loop thread alone by default.
    compute: ComputePool,
    thresholds: [f64; MAX_DETECTORS],
    /// Per-query bands (`threshold = "band"` calibrations): they set `thresholds` per query.
    bands: [Option<Arc<ThresholdBand>>; MAX_DETECTORS],
    alarm_detectors: u32,
    rule: Option<QuantileRule>,
    scores: CumulativeScores,
    /// The index the next check must carry.
    pub next_query: u64,
    prev: PrevBatch,
    /// Last request of this episode (idle timeout).
    pub last_activity: Instant,
    /// Recording buffers, when the task is recorded.
    pub recording: Option<Recording>,
    /// The VLM monitor's link, when it watches the episode.
    pub vlm: Option<crate::vlm_link::VlmLinkEpisode>,
    /// The verdict sent for query `next_query - 1`, answered again to a resend of that index.
    last_verdict: Verdict,
    /// The check client port of the owner's node seen last (a cheap ownership test per check).
    pub check_origin: Option<UniqueClientId>,
    /// What the episode has counted (alarms for `STATUS_DETAIL`, its Prometheus series).
    pub record: EpisodeRecord,
    /// Whether the daemon's queue of idle-time work holds this episode
    /// ([`EpisodeState::prepare_next`] is due).
    pub prepare_queued: bool,
}

/// Who and what an episode is, from BEGIN.
pub struct EpisodeSetup {
    /// The episode id.
    pub id: u64,
    /// The client's node id.
    pub client: u128,
    /// Task name.
    pub task: String,
    /// Overlap geometry.
    pub geometry: OverlapGeometry,
    /// B.
    pub batch: usize,
    /// S.
    pub scalar_count: usize,
}

/// What an episode is scored with, resolved at begin.
pub struct EpisodeScoring {
    /// Kernel rules.
    pub settings: StacSettings,
    /// Thresholds per slot (+inf: none).
    pub thresholds: [f64; MAX_DETECTORS],
    /// Per-query threshold bands per slot, for band calibrations.
    pub bands: [Option<Arc<ThresholdBand>>; MAX_DETECTORS],
    /// Slots raising the combined alarm.
    pub alarm_detectors: u32,
    /// The comparison, `None` when uncalibrated.
    pub rule: Option<QuantileRule>,
}

impl EpisodeState {
    /// A fresh episode; allocates its STAC workspace for `setup.batch` samples.
    pub fn new(
        setup: EpisodeSetup,
        scoring: EpisodeScoring,
        recording: Option<Recording>,
        record: EpisodeRecord,
    ) -> Self {
        let EpisodeSetup { id, client, task, geometry, batch, scalar_count } = setup;
        Self {
            id,
            client,
            task,
            workspace: {
                let mut ws = StacWorkspace::new(geometry.clone(), batch);
                ws.set_parallel(false);
                ws
            },
            compute: ComputePool::new(1, false).expect("one thread needs no pool"),
            geometry,
            batch,
            scalar_count,
            settings: scoring.settings,
            thresholds: scoring.thresholds,
            bands: scoring.bands,
            alarm_detectors: scoring.alarm_detectors,
            rule: scoring.rule,
            scores: CumulativeScores::new(),
            next_query: 0,
            prev: PrevBatch::None,
            last_activity: Instant::now(),
            recording,
            vlm: None,
            last_verdict: Verdict::default(),
            check_origin: None,
            record,
            prepare_queued: false,
        }
    }

    /// Computes this episode's distances on `compute`'s threads (the pool's handle for this
    /// episode, with its arrival schedule: done at BEGIN, it allocates nothing per check).
    pub fn set_compute(&mut self, compute: &ComputePool) {
        self.compute = compute.for_episode(2 * self.batch, self.geometry.dim());
        self.workspace.set_parallel(self.compute.parallel());
        self.workspace.set_min_parallel_work(compute.min_parallel_work());
    }

    /// Whether the previous batch is a borrowed request.
    pub fn holds_request(&self) -> bool {
        matches!(self.prev, PrevBatch::Held(_))
    }

    /// Checks a request's header against the episode (dims, length, order): the next query
    /// (with its layout), or a resend of the last scored one.
    pub fn accept(&self, header: &CheckHeader, payload_len: usize) -> Result<Accepted, Refusal> {
        let (h, a) = (self.geometry.horizon(), self.geometry.action_dim());
        if header.batch as usize != self.batch
            || header.horizon as usize != h
            || header.action_dim as usize != a
            || header.scalar_count as usize != self.scalar_count
        {
            return Err(Refusal::new(
                ErrorCode::DimsMismatch,
                format!(
                    "B,h,|A|,S = {},{},{},{}; episode has {},{h},{a},{}",
                    header.batch, header.horizon, header.action_dim, header.scalar_count, self.batch, self.scalar_count
                ),
            ));
        }
        let layout = header.layout();
        if layout.total() != payload_len {
            return Err(Refusal::new(
                ErrorCode::PayloadLength,
                format!("payload has {payload_len} floats, header announces {}", layout.total()),
            ));
        }
        if self.next_query > 0 && header.query_index == self.next_query - 1 {
            return Ok(Accepted::Resend);
        }
        if header.query_index != self.next_query {
            return Err(Refusal::new(
                ErrorCode::OutOfOrder,
                format!("query index {}, expected {}", header.query_index, self.next_query),
            ));
        }
        Ok(Accepted::Fresh(layout))
    }

    /// Keeps the verdict just sent for the last scored query, for a resend of its index.
    pub fn remember_verdict(&mut self, verdict: &Verdict) {
        self.last_verdict = *verdict;
    }

    /// The verdict of query `next_query - 1` as it was sent.
    pub fn last_verdict(&self) -> &Verdict {
        &self.last_verdict
    }

    /// Scores one accepted query (payload validated finite) into `verdict`: its values by the
    /// one per-query rule ([`QueryValues`]), as the offline scorer computes them, then the
    /// cumulative scores, thresholds and alarms.
    pub fn score(&mut self, layout: &CheckLayout, payload: &[f32], verdict: &mut Verdict) -> Result<(), Refusal> {
        let geometry = &self.geometry;
        let curr = ChunkBatch::new(layout.batch(payload), self.batch, geometry)
            .map_err(|e| Refusal::new(ErrorCode::DimsMismatch, e.to_string()))?;
        let mut distances = None;
        // At query 0 an episode that sends executed chunks has none before it yet.
        let mut previous_executed =
            if layout.executed_len > 0 { PreviousExecuted::NoneYet } else { PreviousExecuted::NotSent };
        if let Some((prev_batch, prev_executed)) = prev_slices(&self.prev, layout.batch_len) {
            let prev_batch = ChunkBatch::new(prev_batch, self.batch, geometry)
                .map_err(|e| Refusal::new(ErrorCode::Internal, format!("previous batch: {e}")))?;
            let (workspace, settings) = (&mut self.workspace, &self.settings);
            // With the previous batch's terms prepared after its verdict (`prepare_next`),
            // only the terms that need this batch remain; the bits are the same either way.
            let d = self
                .compute
                .run_check(|| {
                    if workspace.is_prepared() {
                        workspace.distances_from_prepared(curr, settings)
                    } else {
                        workspace.distances(prev_batch, curr, settings)
                    }
                })
                .map_err(|e| match e {
                    StacError::NonFinite { .. } => Refusal::new(ErrorCode::NonFinite, e.to_string()),
                    e => Refusal::new(ErrorCode::Internal, e.to_string()),
                })?;
            distances = Some(d);
            previous_executed = prev_executed.map_or(PreviousExecuted::NotSent, PreviousExecuted::Chunk);
        }
        let scalars = layout.scalars(payload).iter().map(|&s| f64::from(s));
        let query = QueryValues::compute(geometry, curr, distances.as_ref(), previous_executed, scalars);
        self.scores.add(&query);
        verdict.values = query.values;
        verdict.mmd_gamma = query.gamma;
        verdict.kde_bandwidth = query.bandwidth;
        let mut alarms = 0u32;
        for slot in (0..MAX_DETECTORS).filter(|&slot| query.has(slot)) {
            if let Some(band) = &self.bands[slot] {
                self.thresholds[slot] = band.at(self.next_query as usize);
            }
            if let Some(rule) = self.rule
                && rule.alarm(self.scores.value(slot), self.thresholds[slot])
            {
                alarms |= 1 << slot;
            }
        }
        verdict.scores = self.scores.values();
        verdict.thresholds = self.thresholds;
        verdict.detector_mask = query.mask;
        verdict.alarm_mask = alarms;
        verdict.alarm_detectors = self.alarm_detectors;
        verdict.flags = 0;
        if self.rule.is_none() {
            verdict.flags |= verdict_flags::UNCALIBRATED;
        } else if alarms & self.alarm_detectors != 0 {
            verdict.flags |= verdict_flags::ALARM;
        }
        if let Some(r) = self.recording.as_mut() {
            r.push_query(layout.batch(payload), layout.executed(payload), layout.scalars(payload));
        }
        Ok(())
    }

    /// After a scored query: keeps its request as the previous batch, borrowed if `hold`,
    /// copied otherwise. Returns `(held before, held now)`.
    pub fn keep_previous(&mut self, request: CheckRequest, hold: bool) -> (bool, bool) {
        let was_held = self.holds_request();
        self.next_query += 1;
        if hold {
            self.prev = PrevBatch::Held(request);
            return (was_held, true);
        }
        let layout = request.user_header().layout();
        let payload: &[f32] = request.payload();
        let keep = layout.batch_len + layout.executed_len;
        match &mut self.prev {
            PrevBatch::Copied { data, executed } => {
                data.clear();
                data.extend_from_slice(&payload[..keep]);
                *executed = layout.executed_len > 0;
            }
            prev => {
                // First copy of this episode: one allocation sized for batch + executed chunk.
                let mut data = Vec::with_capacity(layout.batch_len + self.geometry.chunk_len());
                data.extend_from_slice(&payload[..keep]);
                *prev = PrevBatch::Copied { data, executed: layout.executed_len > 0 };
            }
        }
        (was_held, false)
    }

    /// Off the critical path, when the daemon has nothing else to serve after query t's
    /// verdict was sent and its batch kept ([`EpisodeState::keep_previous`]): precomputes what
    /// scoring query t+1 needs from batch t alone (STAC's tail terms,
    /// [`StacWorkspace::prepare_next`]), so the next check computes only the terms that need
    /// the new batch. A failure here only means the next check takes
    /// the full path (which reports any error).
    pub fn prepare_next(&mut self) {
        let batch_len = self.batch * self.geometry.chunk_len();
        let Some((prev, _)) = prev_slices(&self.prev, batch_len) else { return };
        let Ok(prev) = ChunkBatch::new(prev, self.batch, &self.geometry) else { return };
        let (workspace, settings) = (&mut self.workspace, &self.settings);
        if let Err(e) = self.compute.run(|| workspace.prepare_next(prev, settings)) {
            tracing::debug!(error = %e, "no STAC precompute for the next query (it takes the full path)");
        }
    }

    /// Lets go of a borrowed previous request (episode end). Returns whether one was held.
    pub fn release_previous(&mut self) -> bool {
        let was_held = self.holds_request();
        self.prev = PrevBatch::None;
        was_held
    }

    /// Hands a frame of the episode to its VLM monitor and its recording. The frame is copied
    /// once: into shared ownership when the monitor takes it (the recording keeps a reference
    /// to the same bytes), else into the recording's block.
    pub fn store_frame(&mut self, header: &FrameHeader, pixels: &[u8]) {
        let shared = self.vlm.as_ref().and_then(|vlm| vlm.frame(header, pixels));
        if let Some(r) = self.recording.as_mut() {
            let pixels = match shared {
                Some(shared) => FramePixels::Shared(shared),
                None => FramePixels::Borrowed(pixels),
            };
            let (h, w, c) = (header.height as usize, header.width as usize, header.channels as usize);
            r.push_frame(h, w, c, header.step, pixels);
        }
        self.last_activity = Instant::now();
    }
}

/// The previous query's batch and executed chunk (`batch_len` floats of samples), if any.
fn prev_slices(prev: &PrevBatch, batch_len: usize) -> Option<(&[f32], Option<&[f32]>)> {
    match prev {
        PrevBatch::None => None,
        PrevBatch::Held(request) => {
            let p: &[f32] = request.payload();
            let l = request.user_header().layout();
            Some((l.batch(p), l.executed(p)))
        }
        PrevBatch::Copied { data, executed } => Some((&data[..batch_len], executed.then(|| &data[batch_len..]))),
    }
}

/// Index of the first value that is NaN, infinite or above 1e15 in magnitude (the STAC
/// kernels' limit), if any.
pub fn first_bad_value(payload: &[f32]) -> Option<usize> {
    // Branch-free scan first (vectorises); locate only when something is wrong.
    let all_ok = payload.iter().fold(true, |ok, v| ok & (v.abs() <= 1e15));
    if all_ok { None } else { payload.iter().position(|v| v.is_nan() || v.abs() > 1e15) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_values_are_found() {
        assert_eq!(first_bad_value(&[0.0, 1.0, -1e15]), None);
        assert_eq!(first_bad_value(&[0.0, f32::NAN, 1.0]), Some(1));
        assert_eq!(first_bad_value(&[0.0, 1.0, f32::NEG_INFINITY]), Some(2));
        assert_eq!(first_bad_value(&[2e15]), Some(0));
    }
}
