//! The check path: a check is validated (protocol, flags, limits, owner, order, values),
//! scored, answered, and its request kept as the episode's previous batch; frames go to the
//! episode's recording and VLM monitor. Allocates nothing of its own per check
//! (`daemon/tests/no_alloc.rs`); a refusal's message is the only allocation, on refusal.

use std::time::Instant;

use iceoryx2::identifiers::UniqueClientId;
use sentinel_core::wire::{CheckHeader, CheckLayout, ErrorCode, PROTOCOL_VERSION, Verdict, check_flags, encode_text};

use super::{Daemon, episode_gone};
use crate::config::LimitsConfig;
use crate::episode_state::{Accepted, CheckRequest, EpisodeState, first_bad_value};
use crate::ports::Ports;
use crate::refusal::Refusal;

/// The refusal of a payload whose value `i` is NaN, infinite or above 1e15, naming where it is.
fn non_finite(payload: &[f32], i: usize, layout: &CheckLayout, chunk: usize, a: usize) -> Refusal {
    let place = if i < layout.batch_len {
        format!("sample {}, step {}, dim {}", i / chunk, (i % chunk) / a, i % a)
    } else if i < layout.batch_len + layout.executed_len {
        let j = i - layout.batch_len;
        format!("executed chunk step {}, dim {}", j / a, j % a)
    } else {
        format!("scalar {}", i - layout.batch_len - layout.executed_len)
    };
    Refusal::new(ErrorCode::NonFinite, non_finite_message(payload[i], &place))
}

/// The words of a [`non_finite`] refusal: what the value is and what is accepted.
fn non_finite_message(value: f32, place: &str) -> String {
    if value.is_finite() {
        format!("{value:e} at {place}: its magnitude is above the limit, 1e15")
    } else {
        format!("{value} at {place}: values must be finite (and at most 1e15 in magnitude)")
    }
}

/// What a check's header must pass before its episode is asked: the protocol version, known
/// flags, and the per-dimension limits (a check claiming a shape over the limits is refused as
/// such whether or not its episode exists: `docs/wire.md`, limit_exceeded).
fn check_header(header: &CheckHeader, limits: &LimitsConfig) -> Result<(), Refusal> {
    Refusal::check_protocol(header.protocol_version)?;
    let unknown_flags = header.flags & !check_flags::HAS_EXECUTED;
    if unknown_flags != 0 {
        return Err(Refusal::bad_request(format!(
            "unknown CheckHeader flag bits {unknown_flags:#x} (known: 1 = HAS_EXECUTED)"
        )));
    }
    let (b, h, a, s) =
        (header.batch as usize, header.horizon as usize, header.action_dim as usize, header.scalar_count as usize);
    Refusal::check_limits(limits, b, h, a, s)
}

/// Checks a check against its open episode (owner, shape, order, values) and scores it
/// (`Fresh`), or answers a resend of the last scored query with its verdict (`Resend`).
fn score_check(
    episode: &mut EpisodeState,
    ports: &Ports,
    header: &CheckHeader,
    payload: &[f32],
    origin: UniqueClientId,
    verdict: &mut Verdict,
) -> Result<Accepted, Refusal> {
    if episode.check_origin != Some(origin) {
        // A check port not seen on this episode yet: it must belong to the owner's node
        // (an episode begun by an unidentified node is bound to its first check port).
        let owned = match episode.client {
            0 => episode.check_origin.is_none(),
            owner => ports.check_sender(origin) == Some(owner),
        };
        if !owned {
            return Err(Refusal::new(
                ErrorCode::NotOwner,
                format!("episode {:016x} belongs to the client that began it", header.episode_id),
            ));
        }
        episode.check_origin = Some(origin);
    }
    episode.last_activity = Instant::now();
    let layout = match episode.accept(header, payload.len())? {
        Accepted::Fresh(layout) => layout,
        Accepted::Resend => {
            *verdict = *episode.last_verdict();
            return Ok(Accepted::Resend);
        }
    };
    if let Some(i) = first_bad_value(payload) {
        let (chunk, a) = (episode.geometry.chunk_len(), episode.geometry.action_dim());
        return Err(non_finite(payload, i, &layout, chunk, a));
    }
    episode.score(&layout, payload, verdict)?;
    if let Some(vlm) = &episode.vlm {
        vlm.on_check(header.query_index, verdict);
    }
    Ok(Accepted::Fresh(layout))
}

