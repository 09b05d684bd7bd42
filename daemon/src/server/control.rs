//! Control messages: HELLO, BEGIN (its steps in [`super::begin`]), END, STATUS and BYE on the
//! control service, and `VLM_ANSWERS` / `STATUS_DETAIL` on the vlm service. Each request is
//! answered with the daemon's status and, when refused, the [`Refusal`]'s code and message.

use std::time::Instant;

use iceoryx2::identifiers::UniqueClientId;
use sentinel_core::wire::{
    ControlRequest, ControlResponse, ErrorCode, PROTOCOL_VERSION, control_flags, encode_text, error_code, op,
    success_label,
};

use super::{ClientState, ControlRequestIn, Daemon, VlmRequestIn, unix_nanos};
use crate::refusal::Refusal;
use crate::vlm_link::VlmHub;

impl Daemon {
    /// Serves one control request and answers it.
    pub(super) fn handle_control(&mut self, active: ControlRequestIn) {
        let mut request = *active.payload();
        let mut response = ControlResponse { op: request.op, ..ControlResponse::default() };
        let result = self.control(&mut request, active.origin(), &mut response);
        if result.is_ok()
            && request.op == op::BEGIN
            && let Some(episode) = self.episodes.get(&response.episode_id)
        {
            crate::events::publish_begin(&mut self.events, episode, &request.scalar_names, response.flags);
        }
        self.fill_status(&mut response, request.op == op::STATUS);
        self.metrics.set_counts(self.clients.len(), self.episodes.len());
        if let Err(refusal) = result {
            tracing::debug!(
                op = request.op,
                code = refusal.wire_code(),
                message = refusal.message,
                "control request refused"
            );
            response.error = refusal.wire_code();
            encode_text(&mut response.message, &refusal.message);
        }
        if let Err(e) = active.send_copy(response) {
            tracing::warn!(error = ?e, "cannot answer a control request");
        }
        drop(active);
        self.notify_client(request.node_id());
    }

    /// Checks a control request (protocol, sender, flags) and runs its op.
    fn control(
        &mut self,
        request: &mut ControlRequest,
        origin: UniqueClientId,
        response: &mut ControlResponse,
    ) -> Result<(), Refusal> {
        let identified = self.identify(request, origin);
        Refusal::check_protocol(request.protocol_version)?;
        identified?;
        let unknown_flags = request.flags & !control_flags::WANTS_WAKE;
        if unknown_flags != 0 {
            return Err(Refusal::bad_request(format!(
                "unknown ControlRequest flag bits {unknown_flags:#x} (known: 1 = WANTS_WAKE)"
            )));
        }
        match request.op {
            op::HELLO => self.hello(request),
            op::BEGIN => self.begin(request, response),
            op::END => self.end(request, response),
            op::STATUS => Ok(()),
            op::BYE => self.bye(request),
            other => Err(Refusal::bad_request(format!("unknown op {other}"))),
        }
    }

    fn fill_status(&self, r: &mut ControlResponse, percentiles: bool) {
        let id = self.daemon_node_id();
        r.daemon_node_id_lo = id as u64;
        r.daemon_node_id_hi = (id >> 64) as u64;
        r.checks_served = self.checks_served;
        r.episodes_begun = self.episodes_begun;
        r.uptime_s = self.started.elapsed().as_secs_f64();
        r.clients = self.clients.len() as u32;
        r.open_episodes = self.episodes.len() as u32;
        r.daemon_pid = std::process::id();
        let l = &self.config.limits;
        r.max_batch = l.max_batch as u32;
        r.max_action_dim = l.max_action_dim as u32;
        r.max_horizon = l.max_horizon as u32;
        r.max_scalars = l.max_scalars as u32;
        if percentiles {
            [r.compute_us_p50, r.compute_us_p99, r.compute_us_p999, r.compute_us_max] = self.history.percentiles();
            r.compute_samples = self.history.len() as u32;
        }
    }

    /// Sets the request's node id to its sender's real one: the node of the control client port
    /// it came from (`node_id` 0 means "not stated"). Claiming another node's id is refused.
    /// When iceoryx2 cannot tell (the port just went away), the stated id stays.
    fn identify(&self, request: &mut ControlRequest, origin: UniqueClientId) -> Result<(), Refusal> {
        let Some(real) = self.ports.control_sender(origin) else { return Ok(()) };
        let stated = request.node_id();
        if stated != 0 && stated != real {
            return Err(Refusal::bad_request(format!("node_id {stated:032x} is not the sender's node id {real:032x}")));
        }
        request.set_node_id(real);
        Ok(())
    }

    fn hello(&mut self, r: &ControlRequest) -> Result<(), Refusal> {
        let id = r.node_id();
        if !self.clients.contains_key(&id) && self.clients.len() >= self.config.service.max_clients {
            return Err(self.clients_full());
        }
        let notifier = if r.flags & control_flags::WANTS_WAKE != 0 && id != 0 {
            let n = self.ports.client_notifier(id);
            if n.is_none() {
                tracing::warn!(pid = r.pid, "client asked for wake-ups but its wake-up service cannot be opened");
            }
            n
        } else {
            None
        };
        let held = self.clients.get(&id).map_or(0, |c| c.held);
        self.clients.insert(id, ClientState { pid: r.pid, notifier, held, registered: Instant::now() });
        tracing::info!(pid = r.pid, clients = self.clients.len(), "client connected");
        Ok(())
    }

