//! `sentinel._native`: the Rust half of the `sentinel` Python package.
//!
//! The online part wraps `sentinel-client` (connection, episodes, checks written straight into
//! iceoryx2 shared memory, exposed to Python as numpy views that are invalidated when their
//! loan ends); the offline part wraps `sentinel-core` (STAC of one pair of batches, scoring of
//! a recorded episode). The pure-Python package `sentinel` on top gives the public API, the
//! exceptions and the type stubs.

mod errors;
mod events;
mod loan;
mod offline;
mod online;

use pyo3::prelude::*;

/// The native module; import `sentinel`, not this.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // iceoryx2 warns on stderr about its missing config file at every connect; inside someone
    // else's Python process only errors belong there (IOX2_LOG_LEVEL still overrides).
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    m.add_class::<online::NativeMonitor>()?;
    m.add_class::<online::NativeEpisode>()?;
    m.add_class::<loan::Loan>()?;
    m.add_class::<events::EventStream>()?;
    m.add_function(wrap_pyfunction!(offline::stac, m)?)?;
    m.add_function(wrap_pyfunction!(offline::score_episode, m)?)?;
    m.add_function(wrap_pyfunction!(offline::task_preset, m)?)?;
    m.add_function(wrap_pyfunction!(offline::calibration, m)?)?;
    m.add_function(wrap_pyfunction!(online::daemon_status, m)?)?;
    m.add_function(wrap_pyfunction!(online::daemon_status_detail, m)?)?;
    // The package version is the crate's (the workspace version, which maturin also writes
    // into the wheel's metadata): one source.
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("PROTOCOL_VERSION", sentinel_client::wire::PROTOCOL_VERSION)?;
    m.add("MAX_DETECTORS", sentinel_client::wire::MAX_DETECTORS)?;
    m.add("DETECTOR_NAMES", sentinel_client::wire::detector::FIXED_NAMES.to_vec())?;
    m.add("SCALAR_BASE", sentinel_client::wire::detector::SCALAR_BASE)?;
    // The built-in task presets' names (the ones `task_preset` knows), for error messages.
    m.add("TASK_PRESETS", sentinel_core::task::PRESETS.map(|p| p.0).to_vec())?;
    Ok(())
}
