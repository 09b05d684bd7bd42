//! The `#[repr(C)]` message types. Offsets are pinned by the layout tests below and listed in
//! `docs/wire.md`; changing any of them is a protocol change (bump the version and type names).

use iceoryx2::prelude::ZeroCopySend;

use super::{
    DESCRIPTION_LEN, MAX_DETECTORS, MAX_SCALARS, MESSAGE_LEN, PROTOCOL_VERSION, SCALAR_NAMES_LEN, TASK_NAME_LEN,
};

/// Operations of the control service ([`ControlRequest::op`]).
pub mod op {
    /// Register the client (its node id, pid and wake-up service) and check the protocol version.
    pub const HELLO: u32 = 1;
    /// Begin an episode; the response carries the new episode id.
    pub const BEGIN: u32 = 2;
    /// End an episode, optionally with its success label.
    pub const END: u32 = 3;
    /// Ask for the daemon's counters (clients, episodes, checks, compute-time percentiles).
    pub const STATUS: u32 = 4;
    /// Unregister the client; its open episodes are finalised as aborted.
    pub const BYE: u32 = 5;
    /// On `<prefix>/vlm` (not the control service): the VLM monitor's answers of `episode_id`
    /// (open, or among the recently ended), as JSON.
    pub const VLM_ANSWERS: u32 = 6;
    /// On `<prefix>/vlm` (not the control service): the daemon's detailed status as JSON
    /// (version, calibrations, recording), `sentinel status`'s source.
    pub const STATUS_DETAIL: u32 = 7;
}

/// Values of [`ControlRequest::success`] for [`op::END`].
pub mod success_label {
    /// The episode failed.
    pub const FAILURE: u32 = 0;
    /// The episode succeeded.
    pub const SUCCESS: u32 = 1;
    /// No label (recorded as `"success": null`).
    pub const UNKNOWN: u32 = 2;
}

/// Bits of [`ControlRequest::flags`] and [`ControlResponse::flags`].
pub mod control_flags {
    /// HELLO: the client created `<prefix>/client/<node id hex>` and wants a notification
    /// after each response (otherwise it polls).
    pub const WANTS_WAKE: u32 = 1;
    /// BEGIN response: the task has no calibration file; scores are computed, no alarm is raised.
    pub const UNCALIBRATED: u32 = 2;
    /// BEGIN response: the VLM monitor watches this episode.
    pub const VLM: u32 = 4;
}

/// Bits of [`CheckHeader::flags`].
pub mod check_flags {
    /// The payload carries the executed chunk (h x |A| floats) after the batch.
    pub const HAS_EXECUTED: u32 = 1;
}

/// Bits of [`Verdict::flags`].
pub mod verdict_flags {
    /// The combined alarm: one of the task's alarm detectors crossed its threshold.
    pub const ALARM: u32 = 1;
    /// The task has no calibration: STAC scores only, never a STAC alarm.
    pub const UNCALIBRATED: u32 = 2;
    /// The VLM monitor watches this episode (`vlm_status` is its state).
    pub const VLM: u32 = 4;
    /// The VLM half of the alarm: a finished VLM query counted as a failure (latched).
    pub const VLM_ALARM: u32 = 8;
    /// The episode's recording could not be written (disk full, permissions, retention budget
    /// exhausted): the verdict is valid, the recording of this episode is incomplete. Latched.
    pub const RECORDING_FAILED: u32 = 16;
}

/// Values of [`Verdict::vlm_status`]: the VLM monitor's state (`sentinel_core::vlm::VlmState`).
/// [`verdict_flags::VLM`] tells whether a monitor runs at all.
pub mod vlm_status {
    /// No VLM monitor runs for this episode, or no query was asked yet.
    pub const DISABLED: u32 = 0;
    /// No query asked yet (same code as [`DISABLED`]).
    pub const NONE: u32 = 0;
    /// The first query is in flight.
    pub const PENDING: u32 = 1;
    /// The latest answer: the robot is making progress.
    pub const OK: u32 = 2;
    /// The latest answer: the robot is failing.
    pub const FAILURE: u32 = 3;
    /// The latest query got no answer (timeouts, errors, retries spent).
    pub const UNAVAILABLE: u32 = 4;
    /// The latest answer had no readable "Overall assessment".
    pub const UNPARSABLE: u32 = 5;
}

