//! The observation stream: the publisher of `<prefix>/events` ([`sentinel_core::wire::Event`],
//! `docs/wire.md`), configured by `[events]`. Publishing never blocks the event loop: the
//! service overflows safely (a subscriber whose queue is full loses its oldest event, a stopped
//! one only its own events), each event is loaned from the publisher's preallocated shared
//! memory and written in place (nothing allocated per event), and every event carries the next
//! sequence number, so a subscriber counts what it lost. A failure to publish is counted and
//! logged, never returned: observers cannot change what the daemon answers.

use std::time::{SystemTime, UNIX_EPOCH};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use sentinel_core::wire::{
    Event, ServiceNames, Verdict, encode_text, event_kind, reload_flags, success_label, verdict_flags,
};

use crate::config::EventsConfig;
use crate::episode_state::EpisodeState;

/// Samples the daemon loans at once (one event is written at a time).
const MAX_LOANED: usize = 1;

/// The daemon's publisher of `<prefix>/events` (or nothing, with `[events] enabled = false`
/// or when the service could not be set up, which is logged and leaves the daemon serving).
pub struct EventPublisher {
    publisher: Option<Publisher<ipc::Service, Event, ()>>,
    /// The sequence number of the last event published (attempted: a failed loan leaves a gap).
    sequence: u64,
    /// Events that could not be loaned or sent.
    failed: u64,
}

impl EventPublisher {
    /// Creates (or opens, when subscribers outlived a previous daemon) the service and the
    /// publisher with the configured bounds.
    pub fn create(node: &Node<ipc::Service>, names: &ServiceNames, config: &EventsConfig) -> EventPublisher {
        let publisher = if config.enabled {
            match open_publisher(node, &names.events(), config) {
                Ok(p) => Some(p),
                Err(e) => {
                    tracing::error!(
                        service = names.events(),
                        error = e,
                        "no event stream: the service cannot be set up"
                    );
                    None
                }
            }
        } else {
            None
        };
        EventPublisher { publisher, sequence: 0, failed: 0 }
    }

    /// Whether events are published.
    pub fn enabled(&self) -> bool {
        self.publisher.is_some()
    }

    /// The number of events that could not be published.
    pub fn failed(&self) -> u64 {
        self.failed
    }

    /// Publishes one event: loans a sample (reset to [`Event::default`]), lets `fill` write it
    /// in place, stamps the sequence number and time, sends. Never blocks, allocates nothing.
    pub fn publish(&mut self, fill: impl FnOnce(&mut Event)) {
        let Some(publisher) = self.publisher.as_ref() else { return };
        self.sequence += 1;
        let mut sample = match publisher.loan() {
            Ok(sample) => sample,
            Err(e) => {
                self.lost(&e);
                return;
            }
        };
        let event = sample.payload_mut();
        fill(event);
        event.sequence = self.sequence;
        event.unix_ns = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
        if let Err(e) = sample.send() {
            self.lost(&e);
        }
    }

    /// Connects subscribers that arrived since the last event and hands them the history
    /// (iceoryx2 otherwise does so only at the next publish: an observer of an idle daemon
    /// would see nothing). Called from housekeeping, every `service.tick_ms`.
    pub fn connect_new_subscribers(&self) {
        if let Some(publisher) = self.publisher.as_ref()
            && let Err(e) = publisher.update_connections()
        {
            tracing::debug!(error = ?e, "event subscribers not all connected");
        }
    }

    fn lost(&mut self, e: &dyn core::fmt::Debug) {
        self.failed += 1;
        // Logged at the first failure and then rarely, so a persistent fault cannot flood the log.
        if self.failed.is_power_of_two() {
            tracing::warn!(error = ?e, failed = self.failed, "an event could not be published");
        }
    }
}

fn open_publisher(
    node: &Node<ipc::Service>,
    name: &str,
    config: &EventsConfig,
) -> Result<Publisher<ipc::Service, Event, ()>, String> {
    let service_name = ServiceName::new(name).map_err(|e| format!("{e:?}"))?;
    let service = node
        .service_builder(&service_name)
        .publish_subscribe::<Event>()
        // One daemon publishes; a second slot lets a restarted daemon open the service while
        // the stale publisher of a crashed one is being cleaned up.
        .max_publishers(2)
        .max_subscribers(config.max_subscribers)
        .max_nodes(config.max_subscribers + 4)
        .subscriber_max_buffer_size(config.buffer)
        .subscriber_max_borrowed_samples(2)
        .history_size(config.history)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| format!("{e:?}"))?;
    service
        .publisher_builder()
        .max_loaned_samples(MAX_LOANED)
        // Never wait for a subscriber (safe overflow already replaces the oldest event).
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .map_err(|e| format!("{e:?}"))
}

