//! A synthetic policy loop at 10 Hz: samples a batch of action chunks per query (a smooth
//! trajectory plus noise; with `--drift-at Q` the samples turn bimodal from query Q on, the
//! kind of temporal inconsistency STAC flags), writes it straight into the loaned shared-memory
//! request, and prints each verdict. `--jsonl FILE` writes one JSON object per verdict.
//! `--asynchronous` submits each query (`Episode::submit`) and collects its verdict
//! (`Episode::verdict`) at once, and also prints how long the submit took to return.
//!
//! `cargo run -p sentinel-client --example synthetic_policy -- --queries 50`

use std::io::Write;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Parser;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sentinel_client::wire::MAX_DETECTORS;
use sentinel_client::{ConnectOptions, EpisodeSpec, Monitor};

#[derive(Parser, Debug)]
struct Args {
    /// sentineld's service prefix.
    #[arg(long, default_value = "sentinel")]
    prefix: String,
    /// Task name.
    #[arg(long, default_value = "synthetic")]
    task: String,
    /// Queries to send.
    #[arg(long, default_value_t = 100)]
    queries: usize,
    /// Queries per second: one check every 1/rate_hz seconds (the 10 Hz loop of the benchmarks).
    #[arg(long, default_value_t = 10.0)]
    rate_hz: f64,
    /// Send queries back to back instead of at `rate_hz`.
    #[arg(long)]
    back_to_back: bool,
    /// Samples per query B.
    #[arg(long, default_value_t = 256)]
    batch: usize,
    /// Horizon h.
    #[arg(long, default_value_t = 16)]
    horizon: usize,
    /// Executed steps k.
    #[arg(long, default_value_t = 8)]
    exec: usize,
    /// Action dim |A|.
    #[arg(long, default_value_t = 2)]
    action_dim: usize,
    /// Seed of the synthetic samples.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// From this query on, the samples become bimodal.
    #[arg(long)]
    drift_at: Option<usize>,
    /// Also send the executed chunk (sample 0) with every check.
    #[arg(long)]
    executed: bool,
    /// Also send one scalar named `entropy` with every check.
    #[arg(long)]
    scalar: bool,
    /// Also publish a 32x32 RGB frame with every query.
    #[arg(long)]
    frames: bool,
    /// Success label sent at the end (`true`/`false`; default none).
    #[arg(long)]
    success: Option<bool>,
    /// Timeout of every wait for the daemon, ms.
    #[arg(long, default_value_t = 2000)]
    timeout_ms: u64,
    /// Write one JSON object per verdict to this file.
    #[arg(long)]
    jsonl: Option<std::path::PathBuf>,
    /// Print nothing per query.
    #[arg(long)]
    quiet: bool,
    /// Submit each query and collect its verdict after (the asynchronous check), instead of `check`.
    #[arg(long)]
    asynchronous: bool,
}

