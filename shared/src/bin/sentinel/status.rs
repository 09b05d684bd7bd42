//! `sentinel status`: what the running `sentineld` is doing (clients, open episodes, checks
//! served, compute-time percentiles), from one STATUS request on its control service.
//!
//! Speaks the wire protocol (`sentinel_core::wire`, `docs/wire.md`) with iceoryx2 directly:
//! this binary lives in `sentinel-core`, which the Rust client crate depends on.

use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use iceoryx2::prelude::*;
use sentinel_core::wire::{ControlRequest, ControlResponse, PROTOCOL_VERSION, ServiceNames, decode_text, op};

/// Arguments of `sentinel status`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The daemon's service prefix (`[service] prefix` of sentineld.toml).
    #[arg(long, default_value = "sentinel")]
    pub prefix: String,
    /// How long to wait for the answer, milliseconds.
    #[arg(long, default_value_t = 2000)]
    pub timeout_ms: u64,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// One STATUS round trip; polls (status is rare) instead of owning a wake-up service.
fn query(prefix: &str, timeout: Duration) -> Result<ControlResponse> {
    let names = ServiceNames::new(prefix)?;
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("creating an iceoryx2 node: {e:?}"))?;
    let name = |n: String| ServiceName::new(&n).map_err(|e| anyhow::anyhow!("service name {n:?}: {e:?}"));
    let service = node
        .service_builder(&name(names.control())?)
        .request_response::<ControlRequest, ControlResponse>()
        .open()
        .map_err(|e| anyhow::anyhow!("no sentineld serves prefix {prefix:?} ({e:?})"))?;
    if service.dynamic_config().number_of_servers() == 0 {
        bail!("no sentineld serves prefix {prefix:?}");
    }
    let client = service.client_builder().create().map_err(|e| anyhow::anyhow!("control client: {e:?}"))?;
    let wake = node
        .service_builder(&name(names.daemon_wake())?)
        .event()
        .open()
        .map_err(|e| anyhow::anyhow!("opening {}: {e:?}", names.daemon_wake()))?
        .notifier_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("notifier: {e:?}"))?;
    let request = ControlRequest { op: op::STATUS, pid: std::process::id(), ..ControlRequest::default() };
    let pending = client.send_copy(request).map_err(|e| anyhow::anyhow!("sending the status request: {e:?}"))?;
    let _ = wake.notify();
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(answer) = pending.receive().map_err(|e| anyhow::anyhow!("receiving the status: {e:?}"))? {
            let answer = *answer.payload();
            if answer.error != 0 {
                bail!("sentineld refused: code {}: {}", answer.error, decode_text(&answer.message).unwrap_or("?"));
            }
            if answer.protocol_version != PROTOCOL_VERSION {
                bail!("sentineld speaks protocol {}, this tool {PROTOCOL_VERSION}", answer.protocol_version);
            }
            return Ok(answer);
        }
        if Instant::now() >= deadline {
            bail!("sentineld (prefix {prefix:?}) did not answer within {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// Runs `sentinel status`.
pub fn run(args: Args) -> Result<ExitCode> {
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let s = query(&args.prefix, Duration::from_millis(args.timeout_ms)).context("sentinel status")?;
    let pct = [s.compute_us_p50, s.compute_us_p99, s.compute_us_p999, s.compute_us_max];
    if args.json {
        let finite = |v: f64| if v.is_finite() { serde_json::json!(v) } else { serde_json::Value::Null };
        let doc = serde_json::json!({
            "prefix": args.prefix,
            "pid": s.daemon_pid,
            "uptime_s": s.uptime_s,
            "clients": s.clients,
            "open_episodes": s.open_episodes,
            "episodes_begun": s.episodes_begun,
            "checks_served": s.checks_served,
            "compute_us": {"p50": finite(pct[0]), "p99": finite(pct[1]), "p999": finite(pct[2]), "max": finite(pct[3]),
                           "samples": s.compute_samples},
            "limits": {"max_batch": s.max_batch, "max_horizon": s.max_horizon,
                       "max_action_dim": s.max_action_dim, "max_scalars": s.max_scalars},
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(ExitCode::SUCCESS);
    }
    let us = |v: f64| if v.is_finite() { format!("{v:.1}") } else { "-".into() };
    println!("sentineld (prefix {}, pid {}), up {:.0} s", args.prefix, s.daemon_pid, s.uptime_s);
    println!("  clients          {}", s.clients);
    println!("  open episodes    {}", s.open_episodes);
    println!("  episodes begun   {}", s.episodes_begun);
    println!("  checks served    {}", s.checks_served);
    println!(
        "  compute (us)     p50 {}  p99 {}  p99.9 {}  max {}  (last {} checks)",
        us(pct[0]),
        us(pct[1]),
        us(pct[2]),
        us(pct[3]),
        s.compute_samples
    );
    println!(
        "  limits           B <= {}, h <= {}, |A| <= {}, scalars <= {}",
        s.max_batch, s.max_horizon, s.max_action_dim, s.max_scalars
    );
    Ok(ExitCode::SUCCESS)
}