/// Detector slots of [`Verdict::values`], [`Verdict::scores`] and [`Verdict::thresholds`].
pub mod detector {
    /// STAC biased MMD^2.
    pub const STAC_MMD: usize = 0;
    /// STAC forward KL.
    pub const STAC_KL_FORWARD: usize = 1;
    /// STAC reverse KL.
    pub const STAC_KL_REVERSE: usize = 2;
    /// Temporal min against the previously executed chunk.
    pub const TEMPORAL_MIN: usize = 3;
    /// Output variance of the batch.
    pub const OUTPUT_VARIANCE: usize = 4;
    /// Slot of the first per-query scalar (`scalar_<name>`, in the order given at BEGIN).
    pub const SCALAR_BASE: usize = 5;
    /// Names of the fixed slots, as used in calibration files.
    pub const FIXED_NAMES: [&str; 5] =
        ["stac_mmd", "stac_kl_forward", "stac_kl_reverse", "temporal_min", "output_variance"];
}

/// Request of the control service `<prefix>/control`. Type name `sentinel.v1.ControlRequest`,
/// 1424 bytes, alignment 8.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("sentinel.v1.ControlRequest")]
#[repr(C)]
pub struct ControlRequest {
    /// Low 64 bits of the client's iceoryx2 node id (0 with `node_id_hi` 0: not given; the
    /// daemon then cannot notice the client dying and relies on its idle timeout).
    pub node_id_lo: u64,
    /// High 64 bits of the client's node id.
    pub node_id_hi: u64,
    /// END: the episode to end.
    pub episode_id: u64,
    /// BEGIN: the task's time limit in seconds for the VLM monitor; 0 or NaN: none.
    pub time_limit_s: f64,
    /// BEGIN: the control rate in Hz; 0 or NaN: unknown.
    pub rate_hz: f64,
    /// Must be [`PROTOCOL_VERSION`].
    pub protocol_version: u32,
    /// One of [`op`].
    pub op: u32,
    /// The client's process id (shown by `sentinel status`).
    pub pid: u32,
    /// BEGIN: chunk horizon h.
    pub horizon: u32,
    /// BEGIN: executed steps k per chunk (0 < k < h).
    pub exec_horizon: u32,
    /// BEGIN: samples per query B.
    pub batch: u32,
    /// BEGIN: action dim |A|.
    pub action_dim: u32,
    /// BEGIN: number of per-query scalars S (at most [`MAX_SCALARS`]).
    pub scalar_count: u32,
    /// END: one of [`success_label`].
    pub success: u32,
    /// Bits of [`control_flags`].
    pub flags: u32,
    /// BEGIN: task name, UTF-8, NUL-padded.
    pub task: [u8; TASK_NAME_LEN],
    /// BEGIN: the S scalar names, comma-separated, UTF-8, NUL-padded.
    pub scalar_names: [u8; SCALAR_NAMES_LEN],
    /// BEGIN: free-text task description for the VLM monitor, UTF-8, NUL-padded.
    pub description: [u8; DESCRIPTION_LEN],
}

impl Default for ControlRequest {
    fn default() -> Self {
        Self {
            node_id_lo: 0,
            node_id_hi: 0,
            episode_id: 0,
            time_limit_s: 0.0,
            rate_hz: 0.0,
            protocol_version: PROTOCOL_VERSION,
            op: 0,
            pid: 0,
            horizon: 0,
            exec_horizon: 0,
            batch: 0,
            action_dim: 0,
            scalar_count: 0,
            success: success_label::UNKNOWN,
            flags: 0,
            task: [0; TASK_NAME_LEN],
            scalar_names: [0; SCALAR_NAMES_LEN],
            description: [0; DESCRIPTION_LEN],
        }
    }
}

impl ControlRequest {
    /// The client's node id as one value.
    pub fn node_id(&self) -> u128 {
        ((self.node_id_hi as u128) << 64) | self.node_id_lo as u128
    }

