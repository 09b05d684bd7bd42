//! What one client process does (a JSON file the harness writes and both the Rust and the
//! Python client read), what it hands back, and the timetable both follow.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::configs::BenchConfig;

/// One client process's task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClientPlan {
    /// The daemon's (and the echo server's) service-name prefix.
    pub prefix: String,
    /// This client's index in its case (names its echo wake-up service).
    pub client_index: usize,
    /// The shape and settings of every query.
    pub config: BenchConfig,
    /// The batch pool file (see [`crate::pool`]).
    pub pool: PathBuf,
    /// Concurrent episodes this client runs, staggered evenly over one period.
    pub episodes: usize,
    /// Measured queries per episode.
    pub queries: usize,
    /// Queries per episode sent back to back before the measurement (not recorded).
    pub warmup: usize,
    /// Queries per second per episode; `None`: back to back.
    pub rate_hz: Option<f64>,
    /// Offset of this client inside an episode slot, as a fraction of the slot (0..1), so
    /// independent policies do not fire in lockstep.
    pub phase: f64,
    /// Send checks to sentineld.
    pub sentinel: bool,
    /// Send the same payloads to the bare iceoryx2 echo (the floor).
    pub echo: bool,
    /// Compute STAC in this process on the same batches.
    pub in_process: bool,
    /// Publish a camera frame (224 x 224 RGB) before every check, as a policy feeding the
    /// daemon's VLM monitor does.
    #[serde(default)]
    pub frames: bool,
    /// Check asynchronously: `submit` the batch, then collect the `verdict` (at once, so the
    /// round trip is submit -> verdict ready; a policy would execute its chunk in between).
    #[serde(default)]
    pub asynchronous: bool,
    /// Longest wait for any answer, seconds.
    pub timeout_s: f64,
    /// Where to write the [`ClientSamples`] JSON.
    pub out: PathBuf,
}

/// Per-query measurements of one client process, microseconds, in send order.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ClientSamples {
    /// Check round trips: batch written in shared memory -> verdict read.
    pub rtt_us: Vec<f64>,
    /// The daemon's own compute time of each check (from the verdict).
    pub compute_us: Vec<f64>,
    /// Bare iceoryx2 echo round trips with the same payload.
    pub floor_us: Vec<f64>,
    /// STAC computed in-process on the same pair of batches.
    pub in_process_us: Vec<f64>,
    /// Asynchronous checks: how long `submit` took to return.
    #[serde(default)]
    pub submit_us: Vec<f64>,
}

/// Where in a period each step of an episode slot happens (fractions of the slot): the check,
/// the in-process computation and the echo are spread out so each one finds the machine as
/// idle as the cadence allows.
pub const CHECK_AT: f64 = 0.0;
/// See [`CHECK_AT`].
pub const IN_PROCESS_AT: f64 = 1.0 / 3.0;
/// See [`CHECK_AT`].
pub const ECHO_AT: f64 = 2.0 / 3.0;

/// The timetable of a paced client: when step `at` of episode `e` of round `r` is due.
#[derive(Debug, Clone, Copy)]
pub struct Timetable {
    start: Instant,
    period: Duration,
    slot: Duration,
    phase: f64,
}

impl Timetable {
    /// A timetable from `start` for `plan`; `None` when the plan runs back to back.
    pub fn new(plan: &ClientPlan, start: Instant) -> Option<Timetable> {
        let rate = plan.rate_hz.filter(|r| r.is_finite() && *r > 0.0)?;
        let period = Duration::from_secs_f64(1.0 / rate);
        Some(Timetable { start, period, slot: period / plan.episodes.max(1) as u32, phase: plan.phase })
    }

    /// The due time of step `at` (a fraction of the slot) of episode `e` in round `r`.
    pub fn due(&self, r: usize, e: usize, at: f64) -> Instant {
        self.start + self.period * r as u32 + self.slot.mul_f64(e as f64 + self.phase + at)
    }

    /// Sleeps (never spins) until step `at` of episode `e` in round `r` is due.
    pub fn wait(&self, r: usize, e: usize, at: f64) {
        let due = self.due(r, e, at);
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
    }
}

/// How a case paces its queries, in words (for the report).
pub fn pacing_text(rate_hz: Option<f64>, episodes: usize) -> String {
    match rate_hz {
        None => "back to back".into(),
        Some(r) if episodes <= 1 => format!("{r} Hz, real time, one episode per client"),
        Some(r) => format!(
            "{r} Hz per episode, real time; {episodes} concurrent episodes per client staggered by {:.0} ms (to reach the query count)",
            1000.0 / r / episodes as f64
        ),
    }
}

/// The golden-ratio phase of client `i`: spread evenly, never in lockstep.
pub fn client_phase(i: usize) -> f64 {
    (i as f64 * 0.618_033_988_75).fract()
}
