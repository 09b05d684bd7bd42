//! Rust client of `sentineld`, the Sentinel failure-monitor daemon.
//!
//! ```no_run
//! use sentinel_client::{ConnectOptions, EpisodeSpec, Monitor};
//! # fn main() -> Result<(), sentinel_client::ClientError> {
//! let monitor = Monitor::connect(ConnectOptions::default())?;
//! let mut episode = monitor.begin(EpisodeSpec::new("pusht", 16, 8, 256, 2))?;
//! for _query in 0..10 {
//!     let mut buffer = episode.loan(false)?;          // request buffer in shared memory
//!     buffer.batch_mut().fill(0.5);                     // the policy writes its samples here
//!     let verdict = episode.check(buffer)?;             // zero-copy to the daemon
//!     if verdict.alarm() { break; }
//! }
//! episode.end(None)?;                                   // label only what you know
//! # Ok(()) }
//! ```
//!
//! **Asynchronous check.** [`Episode::submit`] returns as soon as the request is published, so
//! the policy executes its chunk while the daemon scores the query; [`Episode::verdict`] (or
//! [`Episode::verdict_within`] to poll, or the next submit, which returns it) collects the
//! verdict. Prefer it when the loop has work between sampling and the next query: at 10 Hz with
//! k steps executed per chunk the next query is k x 100 ms away and the verdict of this one
//! arrives within about a millisecond, long before it. Keep [`Episode::check`] when the chunk
//! must not start before its verdict. Same errors, loan rules and retry-safety; one query in
//! flight per episode.
//!
//! ```no_run
//! # use sentinel_client::{ConnectOptions, EpisodeSpec, Monitor};
//! # fn main() -> Result<(), sentinel_client::ClientError> {
//! # let monitor = Monitor::connect(ConnectOptions::default())?;
//! let mut episode = monitor.begin(EpisodeSpec::new("pusht", 16, 8, 256, 2))?;
//! for _query in 0..10 {
//!     let mut buffer = episode.loan(false)?;
//!     buffer.batch_mut().fill(0.5);
//!     episode.submit(buffer)?;                          // published: returns at once
//!     // ... execute the first k steps of the chunk ...
//!     if episode.verdict()?.alarm() { break; }          // long in by now
//! }
//! episode.end(None)?;
//! # Ok(()) }
//! ```
//!
//! Every wait is bounded by [`ConnectOptions::timeout`]; a dead or restarted daemon gives
//! [`ClientError::Unavailable`] (connect again and begin a new episode). All types are
//! `Send + Sync` (iceoryx2 `ipc_threadsafe` ports) and the node never installs signal
//! handlers, so the client can live inside a Python extension.

mod connection;
mod episode;
mod error;
mod events;
mod status;

use std::sync::Arc;

pub use connection::{ConnectOptions, DaemonLimits};
pub use episode::{CheckBuffer, Episode, EpisodeSpec, VlmAnswers};
pub use error::ClientError;
pub use events::EventSubscriber;
pub use sentinel_core::vlm::{self, VlmRecord, VlmState};
pub use sentinel_core::wire::{self, Verdict};
pub use status::{CalibratedTask, DaemonStatus, RejectedCalibration, StatusDetail, query_status, query_status_detail};

/// A connection to `sentineld`. Cheap to share: episodes hold a reference to it.
#[derive(Clone)]
pub struct Monitor {
    conn: Arc<connection::Connection>,
}

impl Monitor {
    /// Connects to the daemon serving `options.prefix`, waiting up to `options.timeout` for it.
    pub fn connect(options: ConnectOptions) -> Result<Monitor, ClientError> {
        Ok(Monitor { conn: Arc::new(connection::Connection::open(options)?) })
    }

    /// A fresh connection with the same options (after [`ClientError::Unavailable`]).
    pub fn reconnect(&self) -> Result<Monitor, ClientError> {
        Monitor::connect(self.conn.options.clone())
    }

    /// Begins an episode.
    pub fn begin(&self, spec: EpisodeSpec) -> Result<Episode, ClientError> {
        Episode::begin(self.conn.clone(), spec)
    }

    /// The daemon's configured maxima.
    pub fn limits(&self) -> DaemonLimits {
        self.conn.limits
    }

    /// The daemon's service-name prefix.
    pub fn prefix(&self) -> &str {
        self.conn.names().prefix()
    }

    /// The daemon's process id.
    pub fn daemon_pid(&self) -> u32 {
        self.conn.daemon_pid
    }

    /// The options this monitor was connected with.
    pub fn options(&self) -> &ConnectOptions {
        &self.conn.options
    }

    /// `Err(Unavailable)` if the daemon's node is dead or gone.
    pub fn ensure_alive(&self) -> Result<(), ClientError> {
        self.conn.ensure_daemon_alive()
    }
}

impl Drop for connection::Connection {
    fn drop(&mut self) {
        self.say_bye();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn send_sync<T: Send + Sync>() {}

    #[test]
    fn client_types_are_send_and_sync() {
        send_sync::<Monitor>();
        send_sync::<Episode>();
        send_sync::<ClientError>();
    }

    #[test]
    fn connect_without_a_daemon_is_unavailable_within_the_timeout() {
        let prefix = format!("sentinel-test-nodaemon-{}", std::process::id());
        let options =
            ConnectOptions { timeout: std::time::Duration::from_millis(200), ..ConnectOptions::with_prefix(prefix) };
        let start = std::time::Instant::now();
        let err = Monitor::connect(options).err().expect("no daemon runs");
        assert!(matches!(err, ClientError::Unavailable(_)), "{err}");
        assert!(start.elapsed() < std::time::Duration::from_secs(5), "bounded by the timeout, never a hang");
    }
}
