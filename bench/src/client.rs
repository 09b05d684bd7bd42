//! The Rust client process: a policy loop that checks every batch with sentineld, sends the
//! same payload through the bare echo, and computes STAC in-process on the same pair, each at
//! its own point of the timetable. Prints `READY` after the warm-up and starts the measured
//! part when the harness writes a line on its stdin, so all clients of a case start together.

use std::io::{BufRead, Write};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, ensure};
use sentinel_client::{ConnectOptions, Episode, EpisodeSpec, Monitor};
use sentinel_core::stac::{ChunkBatch, OverlapGeometry, StacWorkspace};

use crate::echo::EchoClient;
use crate::plan::{CHECK_AT, ClientPlan, ClientSamples, ECHO_AT, IN_PROCESS_AT, Timetable};
use crate::pool::{self, POOL_LEN};

struct Loop {
    plan: ClientPlan,
    pool: Vec<f32>,
    payload_len: usize,
    geometry: OverlapGeometry,
    episodes: Vec<Episode>,
    // Kept alive for the episodes.
    _monitor: Option<Monitor>,
    echo: Option<EchoClient>,
    workspaces: Vec<StacWorkspace>,
    samples: ClientSamples,
    /// The camera frame published before each check (when the plan says so).
    frame: Vec<u8>,
}

/// Side of the published camera frames (the paper's 224 x 224 RGB).
const FRAME_SIDE: usize = 224;

impl Loop {
    fn check(&mut self, e: usize, q: usize, record: bool) -> Result<()> {
        let episode = &mut self.episodes[e];
        if self.plan.frames {
            // A different picture each query (a moving square), so no encoder sees repeats.
            self.frame.fill(200);
            let at = (q * 7) % (FRAME_SIDE - 16);
            for row in at..at + 16 {
                self.frame[(row * FRAME_SIDE + at) * 3..(row * FRAME_SIDE + at + 16) * 3].fill(30);
            }
            let step = (q * self.plan.config.exec) as u64;
            episode.frame(step, FRAME_SIDE, FRAME_SIDE, 3, &self.frame).context("publishing a frame")?;
        }
        let mut buffer = episode.loan(false).context("loaning a check buffer")?;
        buffer.batch_mut().copy_from_slice(pool_batch(&self.pool, self.payload_len, e, q));
        let start = Instant::now();
        let verdict = if self.plan.asynchronous {
            let previous = episode.submit(buffer).context("submit")?;
            ensure!(previous.is_none(), "every verdict is collected before the next submit");
            let submitted = start.elapsed();
            if record {
                self.samples.submit_us.push(micros(submitted));
            }
            episode.verdict().context("verdict")?
        } else {
            episode.check(buffer).context("check")?
        };
        let rtt = start.elapsed();
        if record {
            self.samples.rtt_us.push(micros(rtt));
            self.samples.compute_us.push(verdict.compute_us);
        }
        Ok(())
    }

    fn echo(&mut self, e: usize, q: usize, record: bool) -> Result<()> {
        let echo = self.echo.as_mut().expect("echo client");
        let rtt = echo.round_trip(pool_batch(&self.pool, self.payload_len, e, q))?;
        if record {
            self.samples.floor_us.push(micros(rtt));
        }
        Ok(())
    }

    fn in_process(&mut self, e: usize, q: usize, record: bool) -> Result<()> {
        let b = self.plan.config.batch;
        let prev = ChunkBatch::new(pool_batch(&self.pool, self.payload_len, e, q + POOL_LEN - 1), b, &self.geometry)?;
        let curr = ChunkBatch::new(pool_batch(&self.pool, self.payload_len, e, q), b, &self.geometry)?;
        let settings = self.plan.config.settings;
        let start = Instant::now();
        let d = self.workspaces[e].distances(prev, curr, &settings)?;
        let took = start.elapsed();
        std::hint::black_box(d);
        if record {
            self.samples.in_process_us.push(micros(took));
        }
        Ok(())
    }

    /// One round: every episode's check, in-process computation and echo, paced or not.
    fn round(&mut self, r: usize, q: usize, timetable: Option<&Timetable>, record: bool) -> Result<()> {
        let p = &self.plan;
        let (sentinel, in_process, echo) = (p.sentinel, p.in_process, p.echo);
        for e in 0..self.plan.episodes {
            if sentinel {
                if let Some(t) = timetable {
                    t.wait(r, e, CHECK_AT);
                }
                self.check(e, q, record)?;
            }
            if in_process {
                if let Some(t) = timetable {
                    t.wait(r, e, IN_PROCESS_AT);
                }
                self.in_process(e, q, record)?;
            }
            if echo {
                if let Some(t) = timetable {
                    t.wait(r, e, ECHO_AT);
                }
                self.echo(e, q, record)?;
            }
        }
        Ok(())
    }
}

