//! `sentinel`: Sentinel's offline tools for recorded rollouts.
//!
//! - `sentinel score EPISODE` prints per-query STAC distances and cumulative scores;
//! - `sentinel calibrate EPISODES... --out FILE` writes alarm thresholds from successful episodes;
//! - `sentinel evaluate --calibration FILE EPISODES...` reports detection metrics (and plots);
//! - `sentinel status` shows a running `sentineld`;
//! - `sentinel demo` and `sentinel vlm` run the binaries of the `sentinel-sim` and
//!   `sentinel-vlm` crates.

mod batch;
mod calibrate;
mod evaluate;
mod forward;
mod plots;
mod score;
mod settings;
mod status;
mod table;

use clap::{Parser, Subcommand};

/// Sentinel's tools: score, calibrate and evaluate recorded rollouts; inspect the daemon; run the demo.
#[derive(Debug, Parser)]
#[command(name = "sentinel", version, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// The subcommands; each lives in its own module.
#[derive(Debug, Subcommand)]
enum Command {
    /// Print the per-query STAC distances and cumulative scores of one episode.
    Score(score::Args),
    /// Compute alarm thresholds from the successful episodes and write a calibration file.
    Calibrate(calibrate::Args),
    /// Evaluate detectors on labelled episodes against a calibration file.
    Evaluate(evaluate::Args),
    /// Show the running sentineld: clients, open episodes, checks served, compute-time percentiles.
    Status(status::Args),
    /// The end-to-end demo: a simulated robot, a diffusion policy, the daemon watching it
    /// (runs `sentinel-sim demo`).
    Demo(forward::Args),
    /// Ask the configured VLM about a recorded episode (runs `sentinel-vlm`).
    Vlm(forward::Args),
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Score(args) => score::run(args),
        Command::Calibrate(args) => calibrate::run(args),
        Command::Evaluate(args) => evaluate::run(args),
        Command::Status(args) => status::run(args),
        Command::Demo(args) => forward::run("sentinel-sim", &["demo"], args, "cargo build --release -p sentinel-sim"),
        Command::Vlm(args) => forward::run("sentinel-vlm", &[], args, "cargo build --release -p sentinel-vlm"),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
