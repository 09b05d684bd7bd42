//! Subcommands served by the binaries of other crates (`sentinel demo` by `sentinel-sim`,
//! `sentinel vlm` by `sentinel-vlm`), the way `git` and `cargo` run their external commands:
//! those crates depend on this one, so this binary cannot link them.

use std::path::PathBuf;
use std::process::{Command, ExitCode};

use anyhow::{Context, bail};

/// Arguments passed through untouched.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Arguments for the subcommand (see its own --help).
    #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
    pub rest: Vec<String>,
}

/// The program `name`: beside this executable first (a cargo target dir, an install prefix),
/// then on PATH.
fn locate(name: &str) -> Option<PathBuf> {
    let beside = std::env::current_exe().ok()?.parent()?.join(name);
    if beside.is_file() {
        return Some(beside);
    }
    std::env::var_os("PATH")?.to_str()?.split(':').map(|dir| PathBuf::from(dir).join(name)).find(|p| p.is_file())
}

/// Runs `program [prefix_args...] args...` and returns its exit status.
pub fn run(program: &str, prefix_args: &[&str], args: Args, build_hint: &str) -> anyhow::Result<ExitCode> {
    let Some(path) = locate(program) else {
        bail!("`{program}` was not found beside this executable or on PATH; build it with `{build_hint}`");
    };
    let status = Command::new(&path)
        .args(prefix_args)
        .args(&args.rest)
        .status()
        .with_context(|| format!("running {}", path.display()))?;
    Ok(match status.code() {
        Some(0) => ExitCode::SUCCESS,
        Some(code) => ExitCode::from(code.clamp(1, 255) as u8),
        None => ExitCode::FAILURE,
    })
}
