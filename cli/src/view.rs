//! `sentinel view ...`: recorded episodes (or a daemon's live events) in Rerun. The viewer is
//! the Python module `sentinel.view` (the Python `rerun-sdk`, chosen over the Rust `rerun`
//! crate for build cost: docs/observe.md, "Rerun"); this command finds the Python that has it
//! and hands it every argument (`sentinel view --help` is its help).
//!
//! The interpreter: [`ViewerPython::find`] (`SENTINEL_PYTHON`, else a `python3` / `python` in
//! the folder of this executable, else `python3` on `PATH`).

use std::ffi::OsString;
use std::process::{Command, ExitCode};

use anyhow::{Context, Result};
use sentinel_launcher::viewer::ViewerPython;

/// Arguments of `sentinel view`: all of them go to `python -m sentinel.view`.
#[derive(Debug, clap::Args)]
#[command(disable_help_flag = true)]
pub struct Args {
    /// `EPISODE_DIR... --rrd OUT.rrd | --connect [ADDR] | --spawn`, or `--live --prefix P ...`;
    /// `sentinel view --help` lists them all.
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, num_args = 0..)]
    pub args: Vec<OsString>,
}

/// Runs `sentinel view`: checks that the interpreter has `sentinel.view` and rerun-sdk, then
/// replaces this process with `python -m sentinel.view ARGS` (its exit status is ours).
pub fn run(args: Args) -> Result<ExitCode> {
    let python = ViewerPython::find();
    python.probe()?;
    let mut command = Command::new(&python.path);
    command.args(["-m", "sentinel.view"]).args(&args.args);
    #[cfg(unix)]
    {
        use std::os::unix::process::CommandExt;
        // exec: Ctrl-C and the exit status go straight to and from the viewer.
        let err = command.exec();
        Err(err).with_context(|| format!("cannot run {} -m sentinel.view", python.path.display()))
    }
    #[cfg(not(unix))]
    {
        let status =
            command.status().with_context(|| format!("cannot run {} -m sentinel.view", python.path.display()))?;
        Ok(ExitCode::from(status.code().unwrap_or(1).clamp(0, 255) as u8))
    }
}
