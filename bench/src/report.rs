//! The report: the JSON document (`machine` + `runs`), the table on stdout and the targets.

use std::fmt::Write as _;

use sentinel_core::table::{Align, Table};
use serde::{Deserialize, Serialize};

use crate::stats::Percentiles;

/// One measured case.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Run {
    /// Config name (`pusht`, `close_box`, `push_chair`, `vla_stress`).
    pub config: String,
    /// `rust` or `python`: which client library sent the checks.
    pub client: String,
    /// Queries per second per episode; `null` when back to back.
    pub rate_hz: Option<f64>,
    /// Concurrent client processes (policies).
    pub clients: usize,
    /// Measured checks (all clients, all episodes; warm-up excluded).
    pub queries: usize,
    /// Round trip: batch written in shared memory -> verdict read.
    pub rtt_us: Option<Percentiles>,
    /// Bare iceoryx2 echo round trip, same payload, same wake-up mode, same cadence.
    pub floor_us: Option<Percentiles>,
    /// `rtt_us - floor_us`, percentile by percentile.
    pub added_us: Option<Percentiles>,
    /// The daemon's own compute time per check (from the verdicts).
    pub daemon_compute_us: Option<Percentiles>,
    /// STAC computed in the client's process: `StacWorkspace` for Rust, NumPy + scikit-learn
    /// (the authors' way) for Python.
    pub in_process_us: Option<Percentiles>,
    /// Python rows: the vectorised NumPy float32 STAC (`shared/benches/stac_numpy.py`) timed
    /// on the same pairs as `in_process_us`, interleaved with it.
    #[serde(default)]
    pub in_process_numpy_us: Option<Percentiles>,
    /// Daemon CPU time over the measured part / its wall time, percent of one core.
    pub daemon_cpu_percent: Option<f64>,
    /// sentineld's `service.wake` (and the echo's).
    pub wake: String,
    /// Whether the daemon's VLM monitor was on (frames sent, the model asked).
    #[serde(default)]
    pub vlm: bool,
    /// The daemon's `[compute] threads`.
    #[serde(default = "one")]
    pub threads: usize,
    /// Whether the daemon split this run's checks over its threads (`threads > 1` and the
    /// check's `n^2 D` at least `[compute] min_parallel_work`); false: one thread computed them.
    #[serde(default)]
    pub split: bool,
    /// Whether the client checked asynchronously (`submit` then `verdict`; `rtt_us` is then
    /// submit -> verdict ready).
    #[serde(default)]
    pub asynchronous: bool,
    /// The daemon's `[compute] precompute` (files written before it existed: on).
    #[serde(default = "yes")]
    pub precompute: bool,
    /// Asynchronous runs: how long `submit` took to return.
    #[serde(default)]
    pub submit_us: Option<Percentiles>,
    /// Concurrent episodes per client process.
    pub episodes_per_client: usize,
    /// How the queries were paced.
    pub pacing: String,
    /// Why something is missing, if it is.
    pub note: Option<String>,
}

/// The host the run was measured on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Machine {
    /// `/proc/cpuinfo` model name.
    pub cpu_model: String,
    /// Logical CPUs this process may run on.
    pub logical_cpus: usize,
    /// Total memory, GiB.
    pub memory_gib: f64,
    /// Kernel release.
    pub kernel: String,
    /// `/proc/loadavg` (1, 5, 15 min) when the run started.
    pub loadavg_start: [f64; 3],
    /// `/proc/loadavg` when it ended.
    pub loadavg_end: [f64; 3],
    /// Unix time the run started, seconds.
    pub started_unix_s: u64,
    /// Wall time of the whole run, seconds.
    pub wall_s: f64,
    /// The iceoryx2 version of every process.
    pub iceoryx2: String,
    /// The sentineld binary measured.
    pub sentineld: String,
    /// `--quick` or full.
    pub mode: String,
}