    /// Stores a node id in the two halves.
    pub fn set_node_id(&mut self, id: u128) {
        self.node_id_lo = id as u64;
        self.node_id_hi = (id >> 64) as u64;
    }
}

/// Response of the control service. Type name `sentinel.v1.ControlResponse`, 256 bytes,
/// alignment 8. The status fields are filled for every op.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("sentinel.v1.ControlResponse")]
#[repr(C)]
pub struct ControlResponse {
    /// BEGIN: the new episode id; END: the ended one.
    pub episode_id: u64,
    /// Low 64 bits of the daemon's iceoryx2 node id (watch it to notice the daemon dying).
    pub daemon_node_id_lo: u64,
    /// High 64 bits of the daemon's node id.
    pub daemon_node_id_hi: u64,
    /// Checks answered since start (errors included).
    pub checks_served: u64,
    /// Episodes begun since start.
    pub episodes_begun: u64,
    /// Seconds since the daemon started.
    pub uptime_s: f64,
    /// Median compute time of the recent checks, microseconds (NaN: none yet).
    pub compute_us_p50: f64,
    /// 99th percentile compute time, microseconds.
    pub compute_us_p99: f64,
    /// 99.9th percentile compute time, microseconds.
    pub compute_us_p999: f64,
    /// Largest compute time, microseconds.
    pub compute_us_max: f64,
    /// The daemon's [`PROTOCOL_VERSION`].
    pub protocol_version: u32,
    /// 0 or one of [`super::error_code`].
    pub error: u32,
    /// The op answered.
    pub op: u32,
    /// Bits of [`control_flags`].
    pub flags: u32,
    /// Registered clients.
    pub clients: u32,
    /// Open episodes.
    pub open_episodes: u32,
    /// The daemon's process id.
    pub daemon_pid: u32,
    /// Configured maximum B.
    pub max_batch: u32,
    /// Configured maximum |A|.
    pub max_action_dim: u32,
    /// Configured maximum h.
    pub max_horizon: u32,
    /// Configured maximum S.
    pub max_scalars: u32,
    /// Number of compute times the percentiles are taken over.
    pub compute_samples: u32,
    /// Error or info message, UTF-8, NUL-padded.
    pub message: [u8; MESSAGE_LEN],
}

impl Default for ControlResponse {
    fn default() -> Self {
        Self {
            episode_id: 0,
            daemon_node_id_lo: 0,
            daemon_node_id_hi: 0,
            checks_served: 0,
            episodes_begun: 0,
            uptime_s: 0.0,
            compute_us_p50: f64::NAN,
            compute_us_p99: f64::NAN,
            compute_us_p999: f64::NAN,
            compute_us_max: f64::NAN,
            protocol_version: PROTOCOL_VERSION,
            error: 0,
            op: 0,
            flags: 0,
            clients: 0,
            open_episodes: 0,
            daemon_pid: 0,
            max_batch: 0,
            max_action_dim: 0,
            max_horizon: 0,
            max_scalars: 0,
            compute_samples: 0,
            message: [0; MESSAGE_LEN],
        }
    }
}

impl ControlResponse {
    /// The daemon's node id as one value.
    pub fn daemon_node_id(&self) -> u128 {
        ((self.daemon_node_id_hi as u128) << 64) | self.daemon_node_id_lo as u128
    }
}

/// Request user header of the check service `<prefix>/check`; the request payload is `[f32]`
/// laid out as [`CheckLayout`]. Type name `sentinel.v1.CheckHeader`, 40 bytes, alignment 8.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("sentinel.v1.CheckHeader")]
#[repr(C)]
pub struct CheckHeader {
    /// The episode id from BEGIN.
    pub episode_id: u64,
    /// 0 for the first query of the episode, then +1 per answered check.
    pub query_index: u64,
    /// Must be [`PROTOCOL_VERSION`].
    pub protocol_version: u32,
    /// B.
    pub batch: u32,
    /// h.
    pub horizon: u32,
    /// |A|.
    pub action_dim: u32,
    /// Bits of [`check_flags`].
    pub flags: u32,
    /// S.
    pub scalar_count: u32,
}

