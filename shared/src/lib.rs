//! Sentinel's core library: everything the daemon, the clients and the offline tools share.
//!
//! - [`stac`]: the temporal-consistency detector's maths (overlap slices, squared-distance
//!   matrices, MMD and KDE-based KL), built for the per-query hot path.
//! - [`baselines`]: the non-distributional baselines of the paper (temporal min, output variance).
//! - [`episode`]: the recorded-episode format (`sentinel.episode.v1`), readable with numpy alone.
//! - [`episode_search`]: finding recorded episodes under the folders a tool is given.
//! - [`score`]: the per-query scoring rule (values per verdict slot, cumulative scores) that
//!   the daemon and the offline tools both call, and recorded episodes scored with it.
//! - [`calibration`]: conformal and reference thresholds from successful rollouts.
//! - [`metrics`]: episode-level detection metrics.
//! - [`quantile`]: linear (numpy) and nearest-rank quantiles.
//! - [`task`]: per-task settings (horizons, mask, STAC rules) as TOML data.
//! - [`table`]: plain-text tables the tools print.
//! - [`vlm`]: the VLM monitor's answers as recorded (`vlm.json`) and sent to clients.
//! - [`wire`]: the shared-memory wire format spoken between `sentineld` and its clients.

pub mod baselines;
pub mod calibration;
pub mod config_file;
pub mod episode;
pub mod episode_search;
pub mod metrics;
pub mod quantile;
pub mod score;
pub mod stac;
pub mod table;
pub mod task;
pub mod vlm;
pub mod wire;
