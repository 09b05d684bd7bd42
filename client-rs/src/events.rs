//! A subscriber of the daemon's observation stream `<prefix>/events` (`docs/wire.md`, "The
//! event stream"): the one `sentinel top` and the Python `sentinel.EventStream` both use.
//! Receiving never blocks and never slows the daemon; events lost to a full queue show as a
//! gap in [`Event::sequence`], counted by [`EventSubscriber::lost`].

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use sentinel_core::wire::{Event, ServiceNames};

use crate::ClientError;
use crate::connection::{Ipc, iceoryx2_config};

/// A subscriber of `<prefix>/events` with its own node (`Send + Sync`: `ipc_threadsafe` ports;
/// the node installs no signal handlers).
pub struct EventSubscriber {
    _node: Node<Ipc>,
    subscriber: Subscriber<Ipc, Event, ()>,
    service: String,
    last_sequence: u64,
    lost: u64,
}

impl EventSubscriber {
    /// Opens the daemon's event service. [`ClientError::Unavailable`] when there is none: the
    /// daemon is not running with this prefix, or runs with `[events] enabled = false`.
    pub fn open(prefix: &str) -> Result<EventSubscriber, ClientError> {
        let names = ServiceNames::new(prefix).map_err(|e| ClientError::InvalidInput(e.to_string()))?;
        let config = iceoryx2_config()?;
        let node = NodeBuilder::new()
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .map_err(ClientError::ipc("node creation"))?;
        let service = names.events();
        let name = ServiceName::new(&service).map_err(|e| ClientError::InvalidInput(format!("{service}: {e:?}")))?;
        let opened = node.service_builder(&name).publish_subscribe::<Event>().open().map_err(|e| {
            ClientError::Unavailable(format!(
                "cannot open {service} ({e:?}): is sentineld running with this prefix and [events] enabled?"
            ))
        })?;
        let subscriber = opened.subscriber_builder().create().map_err(ClientError::ipc("events subscriber"))?;
        Ok(EventSubscriber { _node: node, subscriber, service, last_sequence: 0, lost: 0 })
    }

    /// The next waiting event (a copy, 1080 bytes), or `None` when none is waiting. Never blocks.
    pub fn receive(&mut self) -> Result<Option<Event>, ClientError> {
        let Some(sample) = self.subscriber.receive().map_err(ClientError::ipc("receiving events"))? else {
            return Ok(None);
        };
        let event = *sample.payload();
        // The first event seen (the history a new subscriber is handed starts wherever the
        // daemon's bounded history does) counts no loss; a daemon restart restarts at 1.
        if self.last_sequence != 0 && event.sequence > self.last_sequence + 1 {
            self.lost += event.sequence - self.last_sequence - 1;
        }
        self.last_sequence = event.sequence;
        Ok(Some(event))
    }

    /// Events lost since this subscriber opened (gaps in the sequence numbers it saw).
    pub fn lost(&self) -> u64 {
        self.lost
    }

    /// The sequence number of the last event received (0 before the first).
    pub fn last_sequence(&self) -> u64 {
        self.last_sequence
    }

    /// The service's name, `<prefix>/events`.
    pub fn service(&self) -> &str {
        &self.service
    }
}