/// One target of the issue, as measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Target {
    /// What is promised.
    pub target: String,
    /// The measured value, in words.
    pub measured: String,
    /// `true` met, `false` missed, `null` not measured.
    pub met: Option<bool>,
}

/// The JSON document.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// Host facts.
    pub machine: Machine,
    /// Every case.
    pub runs: Vec<Run>,
    /// The targets against these runs.
    pub targets: Vec<Target>,
    /// The command line that produced it.
    pub command: String,
    /// What was skipped, and why.
    pub notes: Vec<String>,
}

fn one() -> usize {
    1
}

fn yes() -> bool {
    true
}

/// `sync` or `async`, and `no precompute` when the daemon ran with `[compute] precompute = false`.
pub fn mode_cell(run: &Run) -> &'static str {
    match (run.asynchronous, run.precompute) {
        (false, true) => "sync",
        (true, true) => "async",
        (false, false) => "sync, no precompute",
        (true, false) => "async, no precompute",
    }
}

fn cell(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| if v.abs() >= 100.0 { format!("{v:.0}") } else { format!("{v:.1}") })
}

fn quad(p: &Option<Percentiles>) -> [String; 4] {
    [cell(p.map(|p| p.p50)), cell(p.map(|p| p.p99)), cell(p.map(|p| p.p999)), cell(p.map(|p| p.max))]
}

/// The table printed on stdout (microseconds).
pub fn table(runs: &[Run]) -> String {
    let header = [
        "config",
        "client",
        "wake",
        "vlm",
        "thr",
        "mode",
        "rate",
        "cl",
        "ep",
        "queries",
        "rtt p50",
        "p99",
        "p99.9",
        "max",
        "floor p50",
        "p99",
        "p99.9",
        "max",
        "added p50",
        "p99",
        "p99.9",
        "compute p50",
        "p99",
        "in-proc p50",
        "p99",
        "submit p50",
        "cpu %",
    ];
    // Names and settings left-aligned, figures right-aligned.
    let mut table =
        Table::new(header.iter().enumerate().map(|(c, h)| (*h, if c < 6 { Align::Left } else { Align::Right })));
    for r in runs {
        let [a50, a99, a999, amax] = quad(&r.rtt_us);
        let [f50, f99, f999, fmax] = quad(&r.floor_us);
        let [d50, d99, d999, _] = quad(&r.added_us);
        let [c50, c99, _, _] = quad(&r.daemon_compute_us);
        let [i50, i99, _, _] = quad(&r.in_process_us);
        table
            .row([
                r.config.clone(),
                r.client.clone(),
                r.wake.clone(),
                vlm_cell(r.vlm).into(),
                r.threads.to_string(),
                mode_cell(r).into(),
                r.rate_hz.map_or("b2b".into(), |h| format!("{h} Hz")),
                r.clients.to_string(),
                r.episodes_per_client.to_string(),
                r.queries.to_string(),
                a50,
                a99,
                a999,
                amax,
                f50,
                f99,
                f999,
                fmax,
                d50,
                d99,
                d999,
                c50,
                c99,
                i50,
                i99,
                cell(r.submit_us.map(|p| p.p50)),
                cell(r.daemon_cpu_percent),
            ])
            .expect("one cell per column");
    }
    let mut out = table.render();
    for r in runs.iter().filter(|r| r.note.is_some()) {
        let _ = writeln!(out, "note ({} {} {}): {}", r.config, r.client, r.clients, r.note.as_deref().unwrap_or(""));
    }
    out
}