    /// `capacity`: `service.max_clients` are connected.
    pub(super) fn clients_full(&self) -> Refusal {
        Refusal::new(ErrorCode::Capacity, format!("{} clients connected", self.clients.len()))
    }

    fn end(&mut self, r: &ControlRequest, response: &mut ControlResponse) -> Result<(), Refusal> {
        // Frames published before the END belong to the episode.
        self.drain_frames();
        let Some(episode) = self.episodes.get(&r.episode_id) else {
            return Err(self.episode_gone(r.episode_id));
        };
        if episode.client != 0 && episode.client != r.node_id() {
            return Err(Refusal::new(
                ErrorCode::NotOwner,
                format!("episode {:016x} belongs to the client that began it", r.episode_id),
            ));
        }
        let success = match r.success {
            success_label::SUCCESS => Some(true),
            success_label::FAILURE => Some(false),
            success_label::UNKNOWN => None,
            other => return Err(Refusal::bad_request(format!("success label {other} is not 0, 1 or 2"))),
        };
        self.finalise(r.episode_id, success, false, "ended by client");
        response.episode_id = r.episode_id;
        Ok(())
    }

    fn bye(&mut self, r: &ControlRequest) -> Result<(), Refusal> {
        let id = r.node_id();
        self.abort_client_episodes(id, "client left without ending it");
        if let Some(c) = self.clients.remove(&id) {
            tracing::info!(pid = c.pid, clients = self.clients.len(), "client disconnected");
        }
        Ok(())
    }

    /// The JSON answer to `STATUS_DETAIL` (`docs/wire.md`): version, uptime, counters, limits,
    /// calibrations in force and rejected, alarm counts, recording and VLM state. Holds no
    /// secret (the VLM key is never part of the daemon's state that is shown).
    fn status_detail(&self) -> serde_json::Value {
        let finite = |v: f64| if v.is_finite() { serde_json::json!(v) } else { serde_json::Value::Null };
        let [p50, p99, p999, max] = self.history.percentiles();
        let l = &self.config.limits;
        let uptime = self.started.elapsed().as_secs_f64();
        serde_json::json!({
            "error": 0,
            "message": "",
            "version": env!("CARGO_PKG_VERSION"),
            "protocol_version": PROTOCOL_VERSION,
            "prefix": self.ports.names().prefix(),
            "pid": std::process::id(),
            "uptime_s": uptime,
            "started_unix_s": (unix_nanos() as f64 / 1e9) - uptime,
            "clients": self.clients.len(),
            "open_episodes": self.episodes.len(),
            "episodes_begun": self.episodes_begun,
            "checks_served": self.checks_served,
            "frames_refused": self.frames_refused,
            "compute_us": {"p50": finite(p50), "p99": finite(p99), "p999": finite(p999), "max": finite(max),
                           "samples": self.history.len()},
            "limits": {"max_batch": l.max_batch, "max_horizon": l.max_horizon, "max_action_dim": l.max_action_dim,
                       "max_scalars": l.max_scalars, "max_frame_bytes": l.max_frame_bytes},
            "calibration": self.catalog.status_json(),
            "alarms": self.alarms.to_json(),
            "recording": self.recorder.as_ref().map(|r| serde_json::to_value(r.stats()).unwrap_or_default()),
            "vlm": self.vlm.as_ref().map(VlmHub::status_json),
        })
    }

    /// A request on the vlm service: the VLM answers of an episode (open, or recently ended),
    /// or `STATUS_DETAIL`.
    pub(super) fn handle_vlm(&mut self, active: VlmRequestIn) {
        let request = *active.payload();
        let body = self.vlm_body(&request);
        match active.loan_slice_uninit(body.len()) {
            Ok(slice) => {
                if let Err(e) = slice.write_from_slice(&body).send() {
                    tracing::warn!(error = ?e, "cannot answer a VLM answers request");
                }
            }
            Err(e) => tracing::warn!(error = ?e, len = body.len(), "cannot loan the VLM answers response"),
        }
        self.notify_client(request.node_id());
    }

    /// The JSON body answering a vlm-service request.
    fn vlm_body(&self, request: &ControlRequest) -> Vec<u8> {
        let id = request.episode_id;
        let reply = |found| crate::vlm_link::reply(id, found);
        if let Err(refusal) = Refusal::check_protocol(request.protocol_version) {
            return reply(Err(refusal));
        }
        if request.op == op::STATUS_DETAIL {
            return serde_json::to_vec(&self.status_detail()).unwrap_or_else(|e| {
                format!(r#"{{"error":{},"message":"cannot encode the status: {e}"}}"#, error_code::INTERNAL)
                    .into_bytes()
            });
        }
        if request.op != op::VLM_ANSWERS {
            return reply(Err(Refusal::bad_request(format!("op {} on the vlm service (expected 6 or 7)", request.op))));
        }
        match (&self.vlm, self.episodes.get(&id)) {
            (None, _) => reply(Err(Refusal::bad_request("this sentineld runs no VLM monitor (vlm.config)"))),
            (Some(_), Some(episode)) => match &episode.vlm {
                Some(link) => reply(Ok((&episode.task, &link.episode, true))),
                None => reply(Err(Refusal::bad_request(format!("the VLM monitor does not watch episode {id:016x}")))),
            },
            (Some(hub), None) => match hub.ended_episode(id) {
                Some((task, ended)) => reply(Ok((task, ended, false))),
                None => reply(Err(self.episode_gone(id))),
            },
        }
    }
}