/// Fills `out` ([B, h, |A|]) with the query's samples.
fn sample_batch(rng: &mut ChaCha8Rng, q: usize, args: &Args, out: &mut [f32]) {
    let (h, a) = (args.horizon, args.action_dim);
    let drifting = args.drift_at.is_some_and(|d| q >= d);
    for b in 0..args.batch {
        let mode = if drifting && b % 2 == 1 { 1.5f32 } else { 0.0 };
        for t in 0..h {
            let time = (q * args.exec + t) as f32 * 0.1;
            for c in 0..a {
                // Box-Muller normal noise.
                let (u1, u2): (f32, f32) = (rng.random::<f32>().max(1e-7), rng.random::<f32>());
                let noise = (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos();
                out[(b * h + t) * a + c] = (time + c as f32).sin() + mode + 0.05 * noise;
            }
        }
    }
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let options = ConnectOptions {
        timeout: Duration::from_millis(args.timeout_ms),
        initial_payload_len: args.batch * args.horizon * args.action_dim * 2,
        ..ConnectOptions::with_prefix(args.prefix.clone())
    };
    let monitor = Monitor::connect(options).context("connecting to sentineld")?;
    let mut spec = EpisodeSpec::new(&args.task, args.horizon, args.exec, args.batch, args.action_dim);
    spec.description = "synthetic policy: follow a sine trajectory".into();
    spec.rate_hz = Some(args.rate_hz);
    spec.time_limit_s = Some(args.queries as f64 / args.rate_hz + 1.0);
    if args.scalar {
        spec.scalars = vec!["entropy".into()];
    }
    let mut episode = monitor.begin(spec).context("beginning the episode")?;
    eprintln!("episode {:016x} (uncalibrated: {})", episode.id(), episode.uncalibrated());
    let mut jsonl = args.jsonl.as_ref().map(std::fs::File::create).transpose().context("--jsonl")?;
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let period = Duration::from_secs_f64(1.0 / args.rate_hz);
    let mut rtt_us = Vec::with_capacity(args.queries);
    let mut compute_us = Vec::with_capacity(args.queries);
    let mut submit_us = Vec::with_capacity(args.queries);
    let frame = vec![128u8; 32 * 32 * 3];
    let mut next = Instant::now();
    for q in 0..args.queries {
        if !args.back_to_back {
            next += period;
            if let Some(wait) = next.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
        let mut buffer = episode.loan(args.executed)?;
        sample_batch(&mut rng, q, &args, buffer.batch_mut());
        let chunk = args.horizon * args.action_dim;
        if args.executed {
            let first: Vec<f32> = buffer.batch_mut()[..chunk].to_vec();
            buffer.executed_mut().expect("loaned with executed").copy_from_slice(&first);
        }
        if args.scalar {
            buffer.scalars_mut()[0] = 0.1 * q as f32;
        }
        let start = Instant::now();
        let verdict = if args.asynchronous {
            episode.submit(buffer).with_context(|| format!("submit {q}"))?;
            submit_us.push(start.elapsed().as_secs_f64() * 1e6);
            episode.verdict().with_context(|| format!("verdict {q}"))?
        } else {
            episode.check(buffer).with_context(|| format!("check {q}"))?
        };
        rtt_us.push(start.elapsed().as_secs_f64() * 1e6);
        compute_us.push(verdict.compute_us);
        if args.frames {
            episode.frame((q * args.exec) as u64, 32, 32, 3, &frame)?;
        }
        if !args.quiet {
            println!(
                "q={q:4} mmd={:10.5} score={:10.4} alarm={} compute={:7.1}us",
                verdict.values[0],
                verdict.scores[0],
                verdict.alarm(),
                verdict.compute_us
            );
        }
        if let Some(f) = jsonl.as_mut() {
            let finite =
                |v: &[f64; MAX_DETECTORS]| v.iter().map(|x| if x.is_finite() { *x } else { -1.0 }).collect::<Vec<_>>();
            let line = serde_json::json!({
                "episode_id": format!("{:016x}", verdict.episode_id),
                "query": verdict.query_index,
                "values": verdict.values,
                "scores": verdict.scores,
                "thresholds": finite(&verdict.thresholds),
                "detector_mask": verdict.detector_mask,
                "alarm_mask": verdict.alarm_mask,
                "alarm": verdict.alarm(),
                "uncalibrated": verdict.uncalibrated(),
                "gamma": verdict.mmd_gamma,
                "bandwidth": verdict.kde_bandwidth,
                "compute_us": verdict.compute_us,
                "rtt_us": rtt_us[q],
            });
            writeln!(f, "{line}")?;
            f.flush()?;
        }
    }
    episode.end(args.success)?;
    let pct = |v: &mut Vec<f64>, p: f64| {
        v.sort_by(f64::total_cmp);
        v.get(((p * v.len() as f64).ceil() as usize).clamp(1, v.len().max(1)) - 1).copied().unwrap_or(f64::NAN)
    };
    eprintln!(
        "{} queries: round trip p50 {:.0} us, p99 {:.0} us; daemon compute p50 {:.0} us, p99 {:.0} us",
        args.queries,
        pct(&mut rtt_us, 0.5),
        pct(&mut rtt_us, 0.99),
        pct(&mut compute_us, 0.5),
        pct(&mut compute_us, 0.99)
    );
    if args.asynchronous {
        eprintln!(
            "asynchronous: submit returned in p50 {:.1} us, p99 {:.1} us (the round trip above: submit to verdict in hand)",
            pct(&mut submit_us, 0.5),
            pct(&mut submit_us, 0.99)
        );
    }
    Ok(())
}
