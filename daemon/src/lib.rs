//! `sentineld`: the Sentinel daemon. Policy processes talk to it through iceoryx2 shared
//! memory (protocol: [`sentinel_core::wire`], `docs/wire.md`); it computes STAC and the
//! baselines on each query's batch in place, answers a verdict, and records episodes.
//!
//! - [`config`]: `sentineld.toml`.
//! - [`ports`]: the iceoryx2 services.
//! - [`server`]: the event loop and request handling.
//! - [`episode_state`]: per-episode scoring state.
//! - [`catalog`]: task settings and calibration thresholds.
//! - [`recorder`]: recording episodes off the hot path.
//! - [`liveness`]: noticing dead clients.
//! - [`compute_stats`]: compute-time percentiles for `sentinel status`.

pub mod catalog;
pub mod compute_stats;
pub mod config;
pub mod episode_state;
pub mod liveness;
pub mod ports;
pub mod recorder;
pub mod server;
