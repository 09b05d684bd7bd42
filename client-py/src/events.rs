//! `sentinel.EventStream`: a subscriber of the daemon's observation stream `<prefix>/events`
//! (`sentinel_client::EventSubscriber`, the one `sentinel top` uses), each event handed to
//! Python as a dict. Polling never blocks.

use std::sync::Mutex;

use pyo3::prelude::*;
use pyo3::types::PyDict;
use sentinel_client::EventSubscriber;
use sentinel_client::wire::{Event, decode_text, event_kind, success_label};

use crate::errors::client_error;

/// The name of an event kind (`docs/wire.md`), `"unknown"` for a code this client does not know.
fn kind_name(kind: u32) -> &'static str {
    match kind {
        event_kind::BEGIN => "begin",
        event_kind::CHECK => "check",
        event_kind::END => "end",
        event_kind::VLM_ANSWER => "vlm_answer",
        event_kind::RELOAD => "reload",
        _ => "unknown",
    }
}

fn text(field: &[u8]) -> String {
    decode_text(field)
        .map(str::to_owned)
        .unwrap_or_else(|_| String::from_utf8_lossy(field).trim_end_matches('\0').to_owned())
}

/// One event as a dict: every field of `docs/wire.md`'s table, `kind` as its name, `task` and
/// `text` decoded, `success` as True / False / None, `aborted` and `alarm` as bools.
fn event_dict<'py>(py: Python<'py>, e: &Event) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("kind", kind_name(e.kind))?;
    d.set_item("sequence", e.sequence)?;
    d.set_item("unix_ns", e.unix_ns)?;
    d.set_item("episode_id", e.episode_id)?;
    d.set_item("query_index", e.query_index)?;
    d.set_item("vlm_answer_unix_ns", e.vlm_answer_unix_ns)?;
    d.set_item("compute_us", e.compute_us)?;
    d.set_item("values", e.values.to_vec())?;
    d.set_item("scores", e.scores.to_vec())?;
    d.set_item("thresholds", e.thresholds.to_vec())?;
    d.set_item("protocol_version", e.protocol_version)?;
    d.set_item("flags", e.flags)?;
    d.set_item("alarm", e.alarm())?;
    d.set_item("detector_mask", e.detector_mask)?;
    d.set_item("alarm_mask", e.alarm_mask)?;
    d.set_item("alarm_detectors", e.alarm_detectors)?;
    d.set_item("vlm_status", e.vlm_status)?;
    d.set_item("error", e.error)?;
    let success = match e.success {
        success_label::SUCCESS => Some(true),
        success_label::FAILURE => Some(false),
        _ => None,
    };
    d.set_item("success", if e.kind == event_kind::END { success } else { None })?;
    d.set_item("aborted", e.aborted != 0)?;
    d.set_item("batch", e.batch)?;
    d.set_item("horizon", e.horizon)?;
    d.set_item("exec_horizon", e.exec_horizon)?;
    d.set_item("action_dim", e.action_dim)?;
    d.set_item("scalar_count", e.scalar_count)?;
    d.set_item("calibrated_tasks", e.calibrated_tasks)?;
    d.set_item("rejected_files", e.rejected_files)?;
    d.set_item("task", text(&e.task))?;
    d.set_item("text", text(&e.text))?;
    Ok(d)
}

/// A subscriber of `<prefix>/events` (use `sentinel.EventStream`).
#[pyclass(module = "sentinel._native", frozen)]
pub struct EventStream {
    inner: Mutex<EventSubscriber>,
}

impl EventStream {
    fn next_event<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        let event = self.inner.lock().unwrap_or_else(|p| p.into_inner()).receive().map_err(client_error)?;
        event.map(|e| event_dict(py, &e)).transpose()
    }
}

#[pymethods]
impl EventStream {
    /// Opens the event service of the daemon serving `prefix`; `MonitorUnavailable` when there
    /// is none (no daemon with this prefix, or `[events] enabled = false`).
    #[new]
    #[pyo3(signature = (prefix = "sentinel".to_owned()))]
    fn new(prefix: String) -> PyResult<Self> {
        Ok(Self { inner: Mutex::new(EventSubscriber::open(&prefix).map_err(client_error)?) })
    }

    /// The next waiting event as a dict, or None when none is waiting (never blocks).
    fn poll<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        self.next_event(py)
    }

    /// Every waiting event (at most `max`, None: all), oldest first; empty when none waits.
    #[pyo3(signature = (max = None))]
    fn drain<'py>(&self, py: Python<'py>, max: Option<usize>) -> PyResult<Vec<Bound<'py, PyDict>>> {
        let mut out = Vec::new();
        while max.is_none_or(|m| out.len() < m) {
            match self.next_event(py)? {
                Some(e) => out.push(e),
                None => break,
            }
        }
        Ok(out)
    }

    /// Events this subscriber lost (its queue was full): the gaps in the sequence numbers seen.
    #[getter]
    fn lost(&self) -> u64 {
        self.inner.lock().unwrap_or_else(|p| p.into_inner()).lost()
    }

    /// The sequence number of the last event received (0 before the first).
    #[getter]
    fn last_sequence(&self) -> u64 {
        self.inner.lock().unwrap_or_else(|p| p.into_inner()).last_sequence()
    }

    /// The service's name, `<prefix>/events`.
    #[getter]
    fn service(&self) -> String {
        self.inner.lock().unwrap_or_else(|p| p.into_inner()).service().to_owned()
    }

    /// Iterating yields the events waiting now, then stops (it does not wait for more).
    fn __iter__(slf: PyRef<'_, Self>) -> PyRef<'_, Self> {
        slf
    }

    fn __next__<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        self.next_event(py)
    }

    fn __repr__(&self) -> String {
        format!("EventStream({:?}, last_sequence={}, lost={})", self.service(), self.last_sequence(), self.lost())
    }
}
