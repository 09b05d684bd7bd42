//! Episodes: begin, per-query checks written straight into shared memory, frames, end.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use iceoryx2::pending_response::PendingResponse;
use iceoryx2::request_mut::RequestMut;
use sentinel_core::wire::{
    CheckHeader, CheckLayout, DESCRIPTION_LEN, FrameHeader, PROTOCOL_VERSION, SCALAR_NAMES_LEN, TASK_NAME_LEN, Verdict,
    check_flags, control_flags, encode_text, op, success_label,
};

use sentinel_core::vlm::VlmRecord;

use crate::ClientError;
use crate::connection::{Connection, Ipc, Waited};

/// A check in flight.
type PendingCheck = PendingResponse<Ipc, [f32], CheckHeader, Verdict, ()>;

/// Most times one check is sent again within its timeout (see [`Episode::check`]).
const MAX_RESENDS: usize = 2;

/// A task or scalar name as the daemon accepts it: `[A-Za-z0-9_.-]+`, not starting with `.`.
fn plain_name(name: &str) -> bool {
    let plain = |c: char| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.');
    !name.is_empty() && !name.starts_with('.') && name.chars().all(plain)
}

/// What an episode is: the task and the shape of every query's batch.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSpec {
    /// Task name; selects the daemon's task settings and calibration (e.g. `"pusht"`).
    pub task: String,
    /// Free-text task description for the VLM monitor.
    pub description: String,
    /// Time limit in seconds for the VLM monitor, if any.
    pub time_limit_s: Option<f64>,
    /// Control rate in Hz, if known (recorded).
    pub rate_hz: Option<f64>,
    /// Chunk horizon h.
    pub horizon: usize,
    /// Executed steps per chunk k.
    pub exec_horizon: usize,
    /// Samples per query B.
    pub batch: usize,
    /// Action dim |A|.
    pub action_dim: usize,
    /// Names of the per-query scalars sent with every check (may be empty).
    pub scalars: Vec<String>,
}

impl EpisodeSpec {
    /// A spec with no description, limits or scalars.
    pub fn new(task: &str, horizon: usize, exec_horizon: usize, batch: usize, action_dim: usize) -> Self {
        Self {
            task: task.into(),
            description: String::new(),
            time_limit_s: None,
            rate_hz: None,
            horizon,
            exec_horizon,
            batch,
            action_dim,
            scalars: Vec::new(),
        }
    }

    fn validate(&self) -> Result<(), ClientError> {
        let bad = |m: String| Err(ClientError::InvalidInput(m));
        if self.task.is_empty() || self.task.len() > TASK_NAME_LEN {
            return bad(format!("task name must be 1..={TASK_NAME_LEN} bytes, got {}", self.task.len()));
        }
        if self.description.len() > DESCRIPTION_LEN {
            return bad(format!("description is {} bytes, at most {DESCRIPTION_LEN}", self.description.len()));
        }
        // A NUL would cut the text on the wire (the daemon refuses it too, naming the field).
        for (field, text, lines) in [("task", &self.task, false), ("description", &self.description, true)] {
            if let Some(c) = text.chars().find(|&c| c.is_control() && !(lines && matches!(c, '\t' | '\n'))) {
                return bad(format!("{field} holds the control character U+{:04X}", c as u32));
            }
        }
        let names = self.scalars.join(",");
        if names.len() > SCALAR_NAMES_LEN {
            return bad(format!(
                "scalar names take {} bytes joined by commas, at most {SCALAR_NAMES_LEN}",
                names.len()
            ));
        }
        for (i, name) in self.scalars.iter().enumerate() {
            if !plain_name(name) {
                return bad(format!("scalar name {name:?} must be [A-Za-z0-9_.-]+, not starting with '.'"));
            }
            if self.scalars[..i].contains(name) {
                return bad(format!("scalar name {name:?} given twice"));
            }
        }
        for (what, value) in [("time_limit_s", self.time_limit_s), ("rate_hz", self.rate_hz)] {
            if let Some(v) = value
                && !(v.is_finite() && v > 0.0)
            {
                return bad(format!("{what} must be a finite number > 0 (or None), got {v}"));
            }
        }
        let fits = |v: usize| u32::try_from(v).is_ok();
        if ![self.horizon, self.exec_horizon, self.batch, self.action_dim, self.scalars.len()].into_iter().all(fits) {
            return bad("dims must fit in 32 bits".into());
        }
        if self.batch == 0 || self.action_dim == 0 || self.exec_horizon == 0 || self.exec_horizon >= self.horizon {
            return bad(format!(
                "need B >= 1, |A| >= 1 and 0 < k < h; got B={}, |A|={}, h={}, k={}",
                self.batch, self.action_dim, self.horizon, self.exec_horizon
            ));
        }
        Ok(())
    }
}

