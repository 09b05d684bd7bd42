//! `sentinel`: Sentinel's command-line tool.
//!
//! - `sentinel score EPISODE` prints per-query STAC distances and cumulative scores;
//! - `sentinel calibrate EPISODES... --out FILE` writes alarm thresholds from successful episodes;
//! - `sentinel evaluate --calibration FILE EPISODES...` reports detection metrics (and plots);
//! - `sentinel status` shows a running `sentineld`;
//! - `sentinel top` watches one live (its event stream and status), `--once` as plain text;
//! - `sentinel view EPISODE_DIR --rrd OUT.rrd` shows episodes in Rerun (the Python viewer);
//! - `sentinel vlm EPISODE` asks the configured VLM about a recorded episode;
//! - `sentinel demo` runs the end-to-end demo of the `sentinel-sim` crate, `sentinel budget`
//!   its sample-budget study.

/// `println!` for results: a closed stdout (`sentinel ... | head`) ends the program quietly.
macro_rules! outln {
    ($($t:tt)*) => { $crate::write_stdout(format_args!($($t)*), true) };
}

/// `print!` for results, like [`outln!`].
macro_rules! out {
    ($($t:tt)*) => { $crate::write_stdout(format_args!($($t)*), false) };
}

mod batch;
mod calibrate;
mod detection;
mod evaluate;
mod plots;
mod score;
mod settings;
mod status;
mod top;
mod view;
mod vlm;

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
    /// Watch a running sentineld live: its load, every open episode's scores against their
    /// thresholds, alarms, VLM answers, ended episodes (`--once`: one plain-text frame).
    Top(top::Args),
    /// The end-to-end demo: a simulated robot, a diffusion policy, the daemon watching it.
    #[cfg(feature = "demo")]
    Demo(sentinel_sim::demo::DemoArgs),
    /// The demo's sample-budget study: STAC at smaller B, re-scored from a demo run's recordings.
    #[cfg(feature = "demo")]
    Budget(sentinel_sim::budget::BudgetArgs),
    /// Ask the configured VLM about a recorded episode, once, and print its answer and verdict.
    Vlm(vlm::Args),
    /// Show recorded episodes (or, `--live`, a running sentineld's events) in Rerun: runs
    /// `python -m sentinel.view` (`pip install 'sentinel-robot-monitor[view]'`).
    View(view::Args),
}

/// Writes to stdout; exits with success when the reader has gone (broken pipe).
fn write_stdout(args: std::fmt::Arguments<'_>, newline: bool) {
    use std::io::Write;
    let mut stdout = std::io::stdout().lock();
    let result = stdout.write_fmt(args).and_then(|()| if newline { stdout.write_all(b"\n") } else { Ok(()) });
    if let Err(e) = result {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            std::process::exit(0);
        }
        eprintln!("error: writing to stdout: {e}");
        std::process::exit(1);
    }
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
        Command::Top(args) => top::run(&args).map(|()| std::process::ExitCode::SUCCESS),
        #[cfg(feature = "demo")]
        Command::Demo(args) => sentinel_sim::demo::run(&args).map(|_| std::process::ExitCode::SUCCESS),
        #[cfg(feature = "demo")]
        Command::Budget(args) => sentinel_sim::budget::run(&args).map(|_| std::process::ExitCode::SUCCESS),
        Command::Vlm(args) => vlm::run(args),
        Command::View(args) => view::run(args),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
