//! The connection to `sentineld` and its episodes. Every wait for the daemon runs with the GIL
//! released and ends within the connection's timeout.

use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use numpy::{PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use sentinel_client::{
    CheckBuffer, ClientError, ConnectOptions, Episode, EpisodeSpec, Monitor, Verdict, query_status, query_status_detail,
};

use crate::errors::{SentinelError, client_error, invalid};
use crate::loan::Loan;

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn timeout(timeout_s: f64) -> PyResult<Duration> {
    if !(timeout_s.is_finite() && timeout_s > 0.0 && timeout_s < 1e6) {
        return Err(invalid(format!("timeout_s must be a finite number of seconds > 0, got {timeout_s}")));
    }
    Ok(Duration::from_secs_f64(timeout_s))
}

/// A connection to `sentineld` (use `sentinel.connect`).
#[pyclass(module = "sentinel._native", frozen)]
pub struct NativeMonitor {
    monitor: Mutex<Option<Monitor>>,
    prefix: String,
    timeout_s: f64,
}

impl NativeMonitor {
    fn monitor(&self) -> PyResult<Monitor> {
        lock(&self.monitor).clone().ok_or_else(|| crate::errors::MonitorUnavailable::new_err("the monitor was closed"))
    }
}

#[pymethods]
impl NativeMonitor {
    /// Connects to the daemon serving `prefix`, waiting up to `timeout_s` for it.
    #[new]
    #[pyo3(signature = (prefix, timeout_s, initial_payload_len = 16384))]
    fn new(py: Python<'_>, prefix: String, timeout_s: f64, initial_payload_len: usize) -> PyResult<Self> {
        let options = ConnectOptions { prefix: prefix.clone(), timeout: timeout(timeout_s)?, initial_payload_len };
        let monitor = py.detach(|| Monitor::connect(options)).map_err(client_error)?;
        Ok(Self { monitor: Mutex::new(Some(monitor)), prefix, timeout_s })
    }

    /// Begins an episode.
    #[pyo3(signature = (task, horizon, exec_horizon, batch, action_dim, description, time_limit_s, rate_hz, scalars))]
    #[allow(clippy::too_many_arguments)]
    fn begin(
        &self,
        py: Python<'_>,
        task: String,
        horizon: usize,
        exec_horizon: usize,
        batch: usize,
        action_dim: usize,
        description: String,
        time_limit_s: Option<f64>,
        rate_hz: Option<f64>,
        scalars: Vec<String>,
    ) -> PyResult<NativeEpisode> {
        let monitor = self.monitor()?;
        let limits = monitor.limits();
        let checks = [
            ("batch", batch, limits.max_batch),
            ("h", horizon, limits.max_horizon),
            ("action_dim", action_dim, limits.max_action_dim),
            ("number of scalars", scalars.len(), limits.max_scalars),
        ];
        for (what, got, max) in checks {
            if got > max as usize {
                return Err(invalid(format!("{what} is {got}, the daemon accepts at most {max}")));
            }
        }
        let spec =
            EpisodeSpec { task, description, time_limit_s, rate_hz, horizon, exec_horizon, batch, action_dim, scalars };
        let episode = py.detach(|| monitor.begin(spec.clone())).map_err(client_error)?;
        Ok(NativeEpisode {
            id: episode.id(),
            uncalibrated: episode.uncalibrated(),
            uncalibrated_reason: episode.uncalibrated_reason().map(str::to_owned),
            inner: Mutex::new(episode),
            monitor,
            spec,
        })
    }

    /// The daemon's service-name prefix.
    #[getter]
    fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The longest wait for any answer, seconds.
    #[getter]
    fn timeout_s(&self) -> f64 {
        self.timeout_s
    }

    /// The daemon's process id.
    #[getter]
    fn daemon_pid(&self) -> PyResult<u32> {
        Ok(self.monitor()?.daemon_pid())
    }

    /// The daemon's maxima: `max_batch`, `max_horizon`, `max_action_dim`, `max_scalars`.
    #[getter]
    fn limits<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let l = self.monitor()?.limits();
        let d = PyDict::new(py);
        d.set_item("max_batch", l.max_batch)?;
        d.set_item("max_horizon", l.max_horizon)?;
        d.set_item("max_action_dim", l.max_action_dim)?;
        d.set_item("max_scalars", l.max_scalars)?;
        Ok(d)
    }

    /// Raises `MonitorUnavailable` if the daemon died or is gone.
    fn ensure_alive(&self, py: Python<'_>) -> PyResult<()> {
        let monitor = self.monitor()?;
        py.detach(|| monitor.ensure_alive()).map_err(client_error)
    }

    /// Whether `close` was called.
    #[getter]
    fn closed(&self) -> bool {
        lock(&self.monitor).is_none()
    }

    /// Says goodbye to the daemon (open episodes keep the connection until they end).
    fn close(&self, py: Python<'_>) {
        let monitor = lock(&self.monitor).take();
        py.detach(move || drop(monitor));
    }
}