/// The VLM monitor's answers of an episode, as [`Episode::vlm_answers`] fetched them.
#[derive(Debug, Clone, PartialEq)]
pub struct VlmAnswers {
    /// Whether the episode was still open (more answers may come).
    pub open: bool,
    /// The status and every finished query with its answers.
    pub record: VlmRecord,
}

impl VlmAnswers {
    /// The newest answer text (the chain of thought of the last variant that answered), if any.
    pub fn latest_text(&self) -> Option<&str> {
        self.record.queries.iter().rev().flat_map(|q| q.answers.iter().rev()).find_map(|a| a.text.as_deref())
    }
}

/// An open episode. Checks go in query order; [`Episode::end`] (or dropping it) ends it.
///
/// Two ways to check a query, with the same errors, loan rules and retry-safety:
/// [`Episode::check`] sends it and waits for its verdict; [`Episode::submit`] sends it and
/// returns at once, and [`Episode::verdict`] (or the next submit) collects the verdict later.
pub struct Episode {
    conn: Arc<Connection>,
    id: u64,
    spec: EpisodeSpec,
    next_query: u64,
    uncalibrated: bool,
    uncalibrated_reason: Option<String>,
    /// The submitted query whose verdict has not been collected yet. In a mutex only so that
    /// `Episode` stays `Sync` (a pending response is `Send`, not `Sync`): every `&mut self`
    /// method reaches it through `get_mut`, which locks nothing.
    in_flight: Mutex<Option<InFlight>>,
    ended: bool,
}

/// A check sent and not yet answered: its request, its resend if any, and the clock of its
/// retries (all measured from the first send).
struct InFlight {
    pending: PendingCheck,
    resent: Option<PendingCheck>,
    resends: usize,
    index: u64,
    deadline: Instant,
    /// When to send the query once more if no verdict has come (half the timeout), until done.
    retry_at: Option<Instant>,
}

/// A check request loaned from shared memory: fill the batch (and the executed chunk and
/// scalars) in place, then hand it to [`Episode::check`]. Nothing is copied.
pub struct CheckBuffer {
    request: RequestMut<Ipc, [f32], CheckHeader, Verdict, ()>,
    layout: CheckLayout,
    episode_id: u64,
}

impl CheckBuffer {
    /// The batch `[B, h, |A|]`, row-major, in shared memory (zero-filled at loan).
    pub fn batch_mut(&mut self) -> &mut [f32] {
        self.layout.batch_mut(self.request.payload_mut())
    }

    /// The executed chunk `[h, |A|]`, if loaned with one.
    pub fn executed_mut(&mut self) -> Option<&mut [f32]> {
        self.layout.executed_mut(self.request.payload_mut())
    }

    /// The scalars, in the order named at begin.
    pub fn scalars_mut(&mut self) -> &mut [f32] {
        self.layout.scalars_mut(self.request.payload_mut())
    }

    /// The whole payload (batch, executed chunk, scalars).
    pub fn payload_mut(&mut self) -> &mut [f32] {
        self.request.payload_mut()
    }

    /// Where each part lies in the payload.
    pub fn layout(&self) -> CheckLayout {
        self.layout
    }
}

