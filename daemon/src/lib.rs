//! `sentineld`: the Sentinel daemon. Policy processes talk to it through iceoryx2 shared
//! memory (protocol: [`sentinel_core::wire`], `docs/wire.md`); it computes STAC and the
//! baselines on each query's batch in place, answers a verdict, and records episodes.
//!
//! - [`config`] reads `sentineld.toml`;
//! - [`ports`] creates the iceoryx2 services;
//! - [`server`] runs the event loop and handles requests;
//! - [`episode_state`] holds the per-episode scoring state;
//! - [`events`] publishes the observation stream `<prefix>/events` (`[events]`);
//! - [`episode_record`] is what an open episode has counted (alarms, metric handles);
//! - [`refusal`] is why a request was refused (a wire error code and a message);
//! - [`admission`] refuses episodes over the memory and compute budgets;
//! - [`catalog`] resolves task settings and calibration thresholds;
//! - [`alarm_counts`] counts alarms per task and detector for `sentinel status`;
//! - [`recorder`] records episodes off the hot path;
//! - [`liveness`] notices dead clients;
//! - [`metrics`] serves the opt-in Prometheus endpoint (`[metrics]`);
//! - [`runtime`] sets up the daemon's iceoryx2 domain (`service.runtime_dir`);
//! - [`fds`] fits `service.max_clients` to the file-descriptor limit;
//! - [`systemd`] tells systemd the daemon is ready and alive (`Type=notify`, watchdog);
//! - [`vlm_link`] connects episodes to the VLM task-progress monitor;
//! - [`compute_stats`] keeps compute-time percentiles for `sentinel status`;
//! - [`compute`] holds the threads a check's STAC computation is split over (`[compute]`).

pub mod admission;
pub mod alarm_counts;
pub mod catalog;
pub mod compute;
pub mod compute_stats;
pub mod config;
pub mod episode_record;
pub mod episode_state;
pub mod events;
pub mod fds;
pub mod heap;
pub mod liveness;
pub mod metrics;
pub mod ports;
pub mod recorder;
pub mod refusal;
pub mod runtime;
pub mod server;
pub mod systemd;
pub mod vlm_link;
