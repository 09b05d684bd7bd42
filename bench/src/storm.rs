//! The storm cases of issue 21 (many policies, one daemon): an **end storm** (N client
//! processes check at 10 Hz; `leave` of them END, close and exit at once while the others keep
//! checking) and a **join burst** (`join` processes start at once, each makes a few checks).
//!
//! Every client is a separate process (this binary re-run as `storm-client`) with the
//! client's default 2 s timeout; each reports every check (send time, round trip, or the
//! error) as one JSON line at its end. The figures are printed as percentiles and written as
//! JSON; the counts (timeouts, errors, lost checks) are what the suite's test asserts.
//!
//! `sentinel-bench storm --clients 64 --leave 32 --join 64` (release binaries; docs/latency.md)

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result, bail};
use sentinel_client::{ClientError, ConnectOptions, EpisodeSpec, Monitor};
use serde::{Deserialize, Serialize};

use crate::echo::WakeMode;
use crate::stats::Percentiles;

/// pusht's shape: B, h, k, |A|.
pub const PUSHT: (usize, usize, usize, usize) = (256, 16, 8, 2);

/// Settings of a storm run.
#[derive(Debug, Clone)]
pub struct StormOptions {
    /// The daemon binary.
    pub sentineld: PathBuf,
    /// Clients of the end storm (0: no end storm).
    pub clients: usize,
    /// How many of them END and exit at once.
    pub leave: usize,
    /// Processes of the join burst (0: no join burst).
    pub join: usize,
    /// Checks per joining process.
    pub join_checks: usize,
    /// Seconds of steady state before the leave.
    pub steady_s: f64,
    /// Seconds the survivors keep checking after the leave.
    pub after_s: f64,
    /// Check rate per client.
    pub rate_hz: f64,
    /// Record episodes (`[recording] dir` in the work folder).
    pub record: bool,
    /// `[service] nice` of the daemon (None: the shipped default).
    pub nice: Option<i32>,
    /// Where the JSON summary goes (None: not written).
    pub out: Option<PathBuf>,
}

/// One check as a client saw it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckSample {
    /// When it was sent, µs since the Unix epoch.
    pub sent_us: u64,
    /// Round trip, µs (until the verdict or the error).
    pub rtt_us: u64,
    /// The error, if the check failed.
    pub error: Option<String>,
    /// Whether the error is a timeout/unavailable daemon.
    pub timeout: bool,
}

/// What one client process reports at its end.
#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct ClientReport {
    /// The process's index.
    pub index: usize,
    /// Connect + BEGIN time, µs (None: it failed).
    pub join_us: Option<u64>,
    /// Every check.
    pub checks: Vec<CheckSample>,
    /// Verdicts whose query index was not the one sent (lost or misdelivered checks).
    pub lost: usize,
    /// An error outside the checks (connect, BEGIN, END).
    pub error: Option<String>,
}

/// Summary of a set of checks.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Tally {
    /// Checks sent.
    pub checks: usize,
    /// Checks that timed out (`Unavailable`).
    pub timeouts: usize,
    /// Other failed checks.
    pub errors: usize,
    /// Verdicts for another query index.
    pub lost: usize,
    /// Round trips of the answered checks, ms.
    pub rtt_ms: Option<Percentiles>,
}

impl Tally {
    fn of<'a>(samples: impl Iterator<Item = &'a CheckSample>, lost: usize) -> Tally {
        let (mut checks, mut timeouts, mut errors, mut rtt) = (0, 0, 0, Vec::new());
        for s in samples {
            checks += 1;
            match (&s.error, s.timeout) {
                (None, _) => rtt.push(s.rtt_us as f64 / 1000.0),
                (Some(_), true) => timeouts += 1,
                (Some(_), false) => errors += 1,
            }
        }
        Tally { checks, timeouts, errors, lost, rtt_ms: Percentiles::of(&rtt) }
    }

    fn line(&self, what: &str) -> String {
        let p = self.rtt_ms.map_or("no answers".to_owned(), |p| {
            format!("p50 {:.1} ms, p99 {:.1} ms, p99.9 {:.1} ms, max {:.1} ms", p.p50, p.p99, p.p999, p.max)
        });
        format!(
            "{what}: {} checks, {} timeouts, {} errors, {} lost; round trip {p}",
            self.checks, self.timeouts, self.errors, self.lost
        )
    }
}