/// Per config, in-process STAC p50 three ways and the ratios: ours (the Rust client's
/// `StacWorkspace`, one thread, from the first Rust run that timed it), vectorised NumPy float32
/// and the authors' NumPy + scikit-learn (from the Python run). Microseconds.
pub fn in_process_table(runs: &[Run]) -> String {
    let mut configs: Vec<&str> = Vec::new();
    for r in runs {
        if !configs.contains(&r.config.as_str()) {
            configs.push(&r.config);
        }
    }
    let header = ["in-process STAC", "ours p50", "NumPy f32 p50", "NumPy / ours", "sklearn p50", "sklearn / ours"];
    let mut table =
        Table::new(header.iter().enumerate().map(|(c, h)| (*h, if c < 1 { Align::Left } else { Align::Right })));
    let ratio = |a: Option<f64>, b: Option<f64>| a.zip(b).map_or("-".into(), |(a, b)| format!("{:.1}x", a / b));
    for config in configs {
        let p50 = |client: &str, pick: fn(&Run) -> Option<Percentiles>| {
            runs.iter().filter(|r| r.config == config && r.client == client).find_map(pick).map(|p| p.p50)
        };
        let ours = p50("rust", |r| r.in_process_us);
        let numpy = p50("python", |r| r.in_process_numpy_us);
        let sklearn = p50("python", |r| r.in_process_us);
        table
            .row([config.to_string(), cell(ours), cell(numpy), ratio(numpy, ours), cell(sklearn), ratio(sklearn, ours)])
            .expect("one cell per column");
    }
    table.render()
}

/// The table in Markdown (for docs/latency.md).
pub fn markdown_table(runs: &[Run]) -> String {
    let mut out = String::from(
        "| config | client | wake | vlm | threads | mode | rate | clients | ep/client | queries | rtt p50 / p99 / p99.9 / max | floor p50 / p99 / p99.9 / max | added p50 / p99 / p99.9 | daemon compute p50 / p99 | in-process p50 / p99 | submit p50 / p99 | daemon CPU % |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in runs {
        let q = |p: &Option<Percentiles>, n: usize| quad(p)[..n].join(" / ");
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            r.config,
            r.client,
            r.wake,
            vlm_cell(r.vlm),
            r.threads,
            mode_cell(r),
            r.rate_hz.map_or("b2b".into(), |h| format!("{h} Hz")),
            r.clients,
            r.episodes_per_client,
            r.queries,
            q(&r.rtt_us, 4),
            q(&r.floor_us, 4),
            q(&r.added_us, 3),
            q(&r.daemon_compute_us, 2),
            q(&r.in_process_us, 2),
            q(&r.submit_us, 2),
            cell(r.daemon_cpu_percent)
        );
    }
    out
}

fn vlm_cell(on: bool) -> &'static str {
    if on { "on" } else { "off" }
}

/// The event-driven 10 Hz run of `config` with `threads` compute threads, sync or async,
/// one client, VLM off (the targets are about STAC's part), precompute on (the default).
fn find_variant<'a>(
    runs: &'a [Run],
    config: &str,
    client: &str,
    threads: usize,
    asynchronous: bool,
) -> Option<&'a Run> {
    runs.iter().find(|r| {
        !r.vlm
            && r.threads == threads
            && r.asynchronous == asynchronous
            && r.precompute
            && r.config == config
            && r.client == client
            && r.clients == 1
            && r.wake == "event"
            && r.rate_hz.is_some_and(|h| (h - 10.0).abs() < 1e-9)
            && r.added_us.is_some()
    })
}

/// The paper's three configs: the latency targets are theirs.
const PAPER_CONFIGS: [&str; 3] = ["pusht", "close_box", "push_chair"];
/// Every config the bench knows.
const ALL_CONFIGS: [&str; 4] = ["pusht", "close_box", "push_chair", "vla_stress"];