/// An open episode (use `Monitor.episode`).
#[pyclass(module = "sentinel._native", frozen)]
pub struct NativeEpisode {
    inner: Mutex<Episode>,
    monitor: Monitor,
    spec: EpisodeSpec,
    id: u64,
    uncalibrated: bool,
    uncalibrated_reason: Option<String>,
}

impl NativeEpisode {
    /// Loans a request, waiting up to the timeout while the connection's loans (the daemon
    /// allows [`MAX_LOANS_PER_CONNECTION`]) are all taken by other threads' checks in flight.
    fn loan_waiting(&self, executed: bool) -> PyResult<CheckBuffer> {
        let deadline = Instant::now() + self.monitor.options().timeout;
        loop {
            let loaned = lock(&self.inner).loan(executed); // not locked while sleeping
            match loaned {
                Err(ClientError::Ipc { detail, .. }) if detail.contains("ExceedsMaxLoans") => {
                    if Instant::now() >= deadline {
                        return Err(SentinelError::new_err(format!(
                            "every check request of this connection is loaned out (sentineld allows \
                             {MAX_LOANS_PER_CONNECTION} at once): check or release the other loans, or use one \
                             sentinel.connect() per thread"
                        )));
                    }
                    std::thread::sleep(Duration::from_millis(1));
                }
                other => return other.map_err(client_error),
            }
        }
    }

    /// Ends `loan` (its views are invalidated) and hands over its request, if it was made for
    /// this episode.
    fn take_loan(&self, py: Python<'_>, loan: &Bound<'_, Loan>) -> PyResult<CheckBuffer> {
        let loan = loan.get();
        if loan.episode_id != self.id {
            return Err(invalid(format!(
                "the loan was made for episode {:#x}, not this episode {:#x}",
                loan.episode_id, self.id
            )));
        }
        loan.take(py)
    }
}

/// Check requests one connection may hold loaned at once (the daemon's `max_loaned_requests`).
const MAX_LOANS_PER_CONNECTION: usize = 2;

#[pymethods]
impl NativeEpisode {
    /// Loans the next check's request from shared memory, with room for the executed chunk if
    /// `executed`.
    fn loan(&self, py: Python<'_>, executed: bool) -> PyResult<Loan> {
        // Detached: another thread may hold the episode while it waits for a verdict.
        let buffer = py.detach(|| self.loan_waiting(executed))?;
        let s = &self.spec;
        Ok(Loan::new(
            buffer,
            self.monitor.clone(),
            self.id,
            [s.batch, s.horizon, s.action_dim],
            s.scalars.len(),
            executed,
        ))
    }

    /// Sends the loaned request (ending the loan: its views are invalidated first) and waits for
    /// the verdict with the GIL released.
    fn check<'py>(&self, py: Python<'py>, loan: &Bound<'py, Loan>) -> PyResult<Bound<'py, PyDict>> {
        let buffer = self.take_loan(py, loan)?;
        let verdict = py.detach(|| lock(&self.inner).check(buffer)).map_err(client_error)?;
        verdict_dict(py, &verdict)
    }

    /// Sends the loaned request (ending the loan) and returns once it is published; the
    /// previous submitted query's verdict, if it was not collected, is waited for first and
    /// returned (GIL released).
    fn submit<'py>(&self, py: Python<'py>, loan: &Bound<'py, Loan>) -> PyResult<Option<Bound<'py, PyDict>>> {
        let buffer = self.take_loan(py, loan)?;
        let previous = py.detach(|| lock(&self.inner).submit(buffer)).map_err(client_error)?;
        previous.map(|v| verdict_dict(py, &v)).transpose()
    }