/// The results of a storm run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StormReport {
    /// CPU model of the machine.
    pub cpu: String,
    /// Logical CPUs.
    pub cpus: usize,
    /// The command line.
    pub command: String,
    /// Recording on.
    pub record: bool,
    /// The daemon's `[service] nice`.
    pub nice: Option<i32>,
    /// End storm: clients, leavers.
    pub clients: usize,
    /// Leavers.
    pub leave: usize,
    /// Every client's checks from when all had made 5 checks until the leave.
    pub steady: Option<Tally>,
    /// The survivors' checks sent after the leave.
    pub after_leave: Option<Tally>,
    /// Client-side errors outside checks in the end storm (connect, BEGIN, END).
    pub storm_client_errors: usize,
    /// Join burst: processes.
    pub join: usize,
    /// Every check of the joining processes.
    pub join_checks: Option<Tally>,
    /// Connect + BEGIN of the joining processes, ms.
    pub join_connect_ms: Option<Percentiles>,
    /// Joining processes that failed outside checks (connect, BEGIN, END).
    pub join_client_errors: usize,
    /// The daemon's RSS, KiB: idle before the first client, its peak (VmHWM), and 2 s after
    /// the last client left.
    pub daemon_rss_kib: RssKib,
}

/// The daemon's resident memory at three moments, KiB.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, Default)]
pub struct RssKib {
    /// Before the first client.
    pub idle: u64,
    /// The peak (`VmHWM`).
    pub peak: u64,
    /// 2 s after the last client left.
    pub after: u64,
}

fn now_us() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_micros() as u64)
}

/// The body of a `storm-client` process: connect, BEGIN, check at `rate_hz` until `checks`
/// are made (0: until a line `END` or the end of stdin), END, close, print the report.
pub fn run_client(prefix: &str, index: usize, checks: usize, rate_hz: f64) -> Result<()> {
    let (b, h, k, a) = PUSHT;
    let mut report = ClientReport { index, ..ClientReport::default() };
    let stop = Arc::new(AtomicBool::new(false));
    if checks == 0 {
        let s = stop.clone();
        std::thread::spawn(move || {
            for line in std::io::stdin().lock().lines() {
                if line.map_or(true, |l| l.trim() == "END") {
                    break;
                }
            }
            s.store(true, Ordering::Relaxed);
        });
    }
    let started = Instant::now();
    let result = (|| -> Result<(), ClientError> {
        let options = ConnectOptions { initial_payload_len: b * h * a, ..ConnectOptions::with_prefix(prefix) };
        let monitor = Monitor::connect(options)?;
        let mut spec = EpisodeSpec::new("storm", h, k, b, a);
        spec.rate_hz = Some(rate_hz);
        let mut episode = monitor.begin(spec)?;
        report.join_us = Some(started.elapsed().as_micros() as u64);
        let period = Duration::from_secs_f64(1.0 / rate_hz);
        let mut next = Instant::now();
        let mut q = 0usize;
        let mut state = (index as u32).wrapping_mul(2_654_435_761).max(1);
        while (checks == 0 && !stop.load(Ordering::Relaxed)) || (checks > 0 && q < checks) {
            let now = Instant::now();
            if next > now {
                std::thread::sleep(next - now);
            }
            next += period;
            let mut buffer = episode.loan(false)?;
            for (i, x) in buffer.batch_mut().iter_mut().enumerate() {
                // xorshift noise around a smooth trajectory: cheap, deterministic per client.
                state ^= state << 13;
                state ^= state >> 17;
                state ^= state << 5;
                let t = ((q * k + (i / a) % h) as f32) * 0.1;
                *x = t.sin() + (state as f32 / u32::MAX as f32 - 0.5) * 0.1;
            }
            let sent_us = now_us();
            let sent = Instant::now();
            let expected = episode.next_query();
            let outcome = episode.check(buffer);
            let rtt_us = sent.elapsed().as_micros() as u64;
            let (error, timeout) = match outcome {
                Ok(v) => {
                    if v.query_index != expected {
                        report.lost += 1;
                    }
                    (None, false)
                }
                Err(e) => {
                    let timeout = matches!(e, ClientError::Unavailable(_));
                    (Some(e.to_string()), timeout)
                }
            };
            report.checks.push(CheckSample { sent_us, rtt_us, error, timeout });
            q += 1;
            if q == 5 {
                println!("READY");
                let _ = std::io::stdout().flush();
            }
        }
        episode.end(Some(true))?;
        drop(monitor);
        Ok(())
    })();
    if let Err(e) = result {
        report.error = Some(e.to_string());
    }
    println!("REPORT {}", serde_json::to_string(&report)?);
    std::io::stdout().flush()?;
    Ok(())
}