impl Episode {
    pub(crate) fn begin(conn: Arc<Connection>, spec: EpisodeSpec) -> Result<Episode, ClientError> {
        spec.validate()?;
        let mut r = conn.request(op::BEGIN);
        encode_text(&mut r.task, &spec.task);
        encode_text(&mut r.description, &spec.description);
        encode_text(&mut r.scalar_names, &spec.scalars.join(","));
        r.time_limit_s = spec.time_limit_s.unwrap_or(0.0);
        r.rate_hz = spec.rate_hz.unwrap_or(0.0);
        r.horizon = spec.horizon as u32;
        r.exec_horizon = spec.exec_horizon as u32;
        r.batch = spec.batch as u32;
        r.action_dim = spec.action_dim as u32;
        r.scalar_count = spec.scalars.len() as u32;
        let answer = conn.control_round_trip(&r)?;
        let uncalibrated = answer.flags & control_flags::UNCALIBRATED != 0;
        let mut uncalibrated_reason = if uncalibrated { uncalibrated_reason(&answer.message) } else { None };
        if uncalibrated_reason.is_some() {
            // BEGIN's message holds 128 bytes, often less than the reason (it names the file):
            // the detailed status has it whole. Rare (a rejected file), so worth a round trip.
            let detail = crate::status::query_status_detail(conn.names().prefix(), conn.options.timeout);
            if let Some(whole) = detail.ok().and_then(|d| d.rejected.into_iter().find(|r| r.task == spec.task)) {
                uncalibrated_reason = Some(whole.reason);
            }
        }
        if let Some(reason) = &uncalibrated_reason {
            tracing::warn!(
                episode = format!("{:016x}", answer.episode_id),
                task = spec.task,
                reason,
                "episode begun UNCALIBRATED (scores only, never an alarm): the task's calibration file is rejected"
            );
        }
        Ok(Episode {
            conn,
            id: answer.episode_id,
            spec,
            next_query: 0,
            uncalibrated,
            uncalibrated_reason,
            in_flight: Mutex::new(None),
            ended: false,
        })
    }

    /// The daemon's id of this episode.
    pub fn id(&self) -> u64 {
        self.id
    }

    /// The spec it was begun with.
    pub fn spec(&self) -> &EpisodeSpec {
        &self.spec
    }

    /// The index the next check will carry.
    pub fn next_query(&self) -> u64 {
        self.next_query
    }

    /// Whether the daemon has no calibration for the task (scores, never alarms).
    pub fn uncalibrated(&self) -> bool {
        self.uncalibrated
    }

    /// Why the task is uncalibrated although a calibration file names it: the daemon's reason
    /// for rejecting that file (also logged as a warning at begin). BEGIN's `uncalibrated:
    /// <reason>` says there is one; its 128 bytes often cut the reason short, so the client
    /// reads it whole from the detailed status (falling back to the cut one if that fails).
    /// `None` when the task is calibrated or simply has no calibration file.
    pub fn uncalibrated_reason(&self) -> Option<&str> {
        self.uncalibrated_reason.as_deref()
    }

    /// Whether a submitted query's verdict awaits collection ([`Episode::verdict`]).
    pub fn has_pending(&self) -> bool {
        self.in_flight.lock().unwrap_or_else(|p| p.into_inner()).is_some()
    }

    /// The submitted query, if any (no locking: `&mut self` is exclusive).
    fn in_flight(&mut self) -> &mut Option<InFlight> {
        self.in_flight.get_mut().unwrap_or_else(|p| p.into_inner())
    }

    fn layout(&self, executed: bool) -> CheckLayout {
        let s = &self.spec;
        CheckLayout::new(s.batch, s.horizon, s.action_dim, executed, s.scalars.len())
    }

    /// Loans the next check's request buffer from shared memory (with room for the executed
    /// chunk if `executed`).
    pub fn loan(&self, executed: bool) -> Result<CheckBuffer, ClientError> {
        if self.ended {
            return Err(ClientError::EpisodeEnded(self.id));
        }
        let layout = self.layout(executed);
        let mut request =
            self.conn.check.loan_slice(layout.total()).map_err(ClientError::ipc("loaning a check buffer"))?;
        let s = &self.spec;
        *request.user_header_mut() = CheckHeader {
            episode_id: self.id,
            query_index: self.next_query,
            protocol_version: PROTOCOL_VERSION,
            batch: s.batch as u32,
            horizon: s.horizon as u32,
            action_dim: s.action_dim as u32,
            flags: if executed { check_flags::HAS_EXECUTED } else { 0 },
            scalar_count: s.scalars.len() as u32,
        };
        Ok(CheckBuffer { request, layout, episode_id: self.id })
    }