impl Daemon {
    /// Serves one check: scores it (or answers a resend, or refuses it), answers, keeps the
    /// request as the previous batch, wakes the owner. The episode is looked up once.
    pub(super) fn handle_check(&mut self, active: CheckRequest) {
        let start = Instant::now();
        if !active.is_connected() {
            // Its client gave up on it (timed out and resent, or left): not scored, so that the
            // resend is, and nobody is answered.
            self.checks_abandoned += 1;
            self.metrics.check_abandoned();
            tracing::debug!(abandoned = self.checks_abandoned, "check abandoned by its client, dropped unserved");
            return;
        }
        let header = *active.user_header();
        let mut verdict =
            Verdict { episode_id: header.episode_id, query_index: header.query_index, ..Verdict::default() };
        let mut episode = self.episodes.get_mut(&header.episode_id);
        let result = check_header(&header, &self.config.limits).and_then(|()| match episode.as_deref_mut() {
            Some(episode) => {
                score_check(episode, &self.ports, &header, active.payload(), active.origin(), &mut verdict)
            }
            None => Err(episode_gone(self.instance, self.next_counter, header.episode_id)),
        });
        // A resend is answered with the verdict as first sent (flags, compute time included).
        let resend = matches!(result, Ok(Accepted::Resend));
        let fresh = matches!(result, Ok(Accepted::Fresh(_)));
        if resend {
            tracing::debug!(query = header.query_index, "check resent: answered with the verdict first sent");
        }
        if fresh
            && let Some(recording) = episode.as_ref().and_then(|e| e.recording.as_ref())
            && recording.failed()
        {
            verdict.flags |= sentinel_core::wire::verdict_flags::RECORDING_FAILED;
        }
        if !resend {
            verdict.compute_us = start.elapsed().as_secs_f64() * 1e6;
        }
        if let Err(refusal) = &result {
            verdict.error = refusal.wire_code();
            encode_text(&mut verdict.message, &refusal.message);
        }
        self.checks_served += 1;
        match episode.as_deref_mut() {
            Some(episode) => episode.record.answered(&verdict, fresh),
            None => self.metrics.check_without_episode(&verdict),
        }
        if !resend {
            self.history.record(verdict.compute_us);
        }
        if let Err(e) = active.send_copy(verdict) {
            tracing::warn!(error = ?e, "cannot answer a check");
        }
        // Only the episode's owner is woken: a check naming no open episode, or sent by another
        // client, is answered on its request, which its sender polls.
        let not_owner = matches!(&result, Err(r) if r.code == ErrorCode::NotOwner);
        if let Some(episode) = episode.as_deref_mut().filter(|_| !not_owner) {
            let client_id = episode.client;
            if fresh {
                episode.remember_verdict(&verdict);
                let limit = self.config.service.held_requests_per_client;
                let client = self.clients.get_mut(&client_id);
                let held = client.as_ref().map_or(0, |c| c.held);
                let hold = episode.holds_request() || held < limit;
                let (was, now) = episode.keep_previous(active, hold);
                if let Some(c) = client {
                    c.held = c.held + now as usize - was as usize;
                }
                // What the next query needs from this batch alone is precomputed when the loop
                // has nothing else to serve (`Daemon::prepare_one`).
                if self.config.compute.precompute && !episode.prepare_queued {
                    episode.prepare_queued = true;
                    self.awaiting_prepare.push_back(header.episode_id);
                }
            } else {
                drop(active); // released before the wake-up, so the client can loan it again
            }
            // Through the field, not `notify_client`: `episode` still borrows `self.episodes`.
            if let Some(n) = self.clients.get(&client_id).and_then(|c| c.notifier.as_ref()) {
                let _ = n.notify();
            }
        }
        // The observation stream, after the answer and the wake-up, so the client never waits for it.
        if !resend {
            let task = episode.as_deref().map_or("", |e| e.task.as_str());
            crate::events::publish_check(&mut self.events, header.episode_id, task, &verdict);
        }
        if fresh
            && let Some(episode) = episode.as_deref()
            && let Some(answer) = episode.vlm.as_ref().and_then(|link| link.new_answer(&verdict))
        {
            crate::events::publish_vlm_answer(&mut self.events, episode, header.query_index, &answer);
        }
        tracing::trace!(
            compute_us = verdict.compute_us,
            total_us = start.elapsed().as_secs_f64() * 1e6,
            "check served"
        );
    }

    /// Receives every waiting frame: each goes to its episode's recording and VLM monitor, or
    /// is refused (counted) when it names no open episode or does not fit the limits.
    pub(super) fn drain_frames(&mut self) -> usize {
        let mut n = 0;
        loop {
            let sample = match self.ports.frames.receive() {
                Ok(Some(sample)) => sample,
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = ?e, "cannot receive frames");
                    break;
                }
            };
            n += 1;
            let header = *sample.user_header();
            let pixels: &[u8] = sample.payload();
            let ok = header.protocol_version == PROTOCOL_VERSION
                && header.payload_len() == pixels.len()
                && !pixels.is_empty()
                && pixels.len() <= self.config.limits.max_frame_bytes;
            tracing::trace!(step = header.step, len = pixels.len(), "frame received");
            match self.episodes.get_mut(&header.episode_id) {
                Some(episode) if ok => episode.store_frame(&header, pixels),
                _ => {
                    self.frames_refused += 1;
                    tracing::debug!(
                        episode = format!("{:016x}", header.episode_id),
                        len = pixels.len(),
                        "frame refused"
                    );
                }
            }
        }
        n
    }
}

#[cfg(test)]
mod wording_tests {
    use super::non_finite_message;

    #[test]
    fn a_bad_value_is_said_in_words() {
        assert_eq!(
            non_finite_message(f32::NAN, "sample 3, step 2, dim 1"),
            "NaN at sample 3, step 2, dim 1: values must be finite (and at most 1e15 in magnitude)"
        );
        assert_eq!(
            non_finite_message(f32::NEG_INFINITY, "scalar 0"),
            "-inf at scalar 0: values must be finite (and at most 1e15 in magnitude)"
        );
        assert_eq!(
            non_finite_message(-3e16, "executed chunk step 0, dim 1"),
            "-3e16 at executed chunk step 0, dim 1: its magnitude is above the limit, 1e15"
        );
    }
}