    /// The submitted query's verdict: waits up to the timeout counted from the submit
    /// (`timeout_s` None), or at most `timeout_s` (then None if it has not come). GIL released.
    #[pyo3(signature = (timeout_s = None))]
    fn verdict<'py>(&self, py: Python<'py>, timeout_s: Option<f64>) -> PyResult<Option<Bound<'py, PyDict>>> {
        let wait = match timeout_s {
            None => None,
            Some(0.0) => Some(Duration::ZERO),
            Some(t) => Some(timeout(t)?),
        };
        let verdict = py
            .detach(|| {
                let mut episode = lock(&self.inner);
                match wait {
                    None => episode.verdict().map(Some),
                    Some(w) => episode.verdict_within(w),
                }
            })
            .map_err(client_error)?;
        verdict.map(|v| verdict_dict(py, &v)).transpose()
    }

    /// Whether a submitted query's verdict awaits collection.
    #[getter]
    fn pending(&self, py: Python<'_>) -> bool {
        py.detach(|| lock(&self.inner).has_pending())
    }

    /// Why the task is uncalibrated although a calibration file names it (None otherwise).
    #[getter]
    fn uncalibrated_reason(&self) -> Option<&str> {
        self.uncalibrated_reason.as_deref()
    }

    /// Publishes a C-contiguous uint8 `[H, W, C]` frame taken at control `step` (one copy).
    fn frame(&self, py: Python<'_>, step: u64, pixels: PyReadonlyArray3<'_, u8>) -> PyResult<()> {
        let shape = pixels.shape().to_vec();
        let data = pixels.as_slice().map_err(|_| invalid("frame must be C-contiguous"))?;
        py.detach(|| lock(&self.inner).frame(step, shape[0], shape[1], shape[2], data)).map_err(client_error)
    }

    /// Ends the episode with its success label (`None`: unknown).
    #[pyo3(signature = (success = None))]
    fn end(&self, py: Python<'_>, success: Option<bool>) -> PyResult<()> {
        py.detach(|| lock(&self.inner).end(success)).map_err(client_error)
    }

    /// The daemon's id of this episode.
    #[getter]
    fn id(&self) -> u64 {
        self.id
    }

    /// The index the next check carries.
    #[getter]
    fn next_query(&self, py: Python<'_>) -> u64 {
        py.detach(|| lock(&self.inner).next_query())
    }

    /// Whether the daemon has no calibration for the task (scores only, never an alarm).
    #[getter]
    fn uncalibrated(&self) -> bool {
        self.uncalibrated
    }

    /// Whether `end` was called.
    #[getter]
    fn ended(&self, py: Python<'_>) -> bool {
        py.detach(|| lock(&self.inner).is_ended())
    }

    /// `(B, h, A)`.
    #[getter]
    fn shape(&self) -> (usize, usize, usize) {
        (self.spec.batch, self.spec.horizon, self.spec.action_dim)
    }

    /// Executed steps per chunk k.
    #[getter]
    fn exec_horizon(&self) -> usize {
        self.spec.exec_horizon
    }

    /// The task name.
    #[getter]
    fn task(&self) -> &str {
        &self.spec.task
    }

    /// The scalar names given at begin.
    #[getter]
    fn scalar_names(&self) -> Vec<String> {
        self.spec.scalars.clone()
    }
}

/// The verdict's fields, raw (slots by index); `sentinel.Verdict` names them.
fn verdict_dict<'py>(py: Python<'py>, v: &Verdict) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("episode_id", v.episode_id)?;
    d.set_item("query_index", v.query_index)?;
    d.set_item("alarm", v.alarm())?;
    d.set_item("uncalibrated", v.uncalibrated())?;
    d.set_item("recording_failed", v.recording_failed())?;
    d.set_item("compute_us", v.compute_us)?;
    d.set_item("mmd_gamma", v.mmd_gamma)?;
    d.set_item("kde_bandwidth", v.kde_bandwidth)?;
    d.set_item("values", v.values.to_vec())?;
    d.set_item("scores", v.scores.to_vec())?;
    d.set_item("thresholds", v.thresholds.to_vec())?;
    d.set_item("detector_mask", v.detector_mask)?;
    d.set_item("alarm_mask", v.alarm_mask)?;
    d.set_item("alarm_detectors", v.alarm_detectors)?;
    d.set_item("vlm_status", v.vlm_status)?;
    d.set_item("vlm_answer_unix_ns", v.vlm_answer_unix_ns)?;
    Ok(d)
}

/// The counters of the daemon serving `prefix` (without registering as a client).
#[pyfunction]
#[pyo3(signature = (prefix, timeout_s))]
pub fn daemon_status<'py>(py: Python<'py>, prefix: String, timeout_s: f64) -> PyResult<Bound<'py, PyDict>> {
    let t = timeout(timeout_s)?;
    let s = py.detach(|| query_status(&prefix, t)).map_err(client_error)?;
    let d = PyDict::new(py);
    d.set_item("pid", s.pid)?;
    d.set_item("uptime_s", s.uptime_s)?;
    d.set_item("clients", s.clients)?;
    d.set_item("open_episodes", s.open_episodes)?;
    d.set_item("episodes_begun", s.episodes_begun)?;
    d.set_item("checks_served", s.checks_served)?;
    d.set_item("compute_us", s.compute_us.to_vec())?;
    d.set_item("compute_samples", s.compute_samples)?;
    Ok(d)
}

/// The detailed status of the daemon serving `prefix` (`STATUS_DETAIL`), as the JSON text the
/// daemon sent once its typed fields were checked (`sentinel.StatusDetail` reads it).
#[pyfunction]
#[pyo3(signature = (prefix, timeout_s))]
pub fn daemon_status_detail(py: Python<'_>, prefix: String, timeout_s: f64) -> PyResult<String> {
    let t = timeout(timeout_s)?;
    let detail = py.detach(|| query_status_detail(&prefix, t)).map_err(client_error)?;
    Ok(detail.json.to_string())
}