    /// Sends a filled buffer and waits for the verdict (at most the connection's timeout).
    /// A verdict carrying an error code becomes [`ClientError::Rejected`].
    ///
    /// Retry-safe: when no verdict has come after half the timeout, the same query (same index,
    /// a copy of the same payload) is sent once more and the first answer of the two is taken;
    /// when the daemon let go of the request unanswered while it still runs, it is sent again
    /// (at most two resends in all, within the timeout). A request not needed any more is
    /// abandoned: its late answer is never read. The daemon never scores a query twice: it
    /// drops requests their client abandoned before it reached them and answers a resend of its
    /// last scored query with that query's verdict. After a timeout
    /// ([`ClientError::Unavailable`]) checking again is safe too: the next check carries the
    /// same index and gets the verdict of the query the daemon scored, or is scored itself.
    ///
    /// While a [submitted](Episode::submit) query's verdict is uncollected, `check` refuses
    /// with [`ClientError::InvalidInput`] (nothing sent): collect it with [`Episode::verdict`].
    pub fn check(&mut self, buffer: CheckBuffer) -> Result<Verdict, ClientError> {
        self.ensure_open()?;
        if self.in_flight().is_some() {
            return Err(ClientError::InvalidInput(format!(
                "query {} was submitted and its verdict is not collected: call verdict() before check()",
                self.next_query
            )));
        }
        let mut flight = self.send(buffer)?;
        let deadline = flight.deadline;
        let verdict = self.drive(&mut flight, deadline)?;
        verdict.ok_or_else(|| self.timed_out())
    }

    /// The error of a wait that reached its deadline without a verdict.
    fn timed_out(&self) -> ClientError {
        ClientError::Unavailable(format!("no answer to the check within {:?}", self.conn.options.timeout))
    }

    /// Asynchronous check: sends a filled buffer and returns as soon as the request is
    /// published, so the policy can execute its chunk while the daemon scores the query;
    /// collect the verdict with [`Episode::verdict`].
    ///
    /// If the previous submitted query's verdict was not collected yet, `submit` first waits
    /// for it (as [`Episode::verdict`] does) and returns it: `Ok(Some(previous))`; otherwise
    /// `Ok(None)`. If that previous verdict is an error, the error is returned and `buffer` is
    /// not sent (its loan is given back; the episode's next query is still the failed one).
    ///
    /// Same errors, loan rules and retry-safety as [`Episode::check`]: the resend at half the
    /// timeout and after a dropped request happen while the verdict is being waited for, all
    /// timed from this send; the daemon's answer waits in shared memory until collected.
    pub fn submit(&mut self, buffer: CheckBuffer) -> Result<Option<Verdict>, ClientError> {
        self.ensure_open()?;
        if buffer.episode_id != self.id {
            return Err(wrong_episode(buffer.episode_id, self.id));
        }
        let previous = match self.in_flight().is_some() {
            true => Some(self.verdict()?),
            false => None,
        };
        let flight = self.send(buffer)?;
        *self.in_flight() = Some(flight);
        Ok(previous)
    }

    /// The verdict of the [submitted](Episode::submit) query, waiting for it at most the
    /// connection's timeout counted from the submit ([`ClientError::Unavailable`] after it, as
    /// for [`Episode::check`]; submitting again then re-sends the same query index safely).
    /// A verdict carrying an error code becomes [`ClientError::Rejected`]. Without a submitted
    /// query: [`ClientError::InvalidInput`].
    pub fn verdict(&mut self) -> Result<Verdict, ClientError> {
        match self.collect(None)? {
            Some(verdict) => Ok(verdict),
            None => {
                *self.in_flight() = None; // the deadline passed: the query is given up, as by check
                Err(self.timed_out())
            }
        }
    }

    /// As [`Episode::verdict`], waiting at most `wait` (0: just look): `Ok(None)` when the
    /// verdict has not come by then; the query stays submitted, ask again later.
    pub fn verdict_within(&mut self, wait: Duration) -> Result<Option<Verdict>, ClientError> {
        self.collect(Some(wait))
    }

