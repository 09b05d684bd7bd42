//! `sentinel view ...`: recorded episodes (or a daemon's live events) in Rerun. The viewer is
//! the Python module `sentinel.view` (the Python `rerun-sdk`, chosen over the Rust `rerun`
//! crate for build cost: docs/observe.md, "Rerun"); this command finds the Python that has it
//! and hands it every argument (`sentinel view --help` is its help).
//!
//! The interpreter: `SENTINEL_PYTHON`, else a `python3` / `python` in the folder of this
//! executable (the wheel installs `sentinel` into a virtualenv's `bin/`, next to its Python),
//! else `python3` on `PATH`.

use std::ffi::OsString;
use std::path::PathBuf;
use std::process::{Command, ExitCode};

use anyhow::{Context, Result, bail};

/// What to install when `sentinel.view` or rerun-sdk is missing.
pub const INSTALL_HINT: &str = "pip install 'sentinel-robot-monitor[view]'";

/// Arguments of `sentinel view`: all of them go to `python -m sentinel.view`.
#[derive(Debug, clap::Args)]
#[command(disable_help_flag = true)]
pub struct Args {
    /// `EPISODE_DIR... --rrd OUT.rrd | --connect [ADDR] | --spawn`, or `--live --prefix P ...`;
    /// `sentinel view --help` lists them all.
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, num_args = 0..)]
    pub args: Vec<OsString>,
}

/// The Python interpreter to run the viewer with, and where it was found (for messages).
fn python() -> (PathBuf, &'static str) {
    if let Some(p) = std::env::var_os("SENTINEL_PYTHON").filter(|p| !p.is_empty()) {
        return (PathBuf::from(p), "SENTINEL_PYTHON");
    }
    if let Some(dir) = std::env::current_exe().ok().and_then(|e| e.parent().map(PathBuf::from)) {
        for name in ["python3", "python"] {
            let candidate = dir.join(name);
            if candidate.is_file() {
                return (candidate, "beside the sentinel executable");
            }
        }
    }
    (PathBuf::from("python3"), "on PATH")
}

/// Exit status of the probe when `sentinel.view` is importable but rerun-sdk is not.
const NO_RERUN: i32 = 3;
/// Exit status of the probe when `sentinel.view` itself is not importable.
const NO_VIEW: i32 = 4;

/// Runs `sentinel view`: checks that the interpreter has `sentinel.view` and rerun-sdk, then
/// replaces this process with `python -m sentinel.view ARGS` (its exit status is ours).
pub fn run(args: Args) -> Result<ExitCode> {
    let (python, found) = python();
    // find_spec, not import: the check costs no rerun import (the viewer imports it once).
    let probe = format!(
        "import importlib.util as u, sys\n\
         try:\n    view = u.find_spec('sentinel.view')\nexcept ImportError:\n    view = None\n\
         sys.exit({NO_VIEW} if view is None else {NO_RERUN} if u.find_spec('rerun') is None else 0)"
    );
    let status = Command::new(&python).args(["-c", &probe]).status().with_context(|| {
        format!("cannot run the Python interpreter {} ({found}); set SENTINEL_PYTHON", python.display())
    })?;
    match status.code() {
        Some(0) => {}
        Some(NO_RERUN) => {
            bail!("the viewer needs the Rerun SDK, which {} ({found}) cannot import: {INSTALL_HINT}", python.display())
        }
        Some(NO_VIEW) => bail!(
            "{} ({found}) has no `sentinel.view` (the `sentinel` Python package is not installed there): \
             {INSTALL_HINT}, or set SENTINEL_PYTHON to the Python that has it",
            python.display()
        ),
        _ => bail!("probing {} ({found}) failed: {status}", python.display()),
    }
    let mut command = Command::new(&python);
    command.args(["-m", "sentinel.view"]).args(&args.args);
    #[cfg(unix)]
    {
        use std::os::unix::process::CommandExt;
        // exec: Ctrl-C and the exit status go straight to and from the viewer.
        let err = command.exec();
        Err(err).with_context(|| format!("cannot run {} -m sentinel.view", python.display()))
    }
    #[cfg(not(unix))]
    {
        let status = command.status().with_context(|| format!("cannot run {} -m sentinel.view", python.display()))?;
        Ok(ExitCode::from(status.code().unwrap_or(1).clamp(0, 255) as u8))
    }
}
