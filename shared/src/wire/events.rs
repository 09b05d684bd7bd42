//! The observation stream `<prefix>/events`: one fixed-size [`Event`] per check, episode
//! begin and end, VLM answer and calibration reload, published by the daemon on an iceoryx2
//! publish-subscribe service with safe overflow (a slow or stopped subscriber loses its oldest
//! events, never slows the daemon). Layout pinned by the tests below and listed in
//! `docs/wire.md` ("The event stream").

use iceoryx2::prelude::ZeroCopySend;

use super::{MAX_DETECTORS, PROTOCOL_VERSION, ServiceNames, TASK_NAME_LEN, vlm_status};

/// Length of [`Event::text`] (UTF-8, NUL-padded; longer texts are cut at a character boundary).
pub const EVENT_TEXT_LEN: usize = 512;

/// Values of [`Event::kind`].
pub mod event_kind {
    /// An episode began: task, geometry, BEGIN's response flags, the scalar names in `text`.
    pub const BEGIN: u32 = 1;
    /// A check was answered (scored, or refused with `error` set; resends are not published).
    pub const CHECK: u32 = 2;
    /// An episode ended: its label, whether it was aborted, why (in `text`), and its last
    /// verdict's scores, thresholds and alarm bits.
    pub const END: u32 = 3;
    /// The VLM monitor answered for an episode: its state, and the answer's text in `text`.
    pub const VLM_ANSWER: u32 = 4;
    /// The calibrations were reloaded (file change or SIGHUP).
    pub const RELOAD: u32 = 5;
}

/// Bits of [`Event::flags`] for [`event_kind::RELOAD`] (other kinds carry
/// [`super::verdict_flags`] or, for BEGIN, [`super::control_flags`]).
pub mod reload_flags {
    /// The reload was asked for by SIGHUP (otherwise a file change found by the poll).
    pub const FORCED: u32 = 1;
    /// The calibrations in force changed.
    pub const CHANGED: u32 = 2;
}

/// One event of `<prefix>/events`. Type name `sentinel.v1.Event`, 1080 bytes, alignment 8.
/// Which fields are meaningful depends on `kind` (docs/wire.md); the others are 0 (the
/// thresholds +inf).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("sentinel.v1.Event")]
#[repr(C)]
pub struct Event {
    /// 1 for the daemon's first event, then +1 per event published: a gap is the number of
    /// events this subscriber lost.
    pub sequence: u64,
    /// Unix time in nanoseconds the event was published.
    pub unix_ns: u64,
    /// The episode (0 for RELOAD).
    pub episode_id: u64,
    /// CHECK: the query index; END: the number of queries scored; VLM_ANSWER: the index of the
    /// check at which the answer was seen.
    pub query_index: u64,
    /// CHECK, END, VLM_ANSWER: Unix time in nanoseconds of the VLM monitor's last answer; 0: none.
    pub vlm_answer_unix_ns: u64,
    /// CHECK: the verdict's compute time, microseconds.
    pub compute_us: f64,
    /// CHECK, END: the per-query detector values (slots of [`super::detector`]).
    pub values: [f64; MAX_DETECTORS],
    /// CHECK, END: cumulative scores.
    pub scores: [f64; MAX_DETECTORS],
    /// CHECK, END: thresholds (+inf where none).
    pub thresholds: [f64; MAX_DETECTORS],
    /// One of [`event_kind`].
    pub kind: u32,
    /// The daemon's [`PROTOCOL_VERSION`].
    pub protocol_version: u32,
    /// CHECK, END: [`super::verdict_flags`]; BEGIN: [`super::control_flags`] of the BEGIN
    /// response; RELOAD: [`reload_flags`].
    pub flags: u32,
    /// CHECK, END: bit i set: slot i is computed.
    pub detector_mask: u32,
    /// CHECK, END: bit i set: detector i's score crossed its threshold.
    pub alarm_mask: u32,
    /// CHECK, END: bit i set: detector i raises the combined alarm.
    pub alarm_detectors: u32,
    /// CHECK, END, VLM_ANSWER: one of [`vlm_status`].
    pub vlm_status: u32,
    /// CHECK: 0 or the refusal's [`super::error_code`] (then `text` is its message).
    pub error: u32,
    /// END: one of [`super::success_label`].
    pub success: u32,
    /// END: 1 when the episode was aborted (client died or left, idle timeout, shutdown).
    pub aborted: u32,
    /// BEGIN: B.
    pub batch: u32,
    /// BEGIN: h.
    pub horizon: u32,
    /// BEGIN: k.
    pub exec_horizon: u32,
    /// BEGIN: |A|.
    pub action_dim: u32,
    /// BEGIN: S.
    pub scalar_count: u32,
    /// RELOAD: tasks with a calibration in force.
    pub calibrated_tasks: u32,
    /// RELOAD: calibration files rejected.
    pub rejected_files: u32,
    /// Explicit padding, 0.
    pub reserved: u32,
    /// The episode's task (BEGIN, CHECK, END, VLM_ANSWER), UTF-8, NUL-padded.
    pub task: [u8; TASK_NAME_LEN],
    /// BEGIN: the scalar names, comma-separated; CHECK: a refusal's message; END: why it ended;
    /// VLM_ANSWER: the answer's text; RELOAD: why no calibration is in force, if so. UTF-8,
    /// NUL-padded.
    pub text: [u8; EVENT_TEXT_LEN],
}