    /// Waits for the submitted query's verdict, until `wait` passes (if given) or its deadline.
    fn collect(&mut self, wait: Option<Duration>) -> Result<Option<Verdict>, ClientError> {
        self.ensure_open()?;
        let Some(mut flight) = self.in_flight().take() else {
            return Err(ClientError::InvalidInput("no query was submitted: call submit() before verdict()".into()));
        };
        let until = wait.map_or(flight.deadline, |w| (Instant::now() + w).min(flight.deadline));
        let answer = self.drive(&mut flight, until);
        if let Ok(None) = answer {
            *self.in_flight() = Some(flight); // not yet: still submitted
        }
        answer
    }

    /// Fails once the episode has ended.
    fn ensure_open(&self) -> Result<(), ClientError> {
        if self.ended { Err(ClientError::EpisodeEnded(self.id)) } else { Ok(()) }
    }

    /// Publishes `buffer` as the next query and wakes the daemon.
    fn send(&self, mut buffer: CheckBuffer) -> Result<InFlight, ClientError> {
        if buffer.episode_id != self.id {
            return Err(wrong_episode(buffer.episode_id, self.id));
        }
        let index = self.next_query;
        buffer.request.user_header_mut().query_index = index;
        let timeout = self.conn.options.timeout;
        let start = Instant::now();
        let pending = buffer.request.send().map_err(ClientError::ipc("sending a check"))?;
        self.conn.wake_daemon();
        Ok(InFlight {
            pending,
            resent: None,
            resends: 0,
            index,
            deadline: start + timeout,
            retry_at: Some(start + timeout / 2),
        })
    }

    /// Waits for the verdict of `flight` until `until` (at most its deadline), resending as
    /// [`Episode::check`] describes: `Ok(None)` when `until` came first (before the deadline);
    /// at the deadline, [`ClientError::Unavailable`]. A verdict advances the query index.
    fn drive(&mut self, flight: &mut InFlight, until: Instant) -> Result<Option<Verdict>, ClientError> {
        let timeout = self.conn.options.timeout;
        let until = until.min(flight.deadline);
        let verdict = loop {
            let wait_until = flight.retry_at.map_or(until, |t| t.min(until));
            match self.conn.wait_check_until(&flight.pending, flight.resent.as_ref(), wait_until)? {
                // Only this query's verdict counts (a response to anything else is discarded).
                Waited::Answer(v) if v.episode_id == self.id && v.query_index == flight.index => break v,
                Waited::Answer(_) => continue,
                Waited::NotYet => {
                    let now = Instant::now();
                    if now >= flight.deadline {
                        return Err(ClientError::Unavailable(format!("no answer to the check within {timeout:?}")));
                    }
                    if flight.retry_at.is_some_and(|t| now >= t) {
                        // Half the timeout without an answer: send the query once more and take
                        // the first answer of the two. If every request is loaned out, just keep
                        // waiting.
                        flight.retry_at = None;
                        if let Ok(again) = resend(&self.conn, &flight.pending) {
                            flight.resent = Some(again);
                            flight.resends += 1;
                            self.conn.wake_daemon();
                        }
                    } else if now >= until {
                        return Ok(None); // the caller's wait is over, the deadline is not
                    }
                }
                Waited::Dropped => {
                    // The daemon let go of the request(s) unanswered: if it still runs, send again.
                    self.conn.ensure_daemon_alive()?;
                    flight.retry_at = None;
                    let again =
                        if flight.resends < MAX_RESENDS { resend(&self.conn, &flight.pending).ok() } else { None };
                    let Some(again) = again else {
                        return Err(ClientError::Unavailable("sentineld dropped the check without answering".into()));
                    };
                    flight.pending = again;
                    flight.resent = None;
                    flight.resends += 1;
                    self.conn.wake_daemon();
                }
            }
        };
        // Dropping the flight abandons whichever request is still unanswered: its late answer
        // is never read.
        if verdict.error != 0 {
            return Err(ClientError::from_wire(verdict.error, &verdict.message));
        }
        self.next_query += 1;
        Ok(Some(verdict))
    }