/// The batch episode `e` sends as query `q`.
fn pool_batch(pool: &[f32], payload_len: usize, e: usize, q: usize) -> &[f32] {
    let i = (q + e) % POOL_LEN;
    &pool[i * payload_len..(i + 1) * payload_len]
}

fn micros(d: Duration) -> f64 {
    d.as_secs_f64() * 1e6
}

/// Runs the client process described by the plan file `plan_path`.
pub fn run_client_process(plan_path: &std::path::Path) -> Result<()> {
    let text = std::fs::read_to_string(plan_path).with_context(|| format!("reading {}", plan_path.display()))?;
    let plan: ClientPlan = serde_json::from_str(&text).with_context(|| format!("parsing {}", plan_path.display()))?;
    ensure!(plan.episodes >= 1, "a client runs at least one episode");
    ensure!(plan.warmup >= 1, "at least one warm-up query: query 0 of an episode computes no distance");
    let config = &plan.config;
    let payload_len = config.payload_len();
    let pool = pool::read(&plan.pool, config)?;
    let timeout = Duration::from_secs_f64(plan.timeout_s);

    let (monitor, episodes) = if plan.sentinel {
        let options =
            ConnectOptions { timeout, initial_payload_len: payload_len, ..ConnectOptions::with_prefix(&plan.prefix) };
        let monitor = Monitor::connect(options).context("connecting to sentineld")?;
        let mut episodes = Vec::with_capacity(plan.episodes);
        for _ in 0..plan.episodes {
            let mut spec = EpisodeSpec::new(&config.name, config.horizon, config.exec, config.batch, config.action_dim);
            spec.rate_hz = plan.rate_hz;
            if plan.frames {
                spec.description = "push the T-shaped block onto the target".into();
                // The VLM monitor needs the episode's time limit; longer than the case runs.
                spec.time_limit_s = Some(3600.0);
            }
            episodes.push(monitor.begin(spec).context("beginning an episode")?);
        }
        (Some(monitor), episodes)
    } else {
        (None, Vec::new())
    };
    let echo = if plan.echo {
        Some(EchoClient::open(&plan.prefix, plan.client_index as u64, payload_len, timeout)?)
    } else {
        None
    };
    let geometry = config.geometry()?;
    let workspaces = if plan.in_process {
        // One thread, as the daemon computes by default (`[compute] threads = 1`).
        (0..plan.episodes)
            .map(|_| {
                let mut ws = StacWorkspace::new(geometry.clone(), config.batch);
                ws.set_parallel(false);
                ws
            })
            .collect()
    } else {
        Vec::new()
    };
    let per_kind = plan.episodes * plan.queries;
    let samples = ClientSamples {
        rtt_us: Vec::with_capacity(per_kind),
        compute_us: Vec::with_capacity(per_kind),
        floor_us: Vec::with_capacity(per_kind),
        in_process_us: Vec::with_capacity(per_kind),
        submit_us: Vec::with_capacity(if plan.asynchronous { per_kind } else { 0 }),
    };
    let frame = if plan.frames { vec![0; FRAME_SIDE * FRAME_SIDE * 3] } else { Vec::new() };
    let mut state =
        Loop { plan, pool, payload_len, geometry, episodes, _monitor: monitor, echo, workspaces, samples, frame };

    for q in 0..state.plan.warmup {
        state.round(0, q, None, false)?;
    }
    println!("READY");
    std::io::stdout().flush()?;
    let mut go = String::new();
    std::io::stdin().lock().read_line(&mut go).context("waiting for the start signal")?;

    let timetable = Timetable::new(&state.plan, Instant::now());
    let warmup = state.plan.warmup;
    for r in 0..state.plan.queries {
        state.round(r, warmup + r, timetable.as_ref(), true)?;
    }
    // The samples go out before the episodes end: ending is not measured, and a lost END
    // (see docs/latency.md) must not lose the measurements.
    let out = serde_json::to_string(&state.samples)?;
    std::fs::write(&state.plan.out, out).with_context(|| format!("writing {}", state.plan.out.display()))?;
    println!("DONE");
    std::io::stdout().flush()?;
    for episode in &mut state.episodes {
        episode.end(None).context("ending an episode")?;
    }
    Ok(())
}