/// A running storm client.
struct StormChild {
    child: Child,
    stdin: Option<ChildStdin>,
    lines: std::io::Lines<BufReader<std::process::ChildStdout>>,
}

impl StormChild {
    fn spawn(prefix: &str, index: usize, checks: usize, rate_hz: f64) -> Result<StormChild> {
        let mut child = Command::new(std::env::current_exe()?)
            .args(["storm-client", "--prefix", prefix, "--index", &index.to_string()])
            .args(["--checks", &checks.to_string(), "--rate-hz", &rate_hz.to_string()])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .context("starting a storm client")?;
        let stdin = child.stdin.take();
        let lines = BufReader::new(child.stdout.take().expect("piped")).lines();
        Ok(StormChild { child, stdin, lines })
    }

    fn wait_ready(&mut self) -> Result<()> {
        for line in self.lines.by_ref() {
            let line = line?;
            if line.trim() == "READY" {
                return Ok(());
            }
            if let Some(report) = line.strip_prefix("REPORT ") {
                bail!("a storm client ended before READY: {report}");
            }
        }
        bail!("a storm client closed its output before READY")
    }

    fn tell_end(&mut self) {
        if let Some(mut stdin) = self.stdin.take() {
            let _ = writeln!(stdin, "END");
        }
    }

    fn report(mut self) -> Result<ClientReport> {
        self.tell_end();
        let mut found = None;
        for line in self.lines.by_ref() {
            if let Some(json) = line?.strip_prefix("REPORT ") {
                found = Some(serde_json::from_str(json)?);
            }
        }
        let status = self.child.wait()?;
        match found {
            Some(report) if status.success() => Ok(report),
            _ => bail!("a storm client ended without its report ({status})"),
        }
    }
}

impl Drop for StormChild {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// `VmHWM` and `VmRSS` of `pid`, KiB.
fn rss_kib(pid: u32) -> (u64, u64) {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let field = |name: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.split_whitespace().next()?.parse().ok())
            .unwrap_or(0)
    };
    (field("VmHWM:"), field("VmRSS:"))
}