    /// Convenience: copies `batch` (and `executed`, `scalars`) once into a loaned buffer and checks.
    pub fn check_slice(
        &mut self,
        batch: &[f32],
        executed: Option<&[f32]>,
        scalars: &[f32],
    ) -> Result<Verdict, ClientError> {
        let buffer = self.loan_filled(batch, executed, scalars)?;
        self.check(buffer)
    }

    /// Convenience: copies `batch` (and `executed`, `scalars`) once into a loaned buffer and
    /// [submits](Episode::submit) it.
    pub fn submit_slice(
        &mut self,
        batch: &[f32],
        executed: Option<&[f32]>,
        scalars: &[f32],
    ) -> Result<Option<Verdict>, ClientError> {
        let buffer = self.loan_filled(batch, executed, scalars)?;
        self.submit(buffer)
    }

    /// A loaned buffer holding copies of `batch`, `executed` and `scalars`, their lengths checked.
    fn loan_filled(
        &self,
        batch: &[f32],
        executed: Option<&[f32]>,
        scalars: &[f32],
    ) -> Result<CheckBuffer, ClientError> {
        let layout = self.layout(executed.is_some());
        if batch.len() != layout.batch_len {
            return Err(ClientError::InvalidInput(format!(
                "batch has {} floats, expected B x h x |A| = {} x {} x {} = {}",
                batch.len(),
                self.spec.batch,
                self.spec.horizon,
                self.spec.action_dim,
                layout.batch_len
            )));
        }
        if let Some(e) = executed
            && e.len() != layout.executed_len
        {
            return Err(ClientError::InvalidInput(format!(
                "executed chunk has {} floats, expected h x |A| = {}",
                e.len(),
                layout.executed_len
            )));
        }
        if scalars.len() != layout.scalar_len {
            return Err(ClientError::InvalidInput(format!(
                "got {} scalars, the episode was begun with {}",
                scalars.len(),
                layout.scalar_len
            )));
        }
        let mut buffer = self.loan(executed.is_some())?;
        buffer.batch_mut().copy_from_slice(batch);
        if let (Some(dst), Some(src)) = (buffer.executed_mut(), executed) {
            dst.copy_from_slice(src);
        }
        buffer.scalars_mut().copy_from_slice(scalars);
        Ok(buffer)
    }

    /// Publishes a camera frame `[height, width, channels]` u8 taken at control `step`
    /// (the daemon keeps the newest one per episode for the VLM monitor). Does not wait.
    pub fn frame(
        &self,
        step: u64,
        height: usize,
        width: usize,
        channels: usize,
        pixels: &[u8],
    ) -> Result<(), ClientError> {
        if self.ended {
            return Err(ClientError::EpisodeEnded(self.id));
        }
        let len = height * width * channels;
        if pixels.len() != len || len == 0 {
            return Err(ClientError::InvalidInput(format!(
                "frame has {} bytes, expected {height} x {width} x {channels} = {len} (> 0)",
                pixels.len()
            )));
        }
        let (Ok(h), Ok(w), Ok(c)) = (u32::try_from(height), u32::try_from(width), u32::try_from(channels)) else {
            return Err(ClientError::InvalidInput("frame dims must fit in 32 bits".into()));
        };
        let timestamp_ns = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0);
        self.conn.with_frames(len, |publisher| {
            let mut sample = publisher.loan_slice_uninit(len).map_err(ClientError::ipc("loaning a frame"))?;
            *sample.user_header_mut() = FrameHeader {
                episode_id: self.id,
                step,
                timestamp_ns,
                protocol_version: PROTOCOL_VERSION,
                height: h,
                width: w,
                channels: c,
            };
            sample.write_from_slice(pixels).send().map_err(ClientError::ipc("sending a frame"))?;
            Ok(())
        })?;
        self.conn.wake_daemon();
        Ok(())
    }

    /// Ends the episode with its success label (`None`: unknown). Further calls fail with
    /// [`ClientError::EpisodeEnded`]. A submitted query whose verdict was not collected is
    /// waited for first (at most the timeout; its verdict or error is discarded), so the
    /// daemon has scored it, and recorded it, before the episode ends.
    pub fn end(&mut self, success: Option<bool>) -> Result<(), ClientError> {
        self.ensure_open()?;
        if self.in_flight().is_some() {
            let _ = self.collect(None);
        }
        self.ended = true;
        let mut r = self.conn.request(op::END);
        r.episode_id = self.id;
        r.success = match success {
            Some(true) => success_label::SUCCESS,
            Some(false) => success_label::FAILURE,
            None => success_label::UNKNOWN,
        };
        self.conn.control_round_trip(&r).map(|_| ())
    }

    /// The VLM monitor's answers so far (each query's full chain of thought, parsed state and
    /// time), for display. Works while the episode is open and, for the daemon's
    /// `vlm.keep_ended` most recent episodes, after [`Episode::end`] (a query in flight at END
    /// still lands). `Rejected(bad_request)` when no VLM monitor watches the episode.
    pub fn vlm_answers(&self) -> Result<VlmAnswers, ClientError> {
        let reply = self.conn.vlm_answers(self.id)?;
        let record = reply.record.ok_or_else(|| ClientError::ProtocolMismatch("VLM reply without answers".into()))?;
        Ok(VlmAnswers { open: reply.open, record })
    }

    /// Whether [`Episode::end`] was called.
    pub fn is_ended(&self) -> bool {
        self.ended
    }
}