impl Default for CheckHeader {
    fn default() -> Self {
        Self {
            episode_id: 0,
            query_index: 0,
            protocol_version: PROTOCOL_VERSION,
            batch: 0,
            horizon: 0,
            action_dim: 0,
            flags: 0,
            scalar_count: 0,
        }
    }
}

impl CheckHeader {
    /// Where each part lies in the payload this header announces.
    pub fn layout(&self) -> CheckLayout {
        CheckLayout::new(
            self.batch as usize,
            self.horizon as usize,
            self.action_dim as usize,
            self.flags & check_flags::HAS_EXECUTED != 0,
            self.scalar_count as usize,
        )
    }
}

/// The `[f32]` payload of a check, in this order, each row-major and contiguous:
/// the batch `[B, h, |A|]`, then (if [`check_flags::HAS_EXECUTED`]) the executed chunk
/// `[h, |A|]`, then the S scalars.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CheckLayout {
    /// Floats of the batch, `B * h * |A|`.
    pub batch_len: usize,
    /// Floats of the executed chunk, `h * |A|` or 0.
    pub executed_len: usize,
    /// Number of scalars.
    pub scalar_len: usize,
}

impl CheckLayout {
    /// The layout for these dims (saturating, so absurd headers give a huge, refused length).
    pub fn new(batch: usize, horizon: usize, action_dim: usize, executed: bool, scalars: usize) -> Self {
        let chunk = horizon.saturating_mul(action_dim);
        Self {
            batch_len: batch.saturating_mul(chunk),
            executed_len: if executed { chunk } else { 0 },
            scalar_len: scalars,
        }
    }

    /// Total floats of the payload.
    pub fn total(&self) -> usize {
        self.batch_len.saturating_add(self.executed_len).saturating_add(self.scalar_len)
    }

    /// The batch part of `payload`.
    pub fn batch<'a>(&self, payload: &'a [f32]) -> &'a [f32] {
        &payload[..self.batch_len]
    }

    /// The executed chunk, if present.
    pub fn executed<'a>(&self, payload: &'a [f32]) -> Option<&'a [f32]> {
        (self.executed_len > 0).then(|| &payload[self.batch_len..self.batch_len + self.executed_len])
    }

    /// The scalars.
    pub fn scalars<'a>(&self, payload: &'a [f32]) -> &'a [f32] {
        let start = self.batch_len + self.executed_len;
        &payload[start..start + self.scalar_len]
    }

    /// Mutable batch part.
    pub fn batch_mut<'a>(&self, payload: &'a mut [f32]) -> &'a mut [f32] {
        &mut payload[..self.batch_len]
    }

    /// Mutable executed chunk, if present.
    pub fn executed_mut<'a>(&self, payload: &'a mut [f32]) -> Option<&'a mut [f32]> {
        (self.executed_len > 0).then(|| &mut payload[self.batch_len..self.batch_len + self.executed_len])
    }

    /// Mutable scalars.
    pub fn scalars_mut<'a>(&self, payload: &'a mut [f32]) -> &'a mut [f32] {
        let start = self.batch_len + self.executed_len;
        &mut payload[start..start + self.scalar_len]
    }
}

/// Response of the check service. Type name `sentinel.v1.Verdict`, 592 bytes, alignment 8.
/// Slots follow [`detector`]; a slot is meaningful when its bit is set in `detector_mask`.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("sentinel.v1.Verdict")]
#[repr(C)]
pub struct Verdict {
    /// The episode checked.
    pub episode_id: u64,
    /// The query index checked.
    pub query_index: u64,
    /// Unix time in nanoseconds of the VLM monitor's last answer; 0: none.
    pub vlm_answer_unix_ns: u64,
    /// The daemon's compute time for this check, microseconds (validation, distances, verdict).
    pub compute_us: f64,
    /// The MMD kernel scale used (0 at query 0).
    pub mmd_gamma: f64,
    /// The KDE bandwidth used (0 at query 0).
    pub kde_bandwidth: f64,
    /// Raw per-query detector values (unclamped; 0 at query 0 for STAC and temporal min).
    pub values: [f64; MAX_DETECTORS],
    /// Cumulative scores: the sum over queries so far of `max(value, 0)`.
    pub scores: [f64; MAX_DETECTORS],
    /// Calibrated thresholds; +inf where none.
    pub thresholds: [f64; MAX_DETECTORS],
    /// The daemon's [`PROTOCOL_VERSION`].
    pub protocol_version: u32,
    /// 0 or one of [`super::error_code`]; on error only `episode_id`, `query_index` and
    /// `message` are meaningful.
    pub error: u32,
    /// Bits of [`verdict_flags`].
    pub flags: u32,
    /// Bit i set: slot i is computed in this episode.
    pub detector_mask: u32,
    /// Bit i set: detector i's score crossed its threshold.
    pub alarm_mask: u32,
    /// Bit i set: detector i raises the combined alarm (per-task config).
    pub alarm_detectors: u32,
    /// One of [`vlm_status`].
    pub vlm_status: u32,
    /// Explicit padding, 0.
    pub reserved: u32,
    /// Error message, UTF-8, NUL-padded.
    pub message: [u8; MESSAGE_LEN],
}

