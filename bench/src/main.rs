//! `sentinel-bench`: the latency benchmark harness (and, hidden, its client and echo-server
//! process modes).

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};
use sentinel_bench::echo::{self, WakeMode};
use sentinel_bench::run::{self, Options, WakeSelection};

/// Measures what sentineld adds to a 10 Hz control loop: round trip vs a bare iceoryx2 echo
/// (the floor), the daemon's compute and CPU, and in-process STAC in Rust and Python.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    #[command(subcommand)]
    mode: Option<Mode>,
    /// The short run (under a minute): fewer queries per case.
    #[arg(long)]
    quick: bool,
    /// JSON report; the CDF plots go next to it (`<stem>-cdf.svg`, `.png`).
    #[arg(long, default_value = "target/sentinel-bench/latency.json")]
    out: PathBuf,
    /// Configs to run (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "pusht,close_box,push_chair,vla_stress")]
    configs: Vec<String>,
    /// Concurrent client processes at the paced rate; counts above 1 run on pusht
    /// [default: 1,8,64; with --quick 1,8].
    #[arg(long, value_delimiter = ',')]
    clients: Option<Vec<usize>>,
    /// Wake-up mode of the daemon and the echo (`default`: event, plus one busy-poll pusht
    /// case in the full run).
    #[arg(long, value_enum, default_value = "default")]
    wake: WakeSelection,
    /// Measured queries per episode, for every case (overrides the mode's counts).
    #[arg(long)]
    queries: Option<usize>,
    /// Concurrent, staggered episodes per client in the single-client paced cases.
    #[arg(long)]
    episodes: Option<usize>,
    /// Paced rate per episode, Hz.
    #[arg(long, default_value_t = 10.0)]
    rate_hz: f64,
    /// Skip the back-to-back cases.
    #[arg(long)]
    no_back_to_back: bool,
    /// The sentineld binary (default: next to this binary).
    #[arg(long)]
    sentineld: Option<PathBuf>,
    /// Python interpreter (default: `<repo>/.venv/bin/python`).
    #[arg(long)]
    python: Option<PathBuf>,
    /// Skip the Python alternative and the Python client.
    #[arg(long)]
    no_python: bool,
    /// Do not write the CDF plots.
    #[arg(long)]
    no_plot: bool,
    /// Skip the VLM-on case (pusht at the paced rate with the daemon's VLM monitor asking a
    /// local model server, beside the same case with it off).
    #[arg(long)]
    no_vlm: bool,
    /// Keep the work folder (each case's per-client samples, in query order, and the
    /// daemon's config and log) and print where it is.
    #[arg(long)]
    keep_work: bool,
    /// More sentineld TOML merged into every case's daemon config after the bench's own, e.g.
    /// `--daemon-toml $'[compute]\nkeep_ready = false'` (an A/B of a setting on one binary).
    #[arg(long)]
    daemon_toml: Option<String>,
    /// Also run pusht at the paced rate beside a stopped (SIGSTOP), a spinning and a
    /// refreshing (as `sentinel top`) observer of the daemon's event stream, each after the same
    /// case with none.
    #[arg(long)]
    observers: bool,
}