/// The error for a buffer loaned by another episode.
fn wrong_episode(loaned_for: u64, this: u64) -> ClientError {
    ClientError::InvalidInput(format!("buffer was loaned for episode {loaned_for:#x}, not {this:#x}"))
}

/// The reason in BEGIN's `uncalibrated: <reason>` message, if it carries one (a reason cut
/// inside a UTF-8 character at the field's end keeps its valid part).
fn uncalibrated_reason(message: &[u8]) -> Option<String> {
    let end = message.iter().position(|&b| b == 0).unwrap_or(message.len());
    let text = String::from_utf8_lossy(&message[..end]);
    let text = text.trim_end_matches(char::REPLACEMENT_CHARACTER).trim();
    let reason = text.strip_prefix("uncalibrated:").unwrap_or(text).trim();
    (!reason.is_empty()).then(|| reason.to_owned())
}

/// Sends the query of `pending` again: the same header and a copy of its payload, read back
/// from the request in shared memory.
fn resend(conn: &Connection, pending: &PendingCheck) -> Result<PendingCheck, ClientError> {
    let payload: &[f32] = pending.payload();
    let mut request =
        conn.check.loan_slice_uninit(payload.len()).map_err(ClientError::ipc("loaning a check to resend"))?;
    *request.user_header_mut() = *pending.user_header();
    request.write_from_slice(payload).send().map_err(ClientError::ipc("resending a check"))
}

impl Drop for Episode {
    fn drop(&mut self) {
        if !self.ended {
            // An episode dropped without end() is ended unlabelled; errors cannot surface here.
            let _ = self.end(None);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::uncalibrated_reason;

    fn field(text: &[u8]) -> [u8; sentinel_core::wire::MESSAGE_LEN] {
        let mut f = [0u8; sentinel_core::wire::MESSAGE_LEN];
        f[..text.len()].copy_from_slice(text);
        f
    }

    #[test]
    fn the_uncalibrated_reason_is_read_from_begins_message() {
        assert_eq!(uncalibrated_reason(&field(b"")), None);
        assert_eq!(uncalibrated_reason(&field(b"uncalibrated: ")), None);
        assert_eq!(uncalibrated_reason(&field(b"uncalibrated: a.toml: negative")).as_deref(), Some("a.toml: negative"));
        // Cut inside a two-byte character at the field's end: the valid part is kept.
        let mut cut = b"uncalibrated: caf".to_vec();
        cut.extend_from_slice(&"\u{e9}".as_bytes()[..1]);
        assert_eq!(uncalibrated_reason(&field(&cut)).as_deref(), Some("caf"));
        let full = [b'x'; sentinel_core::wire::MESSAGE_LEN];
        assert_eq!(uncalibrated_reason(&full).map(|r| r.len()), Some(sentinel_core::wire::MESSAGE_LEN));
    }
}