/// BEGIN: the new episode's task, geometry and scalar names, with the BEGIN response's flags.
pub fn publish_begin(events: &mut EventPublisher, episode: &EpisodeState, scalar_names: &[u8], response_flags: u32) {
    events.publish(|e| {
        e.kind = event_kind::BEGIN;
        e.episode_id = episode.id;
        encode_text(&mut e.task, &episode.task);
        e.flags = response_flags;
        e.batch = episode.batch as u32;
        e.horizon = episode.geometry.horizon() as u32;
        e.exec_horizon = episode.geometry.exec() as u32;
        e.action_dim = episode.geometry.action_dim() as u32;
        e.scalar_count = episode.scalar_count as u32;
        // The request's NUL-padded field, copied as it came (the daemon validated it at BEGIN).
        let n = scalar_names.len().min(e.text.len());
        e.text[..n].copy_from_slice(&scalar_names[..n]);
    });
}

/// CHECK: the verdict as answered (`task` empty when the episode is not open).
pub fn publish_check(events: &mut EventPublisher, episode_id: u64, task: &str, verdict: &Verdict) {
    events.publish(|e| {
        e.kind = event_kind::CHECK;
        e.episode_id = episode_id;
        encode_text(&mut e.task, task);
        e.copy_verdict(verdict);
        if verdict.error != 0 {
            let n = verdict.message.len().min(e.text.len());
            e.text[..n].copy_from_slice(&verdict.message[..n]);
        }
    });
}

/// END: the label, whether aborted and why, and the last verdict's scores and alarm bits.
pub fn publish_end(
    events: &mut EventPublisher,
    episode: &EpisodeState,
    success: Option<bool>,
    aborted: bool,
    why: &str,
) {
    events.publish(|e| {
        e.kind = event_kind::END;
        e.episode_id = episode.id;
        encode_text(&mut e.task, &episode.task);
        if episode.next_query > 0 {
            e.copy_verdict(episode.last_verdict());
            e.compute_us = 0.0;
        }
        e.query_index = episode.next_query;
        e.success = match success {
            Some(true) => success_label::SUCCESS,
            Some(false) => success_label::FAILURE,
            None => success_label::UNKNOWN,
        };
        e.aborted = aborted as u32;
        encode_text(&mut e.text, why);
    });
}

/// VLM_ANSWER: the monitor's state after its latest answer, seen at check `query_index`.
pub fn publish_vlm_answer(
    events: &mut EventPublisher,
    episode: &EpisodeState,
    query_index: u64,
    answer: &crate::vlm_link::VlmAnswerNote,
) {
    events.publish(|e| {
        e.kind = event_kind::VLM_ANSWER;
        e.episode_id = episode.id;
        encode_text(&mut e.task, &episode.task);
        e.query_index = query_index;
        e.vlm_status = answer.state;
        e.vlm_answer_unix_ns = answer.answered_unix_ns;
        if answer.alarm {
            e.flags = verdict_flags::VLM | verdict_flags::VLM_ALARM;
        } else {
            e.flags = verdict_flags::VLM;
        }
        encode_text(&mut e.text, &answer.text);
    });
}

/// RELOAD: what is in force after a calibration reload.
pub fn publish_reload(events: &mut EventPublisher, report: &crate::catalog::ReloadReport, forced: bool) {
    events.publish(|e| {
        e.kind = event_kind::RELOAD;
        e.calibrated_tasks = report.calibrated.min(u32::MAX as usize) as u32;
        e.rejected_files = report.rejected.min(u32::MAX as usize) as u32;
        e.flags =
            if forced { reload_flags::FORCED } else { 0 } | if report.changed { reload_flags::CHANGED } else { 0 };
        if let Some(why) = &report.folder_error {
            encode_text(&mut e.text, why);
        }
    });
}