/// Runs the storm cases against a fresh daemon; prints and returns the figures.
pub fn run(options: &StormOptions, work: &Path) -> Result<StormReport> {
    let prefix = crate::processes::unique_prefix("storm");
    let mut config = crate::processes::daemon_config(&prefix, WakeMode::Event, None);
    config.service.max_clients = Some(((options.clients.max(options.join)) + 16).max(128));
    if options.record {
        config.recording.dir = Some(work.join("rec"));
    }
    if let Some(nice) = options.nice {
        config.merge_toml(&format!("[service]\nnice = {nice}\n"))?;
    }
    let mut daemon =
        sentinel_launcher::Launch::new(config, work).binary(&options.sentineld).start(Duration::from_secs(20))?;
    let machine = crate::machine::describe(&options.sentineld.display().to_string(), "storm");
    let mut report = StormReport {
        cpu: machine.cpu_model,
        cpus: machine.logical_cpus,
        command: std::env::args().collect::<Vec<_>>().join(" "),
        record: options.record,
        nice: options.nice,
        clients: options.clients,
        leave: options.leave,
        steady: None,
        after_leave: None,
        storm_client_errors: 0,
        join: options.join,
        join_checks: None,
        join_connect_ms: None,
        join_client_errors: 0,
        daemon_rss_kib: RssKib { idle: rss_kib(daemon.child.id()).1, ..RssKib::default() },
    };
    println!("storm on {} ({} logical CPUs), recording {}", report.cpu, report.cpus, options.record);

    if options.clients > 0 {
        let mut children = Vec::with_capacity(options.clients);
        for i in 0..options.clients {
            children.push(StormChild::spawn(&prefix, i, 0, options.rate_hz)?);
        }
        for c in &mut children {
            c.wait_ready()?;
        }
        // Steady state: from when every client has made 5 checks (the start-up is a join burst).
        let steady_from = now_us();
        std::thread::sleep(Duration::from_secs_f64(options.steady_s));
        let leave_at = now_us();
        let survivors = children.split_off(options.leave.min(children.len()));
        // Every leaver is told at once, then reaped.
        let mut leavers = children;
        for c in &mut leavers {
            c.tell_end();
        }
        let mut reports = Vec::new();
        for c in leavers {
            reports.push(c.report()?);
        }
        std::thread::sleep(Duration::from_secs_f64(options.after_s));
        let survivor_start = reports.len();
        for c in survivors {
            reports.push(c.report()?);
        }
        let steady =
            reports.iter().flat_map(|r| r.checks.iter()).filter(|s| (steady_from..leave_at).contains(&s.sent_us));
        let lost: usize = reports.iter().map(|r| r.lost).sum();
        report.steady = Some(Tally::of(steady, 0));
        let after = reports[survivor_start..].iter().flat_map(|r| r.checks.iter()).filter(|s| s.sent_us >= leave_at);
        report.after_leave = Some(Tally::of(after, lost));
        report.storm_client_errors = reports.iter().filter(|r| r.error.is_some()).count();
        for r in reports.iter().filter(|r| r.error.is_some()) {
            eprintln!("storm client {}: {}", r.index, r.error.as_deref().unwrap_or_default());
        }
        for s in reports.iter().flat_map(|r| r.checks.iter()).filter_map(|s| s.error.as_deref()).take(5) {
            eprintln!("a failed check: {s}");
        }
        println!(
            "end storm, {} clients at {} Hz, {} END and exit at once:",
            options.clients, options.rate_hz, options.leave
        );
        println!("  {}", report.steady.as_ref().expect("set").line("steady state (all clients)"));
        println!("  {}", report.after_leave.as_ref().expect("set").line("survivors after the leave"));
    }

    if options.join > 0 {
        let mut children = Vec::with_capacity(options.join);
        for i in 0..options.join {
            children.push(StormChild::spawn(&prefix, 10_000 + i, options.join_checks, options.rate_hz)?);
        }
        let mut reports = Vec::new();
        for c in children {
            reports.push(c.report()?);
        }
        let lost = reports.iter().map(|r| r.lost).sum();
        report.join_checks = Some(Tally::of(reports.iter().flat_map(|r| r.checks.iter()), lost));
        let joins: Vec<f64> = reports.iter().filter_map(|r| r.join_us).map(|us| us as f64 / 1000.0).collect();
        report.join_connect_ms = Percentiles::of(&joins);
        report.join_client_errors = reports.iter().filter(|r| r.error.is_some()).count();
        for r in reports.iter().filter(|r| r.error.is_some()) {
            eprintln!("joining client {}: {}", r.index, r.error.as_deref().unwrap_or_default());
        }
        println!("join burst, {} processes at once, {} checks each:", options.join, options.join_checks);
        println!("  {}", report.join_checks.as_ref().expect("set").line("checks"));
        if let Some(p) = report.join_connect_ms {
            println!(
                "  connect + BEGIN: p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms; {} failed",
                p.p50, p.p99, p.max, report.join_client_errors
            );
        }
    }
    crate::processes::ensure_running(&mut daemon)?;
    // The liveness thread notices the clients left (and gives memory back) within a period.
    std::thread::sleep(Duration::from_secs(2));
    let (peak, after) = rss_kib(daemon.child.id());
    report.daemon_rss_kib.peak = peak;
    report.daemon_rss_kib.after = after;
    let rss = report.daemon_rss_kib;
    println!("  daemon RSS: idle {} KiB, peak {} KiB, 2 s after the last client {} KiB", rss.idle, rss.peak, rss.after);
    if let Some(out) = &options.out {
        if let Some(parent) = out.parent() {
            std::fs::create_dir_all(parent)?;
        }
        std::fs::write(out, serde_json::to_string_pretty(&report)?).with_context(|| out.display().to_string())?;
    }
    daemon.stop();
    Ok(report)
}