/// Issue 24's targets, evaluated on the event-driven, single-client 10 Hz runs (both thread
/// counts, Rust and Python clients where measured; the issue judges the Rust client at the
/// default config). The in-process and offline targets are other tools' (named in the line).
pub fn targets(runs: &[Run]) -> Vec<Target> {
    let mut out = Vec::new();
    for client in ["rust", "python"] {
        for threads in [1, 2] {
            for config in PAPER_CONFIGS {
                let run = find_variant(runs, config, client, threads, false);
                out.push(Target {
                    target: format!("{config}, {client} client, {threads} thread(s), 10 Hz, sync: added p99 < 1000 us"),
                    measured: run
                        .and_then(|r| r.added_us)
                        .map_or("not measured".into(), |a| format!("{:.0} us", a.p99)),
                    met: run.and_then(|r| r.added_us).map(|a| a.p99 < 1000.0),
                });
            }
            for config in ALL_CONFIGS {
                let run = find_variant(runs, config, client, threads, true);
                let (submit, rtt) = (run.and_then(|r| r.submit_us), run.and_then(|r| r.rtt_us));
                let paper = PAPER_CONFIGS.contains(&config);
                out.push(Target {
                    target: if paper {
                        format!(
                            "{config}, {client} client, {threads} thread(s), 10 Hz, async: submit p50 <= 30 us, \
                             verdict ready p99 < 1000 us after submit"
                        )
                    } else {
                        format!("{config}, {client} client, {threads} thread(s), 10 Hz, async: submit p50 <= 30 us")
                    },
                    measured: match (submit, rtt) {
                        (Some(s), Some(t)) => format!("submit p50 {:.1} us, verdict ready p99 {:.0} us", s.p50, t.p99),
                        _ => "not measured".into(),
                    },
                    met: submit.zip(rtt).map(|(s, t)| s.p50 <= 30.0 && (!paper || t.p99 < 1000.0)),
                });
            }
        }
    }
    // Two threads never worse than one: the round trip's p50 and p99, row against row.
    for client in ["rust", "python"] {
        for asynchronous in [false, true] {
            for config in ALL_CONFIGS {
                let rtt = |threads| find_variant(runs, config, client, threads, asynchronous).and_then(|r| r.rtt_us);
                let mode = if asynchronous { "async" } else { "sync" };
                out.push(Target {
                    target: format!(
                        "{config}, {client} client, 10 Hz, {mode}: 2 threads never worse than 1 (round trip p50 and p99)"
                    ),
                    measured: rtt(1).zip(rtt(2)).map_or("not measured".into(), |(one, two)| {
                        let split = find_variant(runs, config, client, 2, asynchronous).is_some_and(|r| r.split);
                        let path = if split {
                            ""
                        } else {
                            " (not split: under 128 pooled samples or [compute] min_parallel_work, both rows \
                             compute on one thread, so the difference is the machine's noise)"
                        };
                        format!(
                            "p50 {:.0} -> {:.0} us, p99 {:.0} -> {:.0} us{path}",
                            one.p50, two.p50, one.p99, two.p99
                        )
                    }),
                    met: rtt(1).zip(rtt(2)).map(|(one, two)| two.p50 <= one.p50 && two.p99 <= one.p99),
                });
            }
        }
    }
    for (target, measured_by) in [
        (
            "one thread, in process: every shape <= 2x its compute floor (pusht, push_chair, D = 256, D = 800)",
            "cargo bench -p sentinel-core --bench stac",
        ),
        ("sentinel score, whole process: >= 100x the scikit-learn path on the same episode", "docs/offline-tools.md"),
        (
            "exactness: NumPy reference at 1e-4, bit-identical across thread counts",
            "scripts/test-python.sh, shared/tests/stac_threads.rs",
        ),
    ] {
        out.push(Target { target: target.into(), measured: format!("not measured here ({measured_by})"), met: None });
    }
    out
}

/// The targets as text lines.
pub fn targets_text(targets: &[Target]) -> String {
    let mut out = String::new();
    for t in targets {
        let mark = match t.met {
            Some(true) => "met   ",
            Some(false) => "MISSED",
            None => "n/a   ",
        };
        let _ = writeln!(out, "[{mark}] {} -- {}", t.target, t.measured);
    }
    out
}