impl Default for Verdict {
    fn default() -> Self {
        Self {
            episode_id: 0,
            query_index: 0,
            vlm_answer_unix_ns: 0,
            compute_us: 0.0,
            mmd_gamma: 0.0,
            kde_bandwidth: 0.0,
            values: [0.0; MAX_DETECTORS],
            scores: [0.0; MAX_DETECTORS],
            thresholds: [f64::INFINITY; MAX_DETECTORS],
            protocol_version: PROTOCOL_VERSION,
            error: 0,
            flags: 0,
            detector_mask: 0,
            alarm_mask: 0,
            alarm_detectors: 0,
            vlm_status: vlm_status::DISABLED,
            reserved: 0,
            message: [0; MESSAGE_LEN],
        }
    }
}

impl Verdict {
    /// The combined alarm.
    pub fn alarm(&self) -> bool {
        self.flags & verdict_flags::ALARM != 0
    }

    /// Whether the task is uncalibrated (scores only).
    pub fn uncalibrated(&self) -> bool {
        self.flags & verdict_flags::UNCALIBRATED != 0
    }

    /// Whether the VLM monitor watches this episode.
    pub fn vlm_monitored(&self) -> bool {
        self.flags & verdict_flags::VLM != 0
    }

    /// Whether the VLM half of the alarm is raised (a VLM query counted as a failure).
    pub fn vlm_alarm(&self) -> bool {
        self.flags & verdict_flags::VLM_ALARM != 0
    }

    /// Whether the episode's recording failed ([`verdict_flags::RECORDING_FAILED`]).
    pub fn recording_failed(&self) -> bool {
        self.flags & verdict_flags::RECORDING_FAILED != 0
    }

    /// Whether detector slot `slot` alarmed.
    pub fn detector_alarm(&self, slot: usize) -> bool {
        slot < MAX_DETECTORS && self.alarm_mask & (1 << slot) != 0
    }
}

/// User header of the frames service `<prefix>/frames`; the payload is `[u8]` of
/// `height * width * channels` bytes, row-major `[H, W, C]`. Type name
/// `sentinel.v1.FrameHeader`, 40 bytes, alignment 8.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("sentinel.v1.FrameHeader")]
#[repr(C)]
pub struct FrameHeader {
    /// The episode the frame belongs to.
    pub episode_id: u64,
    /// The control step (not query) the frame was taken at.
    pub step: u64,
    /// Unix time in nanoseconds the frame was taken.
    pub timestamp_ns: u64,
    /// Must be [`PROTOCOL_VERSION`].
    pub protocol_version: u32,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Channels (3: RGB).
    pub channels: u32,
}

impl Default for FrameHeader {
    fn default() -> Self {
        Self {
            episode_id: 0,
            step: 0,
            timestamp_ns: 0,
            protocol_version: PROTOCOL_VERSION,
            height: 0,
            width: 0,
            channels: 3,
        }
    }
}

impl FrameHeader {
    /// Bytes of the payload this header announces.
    pub fn payload_len(&self) -> usize {
        (self.height as usize).saturating_mul(self.width as usize).saturating_mul(self.channels as usize)
    }
}