impl Default for Event {
    fn default() -> Self {
        Self {
            sequence: 0,
            unix_ns: 0,
            episode_id: 0,
            query_index: 0,
            vlm_answer_unix_ns: 0,
            compute_us: 0.0,
            values: [0.0; MAX_DETECTORS],
            scores: [0.0; MAX_DETECTORS],
            thresholds: [f64::INFINITY; MAX_DETECTORS],
            kind: 0,
            protocol_version: PROTOCOL_VERSION,
            flags: 0,
            detector_mask: 0,
            alarm_mask: 0,
            alarm_detectors: 0,
            vlm_status: vlm_status::DISABLED,
            error: 0,
            success: 0,
            aborted: 0,
            batch: 0,
            horizon: 0,
            exec_horizon: 0,
            action_dim: 0,
            scalar_count: 0,
            calibrated_tasks: 0,
            rejected_files: 0,
            reserved: 0,
            task: [0; TASK_NAME_LEN],
            text: [0; EVENT_TEXT_LEN],
        }
    }
}

impl Event {
    /// Resets every field to [`Event::default`] in place (a loaned sample is reused memory).
    /// Allocates nothing.
    pub fn clear(&mut self) {
        *self = Event::default();
    }

    /// Copies a verdict's scoring fields (values, scores, thresholds, flags, masks, VLM state,
    /// error, compute time and query index) into the event.
    pub fn copy_verdict(&mut self, v: &super::Verdict) {
        self.query_index = v.query_index;
        self.vlm_answer_unix_ns = v.vlm_answer_unix_ns;
        self.compute_us = v.compute_us;
        self.values = v.values;
        self.scores = v.scores;
        self.thresholds = v.thresholds;
        self.flags = v.flags;
        self.detector_mask = v.detector_mask;
        self.alarm_mask = v.alarm_mask;
        self.alarm_detectors = v.alarm_detectors;
        self.vlm_status = v.vlm_status;
        self.error = v.error;
    }

    /// The combined alarm of a CHECK or END event.
    pub fn alarm(&self) -> bool {
        (self.kind == event_kind::CHECK || self.kind == event_kind::END)
            && self.flags & super::verdict_flags::ALARM != 0
    }
}

impl ServiceNames {
    /// Publish-subscribe service of the daemon's [`Event`]s.
    pub fn events(&self) -> String {
        format!("{}/events", self.prefix())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::{align_of, offset_of, size_of};

    #[test]
    fn event_layout() {
        assert_eq!(size_of::<Event>(), 1080);
        assert_eq!(align_of::<Event>(), 8);
        let offsets = [
            (offset_of!(Event, sequence), 0),
            (offset_of!(Event, unix_ns), 8),
            (offset_of!(Event, episode_id), 16),
            (offset_of!(Event, query_index), 24),
            (offset_of!(Event, vlm_answer_unix_ns), 32),
            (offset_of!(Event, compute_us), 40),
            (offset_of!(Event, values), 48),
            (offset_of!(Event, scores), 176),
            (offset_of!(Event, thresholds), 304),
            (offset_of!(Event, kind), 432),
            (offset_of!(Event, protocol_version), 436),
            (offset_of!(Event, flags), 440),
            (offset_of!(Event, detector_mask), 444),
            (offset_of!(Event, alarm_mask), 448),
            (offset_of!(Event, alarm_detectors), 452),
            (offset_of!(Event, vlm_status), 456),
            (offset_of!(Event, error), 460),
            (offset_of!(Event, success), 464),
            (offset_of!(Event, aborted), 468),
            (offset_of!(Event, batch), 472),
            (offset_of!(Event, horizon), 476),
            (offset_of!(Event, exec_horizon), 480),
            (offset_of!(Event, action_dim), 484),
            (offset_of!(Event, scalar_count), 488),
            (offset_of!(Event, calibrated_tasks), 492),
            (offset_of!(Event, rejected_files), 496),
            (offset_of!(Event, reserved), 500),
            (offset_of!(Event, task), 504),
            (offset_of!(Event, text), 568),
        ];
        for (i, (got, want)) in offsets.iter().enumerate() {
            assert_eq!(got, want, "field {i}");
        }
        // SAFETY: type_name only returns the static name set by the derive.
        assert_eq!(unsafe { Event::type_name() }, "sentinel.v1.Event");
        assert_eq!(ServiceNames::new("t/1").unwrap().events(), "t/1/events");
    }

    #[test]
    fn copy_verdict_and_clear() {
        let v = super::super::Verdict {
            query_index: 7,
            compute_us: 12.5,
            flags: super::super::verdict_flags::ALARM,
            alarm_mask: 1,
            ..Default::default()
        };
        let mut e = Event { kind: event_kind::CHECK, ..Default::default() };
        e.copy_verdict(&v);
        assert!(e.alarm());
        assert_eq!((e.query_index, e.compute_us, e.alarm_mask), (7, 12.5, 1));
        e.kind = event_kind::BEGIN;
        assert!(!e.alarm(), "only CHECK and END carry verdict flags");
        e.clear();
        assert_eq!(e, Event::default());
    }
}