#[derive(Subcommand, Debug)]
enum Mode {
    /// (internal) One client process of a case.
    #[command(hide = true)]
    Client {
        /// The plan file.
        #[arg(long)]
        plan: PathBuf,
    },
    /// The storm cases of issue 21: an end storm (`--clients` processes check at 10 Hz,
    /// `--leave` of them END and exit at once) and a join burst (`--join` processes at once).
    Storm {
        /// Clients of the end storm (0: none).
        #[arg(long, default_value_t = 64)]
        clients: usize,
        /// How many of them leave at once.
        #[arg(long, default_value_t = 32)]
        leave: usize,
        /// Processes of the join burst (0: none).
        #[arg(long, default_value_t = 64)]
        join: usize,
        /// Checks per joining process.
        #[arg(long, default_value_t = 10)]
        join_checks: usize,
        /// Seconds of steady state before the leave.
        #[arg(long, default_value_t = 3.0)]
        steady_s: f64,
        /// Seconds the survivors go on checking after the leave.
        #[arg(long, default_value_t = 5.0)]
        after_s: f64,
        /// Checks per second per client.
        #[arg(long, default_value_t = 10.0)]
        rate_hz: f64,
        /// Record every episode (a `[recording] dir` in the work folder).
        #[arg(long)]
        record: bool,
        /// The daemon's `[service] nice` (default: the shipped value).
        #[arg(long, allow_hyphen_values = true)]
        nice: Option<i32>,
        /// The daemon binary (default: next to this one, or $SENTINELD_BIN).
        #[arg(long)]
        sentineld: Option<PathBuf>,
        /// Write the figures as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// (internal) An observer of the event stream (`--observers`).
    #[command(hide = true)]
    Observer {
        /// Service prefix.
        #[arg(long)]
        prefix: String,
        /// What it does while the case runs.
        #[arg(long, value_enum)]
        mode: sentinel_bench::observer::ObserverMode,
    },
    /// (internal) One client process of a storm case.
    #[command(hide = true)]
    StormClient {
        /// Service prefix.
        #[arg(long)]
        prefix: String,
        /// Index of the process.
        #[arg(long)]
        index: usize,
        /// Checks to make (0: until `END` on stdin).
        #[arg(long)]
        checks: usize,
        /// Checks per second.
        #[arg(long)]
        rate_hz: f64,
    },
    /// (internal) The bare iceoryx2 echo server (the floor).
    #[command(hide = true)]
    EchoServer {
        /// Service-name prefix.
        #[arg(long)]
        prefix: String,
        /// Wake-up mode.
        #[arg(long, value_enum)]
        wake: WakeMode,
        /// Most clients.
        #[arg(long, default_value_t = 64)]
        max_clients: usize,
    },
}

fn main() -> Result<()> {
    let args = Args::parse();
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    match args.mode {
        Some(Mode::Client { plan }) => sentinel_bench::client::run_client_process(&plan),
        Some(Mode::Observer { prefix, mode }) => sentinel_bench::observer::run_observer(&prefix, mode),
        Some(Mode::StormClient { prefix, index, checks, rate_hz }) => {
            sentinel_bench::storm::run_client(&prefix, index, checks, rate_hz)
        }
        Some(Mode::Storm {
            clients,
            leave,
            join,
            join_checks,
            steady_s,
            after_s,
            rate_hz,
            record,
            nice,
            sentineld,
            json,
        }) => {
            let work = tempfile::tempdir()?;
            let options = sentinel_bench::storm::StormOptions {
                sentineld: match sentineld {
                    Some(p) => p,
                    None => sentinel_launcher::find_sentineld(None)?,
                },
                clients,
                leave,
                join,
                join_checks,
                steady_s,
                after_s,
                rate_hz,
                record,
                nice,
                out: json,
            };
            sentinel_bench::storm::run(&options, work.path()).map(|_| ())
        }
        Some(Mode::EchoServer { prefix, wake, max_clients }) => echo::run_server_process(&prefix, wake, max_clients),
        None => {
            let options = Options {
                quick: args.quick,
                configs: args.configs,
                clients: args.clients.unwrap_or_else(|| if args.quick { vec![1, 8] } else { vec![1, 8, 64] }),
                wake: args.wake,
                queries: args.queries,
                episodes: args.episodes,
                rate_hz: args.rate_hz,
                back_to_back: !args.no_back_to_back,
                // Next to this binary (target/<profile>/), one up when run from
                // target/<profile>/deps, or $SENTINELD_BIN.
                sentineld: match args.sentineld {
                    Some(p) => p,
                    None => sentinel_launcher::find_sentineld(None)?,
                },
                python: args.python,
                no_python: args.no_python,
                out: args.out,
                plot: !args.no_plot,
                vlm: !args.no_vlm,
                keep_work: args.keep_work,
                daemon_toml: args.daemon_toml.clone(),
                observers: args.observers,
                command: std::env::args().collect::<Vec<_>>().join(" "),
            };
            run::run(&options).map(|_| ())
        }
    }
}
