//! `sentinel status`: one STATUS round trip without registering as a client.

use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use sentinel_core::wire::{ControlRequest, ControlResponse, ServiceNames, op};

use crate::ClientError;
use crate::connection::Ipc;

/// The daemon's counters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DaemonStatus {
    /// The daemon's process id.
    pub pid: u32,
    /// Seconds since start.
    pub uptime_s: f64,
    /// Registered clients.
    pub clients: u32,
    /// Open episodes.
    pub open_episodes: u32,
    /// Episodes begun since start.
    pub episodes_begun: u64,
    /// Checks answered since start.
    pub checks_served: u64,
    /// Compute-time percentiles of the recent checks in microseconds: p50, p99, p99.9, max
    /// (NaN before the first check).
    pub compute_us: [f64; 4],
    /// How many recent checks the percentiles cover.
    pub compute_samples: u32,
}

impl From<&ControlResponse> for DaemonStatus {
    fn from(r: &ControlResponse) -> Self {
        Self {
            pid: r.daemon_pid,
            uptime_s: r.uptime_s,
            clients: r.clients,
            open_episodes: r.open_episodes,
            episodes_begun: r.episodes_begun,
            checks_served: r.checks_served,
            compute_us: [r.compute_us_p50, r.compute_us_p99, r.compute_us_p999, r.compute_us_max],
            compute_samples: r.compute_samples,
        }
    }
}

/// Asks the daemon serving `prefix` for its status, waiting at most `timeout`.
pub fn query_status(prefix: &str, timeout: Duration) -> Result<DaemonStatus, ClientError> {
    let names = ServiceNames::new(prefix).map_err(|e| ClientError::InvalidInput(e.to_string()))?;
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(ClientError::ipc("node creation"))?;
    let name = |n: String| ServiceName::new(&n).map_err(|e| ClientError::InvalidInput(format!("{n:?}: {e:?}")));
    let service = node
        .service_builder(&name(names.control())?)
        .request_response::<ControlRequest, ControlResponse>()
        .open()
        .map_err(|e| ClientError::Unavailable(format!("no sentineld serves prefix {prefix:?} ({e:?})")))?;
    if service.dynamic_config().number_of_servers() == 0 {
        return Err(ClientError::Unavailable(format!("no sentineld serves prefix {prefix:?}")));
    }
    let client = service.client_builder().create().map_err(ClientError::ipc("control client"))?;
    let wake = node
        .service_builder(&name(names.daemon_wake())?)
        .event()
        .open()
        .map_err(|e| ClientError::Unavailable(format!("opening {}: {e:?}", names.daemon_wake())))?
        .notifier_builder()
        .create()
        .map_err(ClientError::ipc("daemon notifier"))?;
    let request = ControlRequest { op: op::STATUS, pid: std::process::id(), ..ControlRequest::default() };
    let pending = client.send_copy(request).map_err(ClientError::ipc("sending the status request"))?;
    let _ = wake.notify();
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(answer) = pending.receive().map_err(ClientError::ipc("receiving the status"))? {
            let answer = crate::connection::check_control_answer(*answer.payload())?;
            return Ok(DaemonStatus::from(&answer));
        }
        if Instant::now() >= deadline {
            return Err(ClientError::Unavailable(format!("no status answer within {timeout:?}")));
        }
        // Status is rare and not latency-critical: poll instead of owning a wake-up service.
        std::thread::sleep(Duration::from_millis(1));
    }
}