// Compile-time guard: the slot table fits the verdict.
const _: () = assert!(detector::SCALAR_BASE + MAX_SCALARS <= MAX_DETECTORS);

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::{align_of, offset_of, size_of};
    use iceoryx2::prelude::ZeroCopySend;

    #[test]
    fn control_request_layout() {
        assert_eq!(size_of::<ControlRequest>(), 1424);
        assert_eq!(align_of::<ControlRequest>(), 8);
        let offsets = [
            (offset_of!(ControlRequest, node_id_lo), 0),
            (offset_of!(ControlRequest, node_id_hi), 8),
            (offset_of!(ControlRequest, episode_id), 16),
            (offset_of!(ControlRequest, time_limit_s), 24),
            (offset_of!(ControlRequest, rate_hz), 32),
            (offset_of!(ControlRequest, protocol_version), 40),
            (offset_of!(ControlRequest, op), 44),
            (offset_of!(ControlRequest, pid), 48),
            (offset_of!(ControlRequest, horizon), 52),
            (offset_of!(ControlRequest, exec_horizon), 56),
            (offset_of!(ControlRequest, batch), 60),
            (offset_of!(ControlRequest, action_dim), 64),
            (offset_of!(ControlRequest, scalar_count), 68),
            (offset_of!(ControlRequest, success), 72),
            (offset_of!(ControlRequest, flags), 76),
            (offset_of!(ControlRequest, task), 80),
            (offset_of!(ControlRequest, scalar_names), 144),
            (offset_of!(ControlRequest, description), 400),
        ];
        for (i, (got, want)) in offsets.iter().enumerate() {
            assert_eq!(got, want, "field {i}");
        }
    }

    #[test]
    fn control_response_layout() {
        assert_eq!(size_of::<ControlResponse>(), 256);
        assert_eq!(align_of::<ControlResponse>(), 8);
        let offsets = [
            (offset_of!(ControlResponse, episode_id), 0),
            (offset_of!(ControlResponse, daemon_node_id_lo), 8),
            (offset_of!(ControlResponse, daemon_node_id_hi), 16),
            (offset_of!(ControlResponse, checks_served), 24),
            (offset_of!(ControlResponse, episodes_begun), 32),
            (offset_of!(ControlResponse, uptime_s), 40),
            (offset_of!(ControlResponse, compute_us_p50), 48),
            (offset_of!(ControlResponse, compute_us_p99), 56),
            (offset_of!(ControlResponse, compute_us_p999), 64),
            (offset_of!(ControlResponse, compute_us_max), 72),
            (offset_of!(ControlResponse, protocol_version), 80),
            (offset_of!(ControlResponse, error), 84),
            (offset_of!(ControlResponse, op), 88),
            (offset_of!(ControlResponse, flags), 92),
            (offset_of!(ControlResponse, clients), 96),
            (offset_of!(ControlResponse, open_episodes), 100),
            (offset_of!(ControlResponse, daemon_pid), 104),
            (offset_of!(ControlResponse, max_batch), 108),
            (offset_of!(ControlResponse, max_action_dim), 112),
            (offset_of!(ControlResponse, max_horizon), 116),
            (offset_of!(ControlResponse, max_scalars), 120),
            (offset_of!(ControlResponse, compute_samples), 124),
            (offset_of!(ControlResponse, message), 128),
        ];
        for (i, (got, want)) in offsets.iter().enumerate() {
            assert_eq!(got, want, "field {i}");
        }
    }

    #[test]
    fn check_header_layout() {
        assert_eq!(size_of::<CheckHeader>(), 40);
        assert_eq!(align_of::<CheckHeader>(), 8);
        assert_eq!(offset_of!(CheckHeader, episode_id), 0);
        assert_eq!(offset_of!(CheckHeader, query_index), 8);
        assert_eq!(offset_of!(CheckHeader, protocol_version), 16);
        assert_eq!(offset_of!(CheckHeader, batch), 20);
        assert_eq!(offset_of!(CheckHeader, horizon), 24);
        assert_eq!(offset_of!(CheckHeader, action_dim), 28);
        assert_eq!(offset_of!(CheckHeader, flags), 32);
        assert_eq!(offset_of!(CheckHeader, scalar_count), 36);
    }

    #[test]
    fn verdict_layout() {
        assert_eq!(size_of::<Verdict>(), 592);
        assert_eq!(align_of::<Verdict>(), 8);
        let offsets = [
            (offset_of!(Verdict, episode_id), 0),
            (offset_of!(Verdict, query_index), 8),
            (offset_of!(Verdict, vlm_answer_unix_ns), 16),
            (offset_of!(Verdict, compute_us), 24),
            (offset_of!(Verdict, mmd_gamma), 32),
            (offset_of!(Verdict, kde_bandwidth), 40),
            (offset_of!(Verdict, values), 48),
            (offset_of!(Verdict, scores), 176),
            (offset_of!(Verdict, thresholds), 304),
            (offset_of!(Verdict, protocol_version), 432),
            (offset_of!(Verdict, error), 436),
            (offset_of!(Verdict, flags), 440),
            (offset_of!(Verdict, detector_mask), 444),
            (offset_of!(Verdict, alarm_mask), 448),
            (offset_of!(Verdict, alarm_detectors), 452),
            (offset_of!(Verdict, vlm_status), 456),
            (offset_of!(Verdict, reserved), 460),
            (offset_of!(Verdict, message), 464),
        ];
        for (i, (got, want)) in offsets.iter().enumerate() {
            assert_eq!(got, want, "field {i}");
        }
    }

    #[test]
    fn frame_header_layout() {
        assert_eq!(size_of::<FrameHeader>(), 40);
        assert_eq!(align_of::<FrameHeader>(), 8);
        assert_eq!(offset_of!(FrameHeader, episode_id), 0);
        assert_eq!(offset_of!(FrameHeader, step), 8);
        assert_eq!(offset_of!(FrameHeader, timestamp_ns), 16);
        assert_eq!(offset_of!(FrameHeader, protocol_version), 24);
        assert_eq!(offset_of!(FrameHeader, height), 28);
        assert_eq!(offset_of!(FrameHeader, width), 32);
        assert_eq!(offset_of!(FrameHeader, channels), 36);
    }

    #[test]
    fn type_names_are_versioned() {
        // SAFETY: type_name only returns the static name set by the derive.
        unsafe {
            assert_eq!(ControlRequest::type_name(), "sentinel.v1.ControlRequest");
            assert_eq!(ControlResponse::type_name(), "sentinel.v1.ControlResponse");
            assert_eq!(CheckHeader::type_name(), "sentinel.v1.CheckHeader");
            assert_eq!(Verdict::type_name(), "sentinel.v1.Verdict");
            assert_eq!(FrameHeader::type_name(), "sentinel.v1.FrameHeader");
        }
        assert_eq!(PROTOCOL_VERSION, 1, "bump the v1 in the type names with the version");
    }

    #[test]
    fn check_layout_splits_the_payload() {
        let h = CheckHeader {
            batch: 2,
            horizon: 3,
            action_dim: 2,
            flags: check_flags::HAS_EXECUTED,
            scalar_count: 2,
            ..Default::default()
        };
        let l = h.layout();
        assert_eq!((l.batch_len, l.executed_len, l.scalar_len, l.total()), (12, 6, 2, 20));
        let p: Vec<f32> = (0..20).map(|i| i as f32).collect();
        assert_eq!(l.batch(&p)[11], 11.0);
        assert_eq!(l.executed(&p).unwrap(), &p[12..18]);
        assert_eq!(l.scalars(&p), &[18.0, 19.0]);
        let no_exec = CheckLayout::new(2, 3, 2, false, 0);
        assert_eq!((no_exec.total(), no_exec.executed(&p)), (12, None));
        assert_eq!(CheckLayout::new(usize::MAX, 2, 2, true, 1).total(), usize::MAX);
    }

    #[test]
    fn node_ids_split_and_join() {
        let mut r = ControlRequest::default();
        let id = 0x0123_4567_89ab_cdef_fedc_ba98_7654_3210u128;
        r.set_node_id(id);
        assert_eq!(r.node_id(), id);
        assert_eq!(r.node_id_lo, 0xfedc_ba98_7654_3210);
    }
}
