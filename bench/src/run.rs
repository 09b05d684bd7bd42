//! The harness: which cases run, and running one case (daemon, echo server, client processes,
//! CPU accounting) into a [`Run`].

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};

use crate::configs::BenchConfig;
use crate::echo::WakeMode;
use crate::observer::{Observer, ObserverMode};
use crate::plan::{ClientPlan, ClientSamples, client_phase, pacing_text};
use crate::plot::Panel;
use crate::processes::{self, ClientProcess};
use crate::report::{Report, Run};
use crate::stats::Percentiles;
use crate::{machine, pool, python, report};
use sentinel_launcher::{Daemon, Launch};
use sentinel_vlm::local_provider::{ANSWER_OK, LocalVlmProvider};

/// Which wake-up modes run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum WakeSelection {
    /// Everything event-driven; the full run adds one busy-polling pusht case.
    Default,
    /// Everything event-driven.
    Event,
    /// Everything busy-polling.
    #[value(name = "busy_poll")]
    BusyPoll,
    /// The whole matrix in both modes.
    Both,
}

/// What the harness runs.
#[derive(Debug, Clone)]
pub struct Options {
    /// The short run (under a minute).
    pub quick: bool,
    /// Configs to run.
    pub configs: Vec<String>,
    /// Concurrent client counts at the paced rate (1 runs for every config, more for pusht).
    pub clients: Vec<usize>,
    /// Wake-up modes.
    pub wake: WakeSelection,
    /// Measured queries per episode (overrides the mode's default for every case).
    pub queries: Option<usize>,
    /// Concurrent episodes of the single-client paced cases.
    pub episodes: Option<usize>,
    /// The paced rate, Hz.
    pub rate_hz: f64,
    /// Also run back to back.
    pub back_to_back: bool,
    /// The sentineld binary.
    pub sentineld: PathBuf,
    /// Python interpreter (`None`: `<repo>/.venv/bin/python`).
    pub python: Option<PathBuf>,
    /// Skip everything Python.
    pub no_python: bool,
    /// The JSON output.
    pub out: PathBuf,
    /// Write the CDF plots.
    pub plot: bool,
    /// Also run pusht at the paced rate with the VLM monitor on (a local model server).
    pub vlm: bool,
    /// Keep the work folder (per-client samples, daemon configs and logs) instead of deleting it.
    pub keep_work: bool,
    /// More sentineld TOML merged into every case's daemon config (`--daemon-toml`).
    pub daemon_toml: Option<String>,
    /// Also run pusht paced beside stopped, spinning and refreshing observers of the event stream.
    pub observers: bool,
    /// The command line, for the report.
    pub command: String,
}

/// Which client library drives a case.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClientKind {
    /// `sentinel_client`, this binary's client mode.
    Rust,
    /// The Python client, through `bench/latency_python.py`.
    Python,
}

impl ClientKind {
    fn name(self) -> &'static str {
        match self {
            ClientKind::Rust => "rust",
            ClientKind::Python => "python",
        }
    }
}

/// One case of the matrix.
#[derive(Debug, Clone)]
pub struct Case {
    /// Shape and settings.
    pub config: BenchConfig,
    /// Client library.
    pub client: ClientKind,
    /// Paced rate, `None`: back to back.
    pub rate_hz: Option<f64>,
    /// Client processes.
    pub clients: usize,
    /// Episodes per client.
    pub episodes: usize,
    /// Measured queries per episode.
    pub queries: usize,
    /// Wake-up mode of the daemon and the echo.
    pub wake: WakeMode,
    /// The daemon's VLM monitor is on (asking a local model server) and the client publishes
    /// a camera frame before every check.
    pub vlm: bool,
    /// The daemon's `[compute] threads`.
    pub threads: usize,
    /// The client checks asynchronously (`submit`, then `verdict`).
    pub asynchronous: bool,
    /// The daemon's `[compute] precompute` (idle loop time prepares each episode's next check).
    pub precompute: bool,
    /// An observer of the daemon's event stream running beside the case (`--observers`).
    pub observer: Option<ObserverMode>,
}

/// The `[compute] threads` and sync / async variants every config runs in, Rust and Python.
pub const VARIANTS: [(usize, bool); 4] = [(1, false), (1, true), (2, false), (2, true)];

/// How long the local model server takes to answer (a hosted VLM takes seconds).
const VLM_ANSWER_LATENCY: Duration = Duration::from_secs(1);
/// Frames of the episode's video sent per VLM request.
const VLM_MAX_FRAMES: usize = 16;

/// Warm-up queries per episode (query 0 computes no distance; the first loans map memory).
const WARMUP: usize = 3;
/// Queries a paced 10 Hz case must reach in the full run.
const FULL_QUERIES: usize = 3000;

/// The matrix of cases for `options` (Python cases are added by [`run`] when possible).
pub fn plan_cases(options: &Options) -> Result<Vec<Case>> {
    let configs: Vec<BenchConfig> = options.configs.iter().map(|c| BenchConfig::by_name(c)).collect::<Result<_>>()?;
    let rate = Some(options.rate_hz);
    let episodes = options.episodes.unwrap_or(5);
    let paced_queries = |clients: usize| {
        options.queries.unwrap_or(if options.quick {
            20
        } else {
            FULL_QUERIES.div_ceil(clients * episodes.max(1)).max(100)
        })
    };
    let wakes: &[WakeMode] = match options.wake {
        WakeSelection::Default | WakeSelection::Event => &[WakeMode::Event],
        WakeSelection::BusyPoll => &[WakeMode::BusyPoll],
        WakeSelection::Both => &[WakeMode::Event, WakeMode::BusyPoll],
    };
    let crowd = configs.iter().find(|c| c.name == "pusht").or(configs.first()).cloned();
    let rust = |config: &BenchConfig, rate_hz, clients, episodes, queries, wake| Case {
        config: config.clone(),
        client: ClientKind::Rust,
        rate_hz,
        clients,
        episodes,
        queries,
        wake,
        vlm: false,
        threads: 1,
        asynchronous: false,
        precompute: true,
        observer: None,
    };
    let mut cases = Vec::new();
    for &wake in wakes {
        for config in &configs {
            for (threads, asynchronous) in VARIANTS {
                let case = rust(config, rate, 1, episodes, paced_queries(1), wake);
                cases.push(Case { threads, asynchronous, ..case });
            }
        }
        if options.back_to_back {
            for config in &configs {
                let queries = options.queries.unwrap_or(if options.quick { 100 } else { FULL_QUERIES });
                cases.push(rust(config, None, 1, 1, queries, wake));
            }
        }
        if let Some(config) = &crowd {
            for &n in options.clients.iter().filter(|&&n| n > 1) {
                let queries =
                    options.queries.unwrap_or(if options.quick { 20 } else { FULL_QUERIES.div_ceil(n).max(100) });
                // Many episodes: the precompute's extra CPU shows in the daemon's share of a core.
                for precompute in [true, false] {
                    cases.push(Case { precompute, ..rust(config, rate, n, 1, queries, wake) });
                }
            }
        }
    }
    // VLM on, beside the same case with it off: pusht, one client, paced, event-driven.
    if options.vlm
        && options.wake != WakeSelection::BusyPoll
        && let Some(config) = &crowd
    {
        cases.push(Case { vlm: true, ..rust(config, rate, 1, episodes, paced_queries(1), WakeMode::Event) });
    }
    if options.wake == WakeSelection::Default
        && !options.quick
        && let Some(config) = &crowd
    {
        cases.push(rust(config, rate, 1, episodes, paced_queries(1), WakeMode::BusyPoll));
    }
    // Issue 23's target: pusht, one client, paced, beside a stopped, a spinning and a
    // `sentinel top`-like observer of the event stream, each after a case with none, so rows
    // of one run compare.
    if options.observers
        && let Some(config) = &crowd
    {
        for observer in [ObserverMode::Stopped, ObserverMode::Spinning, ObserverMode::Refreshing] {
            let case = rust(config, rate, 1, episodes, paced_queries(1), WakeMode::Event);
            cases.push(case.clone());
            cases.push(Case { observer: Some(observer), ..case });
        }
    }
    Ok(cases)
}

/// Everything measured in one case, all clients merged.
#[derive(Debug, Default)]
struct Merged {
    samples: ClientSamples,
    cpu_percent: Option<f64>,
    note: Option<String>,
    /// What the local model server saw, for VLM-on cases.
    vlm: Option<String>,
}

impl Merged {
    fn add(&mut self, s: ClientSamples) {
        self.samples.rtt_us.extend(s.rtt_us);
        self.samples.compute_us.extend(s.compute_us);
        self.samples.floor_us.extend(s.floor_us);
        self.samples.in_process_us.extend(s.in_process_us);
        self.samples.submit_us.extend(s.submit_us);
    }
}

struct Spawned {
    process: ClientProcess,
    out: PathBuf,
}

/// Writes client `index`'s plan into `dir` and starts it.
fn spawn_client(kind: ClientKind, plan: ClientPlan, dir: &Path, python: Option<&Path>) -> Result<Spawned> {
    let plan_path = dir.join(format!("client-{}-{}.json", kind.name(), plan.client_index));
    std::fs::write(&plan_path, serde_json::to_string_pretty(&plan)?)?;
    let plan_arg = plan_path.to_string_lossy().into_owned();
    let what = format!("{} client {}", kind.name(), plan.client_index);
    let process = match kind {
        ClientKind::Rust => ClientProcess::spawn(&std::env::current_exe()?, &["client", "--plan", &plan_arg], what)?,
        ClientKind::Python => {
            let python = python.context("no Python interpreter")?;
            let script = python::script().to_string_lossy().into_owned();
            ClientProcess::spawn(python, &[&script, "--client", &plan_arg], what)?
        }
    };
    Ok(Spawned { process, out: plan.out })
}

/// Starts the clients one after the other (each once the previous printed READY: with many
/// clients joining at the same moment, sentineld was seen to never answer some of them, see
/// docs/latency.md), starts them together, waits for the end, and measures the daemon's CPU
/// share over the measured part.
fn run_clients(
    specs: Vec<(ClientKind, ClientPlan)>,
    dir: &Path,
    python: Option<&Path>,
    daemon: Option<&mut Daemon>,
    budget: Duration,
) -> Result<Merged> {
    let mut clients = Vec::with_capacity(specs.len());
    for (kind, plan) in specs {
        let mut client = spawn_client(kind, plan, dir, python)?;
        client.process.wait_ready()?;
        clients.push(client);
    }
    let mut daemon = daemon;
    if let Some(d) = daemon.as_deref_mut() {
        processes::ensure_running(d)?;
    }
    let cpu_start = daemon.as_deref().map(|d| processes::cpu_seconds(d.pid())).transpose()?;
    let start = Instant::now();
    for c in &mut clients {
        c.process.go()?;
    }
    // The measured part ends when every client said DONE (or failed); ending the episodes
    // and leaving are not part of it. A client that fails before DONE is left out, one that
    // fails after it (a lost END) keeps its samples; both are counted in the note.
    let mut done = vec![false; clients.len()];
    for (c, d) in clients.iter_mut().zip(&mut done) {
        *d = c.process.wait_done().is_ok();
    }
    let wall = start.elapsed().as_secs_f64();
    let cpu_end = daemon.as_deref().map(|d| processes::cpu_seconds(d.pid())).transpose()?;
    let mut failures = Vec::new();
    for c in &mut clients {
        if let Err(e) = c.process.finish(budget) {
            failures.push(format!("{e:#}"));
        }
    }
    let measured = done.iter().filter(|d| **d).count();
    if measured == 0 {
        bail!("no client finished its measured part; first failure: {}", failures.first().map_or("-", |f| f.as_str()));
    }
    let mut merged = Merged::default();
    if let Some(first) = failures.first() {
        merged.note = Some(format!(
            "{} of {} client processes failed, {} of them before the end of the measured part \
             (left out), the others afterwards (kept); first: {first}",
            failures.len(),
            clients.len(),
            clients.len() - measured
        ));
    }
    if let (Some(after), Some(before)) = (cpu_end, cpu_start) {
        merged.cpu_percent = Some(100.0 * (after - before) / wall.max(1e-9));
    }
    for (c, _) in clients.into_iter().zip(done).filter(|(_, d)| *d) {
        let text = std::fs::read_to_string(&c.out).with_context(|| format!("reading {}", c.out.display()))?;
        merged.add(serde_json::from_str(&text).with_context(|| format!("parsing {}", c.out.display()))?);
    }
    Ok(merged)
}

/// Runs one case in `dir` with the batch pool `pool`.
fn run_case(case: &Case, options: &Options, pool: &Path, dir: &Path, python: Option<&Path>) -> Result<Merged> {
    let prefix = processes::unique_prefix(&case.config.name);
    let plan = |index: usize, sentinel: bool, echo: bool, in_process: bool, phase: f64| ClientPlan {
        frames: sentinel && case.vlm,
        asynchronous: sentinel && case.asynchronous,
        prefix: prefix.clone(),
        client_index: index,
        config: case.config.clone(),
        pool: pool.to_path_buf(),
        episodes: case.episodes,
        queries: case.queries,
        warmup: WARMUP,
        rate_hz: case.rate_hz,
        phase,
        sentinel,
        echo,
        in_process,
        timeout_s: 10.0,
        out: dir.join(format!("samples-{index}-{}.json", u8::from(sentinel))),
    };
    let budget = match case.rate_hz {
        Some(r) => Duration::from_secs_f64((case.queries as f64 + 1.0) / r + 60.0),
        None => Duration::from_secs(900),
    };
    let daemon_dir = dir.join("daemon");
    std::fs::create_dir_all(&daemon_dir)?;
    // With the VLM on, a local model server answers the daemon's requests.
    let provider = if case.vlm {
        let provider = LocalVlmProvider::start(VLM_ANSWER_LATENCY, ANSWER_OK).context("starting the local VLM")?;
        // The busiest schedule: every query asks while none of the episode's requests is in flight.
        let config = format!(
            "{}[retry]\ntimeout_s = 30\nretries = 0\n[limits]\nmax_concurrent = 64\nrequests_per_minute = 100000\n\
             [task]\nschedule = \"every_query\"\ncalls_per_episode = 100000\nmax_frames = {VLM_MAX_FRAMES}\n",
            provider.provider_toml()
        );
        std::fs::write(daemon_dir.join("vlm.toml"), config)?;
        Some(provider)
    } else {
        None
    };
    let vlm_config = provider.as_ref().map(|_| daemon_dir.join("vlm.toml"));
    let start_daemon = || -> Result<Daemon> {
        let mut config = processes::daemon_config(&prefix, case.wake, vlm_config.as_deref());
        config.merge_toml(&format!("[compute]\nthreads = {}\nprecompute = {}\n", case.threads, case.precompute))?;
        if let Some(extra) = &options.daemon_toml {
            config.merge_toml(extra).context("--daemon-toml")?;
        }
        Ok(Launch::new(config, &daemon_dir).binary(&options.sentineld).spawn()?)
    };
    let with_log = |e: anyhow::Error| e.context(format!("sentineld log:\n{}", processes::daemon_log(&daemon_dir)));

    let mut merged = match (case.client, case.wake) {
        (ClientKind::Rust, WakeMode::Event) => {
            let mut daemon = start_daemon()?;
            let _observer = match case.observer {
                Some(mode) => {
                    let mut observer = Observer::start(&prefix, mode)?;
                    observer.settle()?;
                    Some(observer)
                }
                None => None,
            };
            let _echo = processes::start_echo(&prefix, case.wake, case.clients)?;
            let specs =
                (0..case.clients).map(|i| (ClientKind::Rust, plan(i, true, true, i == 0, client_phase(i)))).collect();
            run_clients(specs, dir, None, Some(&mut daemon), budget).map_err(with_log)
        }
        (ClientKind::Rust, WakeMode::BusyPoll) => {
            // Two spinning servers would starve everything on a small machine: the floor
            // (and the in-process STAC) first, then the daemon, each alone.
            let floor = {
                let _echo = processes::start_echo(&prefix, case.wake, case.clients)?;
                let specs = (0..case.clients)
                    .map(|i| (ClientKind::Rust, plan(i, false, true, i == 0, client_phase(i))))
                    .collect();
                run_clients(specs, dir, None, None, budget)?
            };
            let mut daemon = start_daemon()?;
            let specs =
                (0..case.clients).map(|i| (ClientKind::Rust, plan(i, true, false, false, client_phase(i)))).collect();
            let mut merged = run_clients(specs, dir, None, Some(&mut daemon), budget).map_err(with_log)?;
            merged.note = merged.note.or(floor.note);
            merged.samples.floor_us = floor.samples.floor_us;
            merged.samples.in_process_us = floor.samples.in_process_us;
            Ok(merged)
        }
        (ClientKind::Python, wake) => {
            if wake != WakeMode::Event {
                bail!("Python cases run event-driven only");
            }
            let mut daemon = start_daemon()?;
            let _echo = processes::start_echo(&prefix, wake, 2)?;
            // The Python client checks; a Rust process measures the bare-iceoryx2 floor beside
            // it at the same cadence, half a slot later.
            let specs = vec![
                (ClientKind::Python, plan(0, true, false, false, 0.0)),
                (ClientKind::Rust, plan(1, false, true, false, 0.5)),
            ];
            run_clients(specs, dir, python, Some(&mut daemon), budget).map_err(with_log)
        }
    }?;
    if let Some(p) = &provider {
        let c = &p.counters;
        let (received, rejected) = (c.received.load(Ordering::Relaxed), c.rejected.load(Ordering::Relaxed));
        merged.vlm = Some(format!(
            "{received} VLM requests ({} images), {} answered while measuring, {rejected} rejected",
            c.images.load(Ordering::Relaxed),
            c.answered.load(Ordering::Relaxed)
        ));
        if received == 0 || rejected > 0 {
            let log = processes::daemon_log(&daemon_dir);
            let tail: Vec<&str> = log.lines().rev().take(5).collect();
            merged.note = Some(
                merged.note.map_or(String::new(), |n| n + "; ")
                    + &format!("the VLM path did not run as configured; sentineld's log ends: {}", tail.join(" | ")),
            );
        }
    }
    Ok(merged)
}

/// Whether the daemon splits `case`'s checks over its threads: `threads > 1`, at least 128
/// pooled samples, and `n^2 D` at least `[compute] min_parallel_work` (the default, or what
/// `--daemon-toml` sets).
fn splits(case: &Case, daemon_toml: Option<&str>) -> Result<bool> {
    let mut min_work = sentinel_core::stac::DEFAULT_MIN_PARALLEL_WORK;
    if let Some(text) = daemon_toml {
        let table: toml::Table = text.parse().context("--daemon-toml")?;
        if let Some(v) = table.get("compute").and_then(|c| c.get("min_parallel_work")).and_then(toml::Value::as_integer)
        {
            min_work = usize::try_from(v).unwrap_or(0);
        }
    }
    let dim = case.config.geometry()?.dim();
    Ok(case.threads > 1 && sentinel_core::stac::splits_over_threads(2 * case.config.batch, dim, min_work))
}

fn summarise(case: &Case, merged: &Merged, in_process: Option<&[f64]>, note: Option<String>) -> Run {
    let s = &merged.samples;
    let rtt = Percentiles::of(&s.rtt_us);
    let floor = Percentiles::of(&s.floor_us);
    let mut pacing = pacing_text(case.rate_hz, case.episodes);
    if case.client == ClientKind::Python {
        pacing.push_str("; in_process_us: NumPy + scikit-learn, in_process_numpy_us: NumPy f32, back to back");
    }
    if let Some(vlm) = &merged.vlm {
        pacing.push_str(&format!(
            "; VLM on: a frame before every check, the model asked at every query (one request in flight per \
             episode, answers after {} s, {VLM_MAX_FRAMES} frames each): {vlm}",
            VLM_ANSWER_LATENCY.as_secs_f64()
        ));
    }
    if let Some(observer) = case.observer {
        pacing.push_str(&format!("; observer of the event stream: {}", observer.name()));
    }
    if case.wake == WakeMode::BusyPoll {
        pacing
            .push_str("; busy_poll: floor measured first, then the daemon (two spinning servers would share 2 cores)");
    }
    Run {
        config: case.config.name.clone(),
        client: case.client.name().into(),
        rate_hz: case.rate_hz,
        clients: case.clients,
        queries: s.rtt_us.len(),
        rtt_us: rtt,
        floor_us: floor,
        added_us: rtt.zip(floor).map(|(r, f)| r.minus(&f)),
        daemon_compute_us: Percentiles::of(&s.compute_us),
        in_process_us: Percentiles::of(in_process.unwrap_or(&s.in_process_us)),
        in_process_numpy_us: None,
        threads: case.threads,
        split: false,
        asynchronous: case.asynchronous,
        precompute: case.precompute,
        submit_us: Percentiles::of(&s.submit_us),
        daemon_cpu_percent: merged.cpu_percent,
        wake: case.wake.config_value().into(),
        vlm: case.vlm,
        episodes_per_client: case.episodes,
        pacing,
        note,
    }
}

fn panel(run: &Run, merged: &Merged, in_process: Option<&[f64]>) -> Panel {
    let s = &merged.samples;
    let rate = run.rate_hz.map_or("b2b".into(), |h| format!("{h} Hz"));
    Panel {
        title: format!(
            "{} {} {rate} x{} ({}, {}t {}{})",
            run.config,
            run.client,
            run.clients,
            run.wake,
            run.threads,
            crate::report::mode_cell(run),
            if run.vlm { ", VLM on" } else { "" }
        ),
        series: vec![
            ("round trip", s.rtt_us.clone()),
            ("floor (iceoryx2 echo)", s.floor_us.clone()),
            ("daemon compute", s.compute_us.clone()),
            ("in-process STAC", in_process.map_or_else(|| s.in_process_us.clone(), <[f64]>::to_vec)),
        ],
    }
}

/// Runs everything, prints the table and writes the JSON and plots. Returns the report.
pub fn run(options: &Options) -> Result<Report> {
    if !options.sentineld.exists() {
        bail!(
            "sentineld not found at {}; build it with `cargo build --release -p sentineld` or pass --sentineld",
            options.sentineld.display()
        );
    }
    let wall = Instant::now();
    let mut machine =
        machine::describe(&options.sentineld.display().to_string(), if options.quick { "quick" } else { "full" });
    let mut work = tempfile::Builder::new().prefix("sentinel-bench-").tempdir()?;
    if options.keep_work {
        work.disable_cleanup(true);
        eprintln!("sentinel-bench: keeping the work folder {}", work.path().display());
    }
    let mut cases = plan_cases(options)?;

    // One pool per config, shared by every client of every case.
    let mut pools: BTreeMap<String, PathBuf> = BTreeMap::new();
    for name in &options.configs {
        let config = BenchConfig::by_name(name)?;
        let path = work.path().join(format!("pool-{name}.f32"));
        pool::write(&path, &pool::generate(&config, 7))?;
        pools.insert(name.clone(), path);
    }

    // Python: the authors' STAC for every config, and the Python client's cases if it imports.
    let mut notes: Vec<String> = Vec::new();
    let mut alternatives: Option<python::PythonInProcess> = None;
    let mut python_client_note: Option<String> = None;
    let interpreter = if options.no_python {
        Err("--no-python given".to_string())
    } else {
        python::interpreter(options.python.as_deref())
    };
    match &interpreter {
        Ok(py) => {
            let jobs: Vec<(BenchConfig, PathBuf)> = options
                .configs
                .iter()
                .map(|n| Ok((BenchConfig::by_name(n)?, pools[n].clone())))
                .collect::<Result<_>>()?;
            let (n, budget) = if options.quick { (5, 0.3) } else { (200, 20.0) };
            eprintln!(
                "sentinel-bench: timing NumPy + scikit-learn and NumPy f32 STAC ({n} queries or {budget} s per config)"
            );
            let started = Instant::now();
            // The quick run skips the warm-up call: one query of the VLA case takes seconds.
            let times = python::python_in_process(py, work.path(), &jobs, n, budget, !options.quick)?;
            eprintln!("sentinel-bench:   done in {:.1} s", started.elapsed().as_secs_f64());
            match times {
                Ok(times) => alternatives = Some(times),
                Err(skip) => notes.push(format!("Python alternative skipped: {skip}")),
            }
            match python::probe_client(py) {
                Ok(()) => {
                    for name in &options.configs {
                        let queries = cases
                            .iter()
                            .find(|c| c.config.name == *name && c.clients == 1 && c.rate_hz.is_some())
                            .map(|c| c.queries);
                        for (threads, asynchronous) in VARIANTS {
                            cases.push(Case {
                                config: BenchConfig::by_name(name)?,
                                client: ClientKind::Python,
                                rate_hz: Some(options.rate_hz),
                                clients: 1,
                                episodes: options.episodes.unwrap_or(5),
                                queries: queries.unwrap_or(30),
                                wake: WakeMode::Event,
                                vlm: false,
                                threads,
                                asynchronous,
                                precompute: true,
                                observer: None,
                            });
                        }
                    }
                }
                Err(skip) => python_client_note = Some(format!("Python client runs skipped: {skip}")),
            }
        }
        Err(skip) => notes.push(skip.clone()),
    }

    let mut runs = Vec::new();
    let mut panels = Vec::new();
    let total = cases.len();
    for (i, case) in cases.iter().enumerate() {
        eprintln!(
            "sentinel-bench: [{}/{total}] {} {} {} x{} clients x{} episodes x{} queries ({}, {} thread(s), {}{})",
            i + 1,
            case.config.name,
            case.client.name(),
            case.rate_hz.map_or("back to back".into(), |h| format!("{h} Hz")),
            case.clients,
            case.episodes,
            case.queries,
            case.wake.config_value(),
            case.threads,
            if case.asynchronous { "async" } else { "sync" },
            if case.vlm { ", VLM on" } else { "" }
        );
        let dir = work.path().join(format!("case-{i}"));
        std::fs::create_dir_all(&dir)?;
        let (in_process, numpy) = match case.client {
            ClientKind::Python => (
                alternatives.as_ref().and_then(|m| m.sklearn.get(&case.config.name)).map(Vec::as_slice),
                alternatives.as_ref().and_then(|m| m.numpy.get(&case.config.name)).map(Vec::as_slice),
            ),
            ClientKind::Rust => (None, None),
        };
        let started = Instant::now();
        let (merged, note) = match run_case(case, options, &pools[&case.config.name], &dir, interpreter.as_deref().ok())
        {
            Ok(m) => {
                let note = m.note.clone();
                (m, note)
            }
            Err(e) => {
                eprintln!("sentinel-bench: case failed: {e:#}");
                (Merged::default(), Some(format!("failed: {e:#}")))
            }
        };
        eprintln!("sentinel-bench:   done in {:.1} s", started.elapsed().as_secs_f64());
        let mut run = summarise(case, &merged, in_process, note);
        run.split = splits(case, options.daemon_toml.as_deref())?;
        run.in_process_numpy_us = numpy.and_then(Percentiles::of);
        panels.push(panel(&run, &merged, in_process));
        runs.push(run);
    }
    // Without the Python client, the authors' way still shows as Python runs with no round trip.
    if let (Some(note), Some(times)) = (&python_client_note, &alternatives) {
        for name in &options.configs {
            let case = Case {
                config: BenchConfig::by_name(name)?,
                client: ClientKind::Python,
                rate_hz: Some(options.rate_hz),
                clients: 1,
                episodes: 0,
                queries: 0,
                wake: WakeMode::Event,
                vlm: false,
                threads: 1,
                asynchronous: false,
                precompute: true,
                observer: None,
            };
            let sklearn = times.sklearn.get(name).map(Vec::as_slice);
            let mut run = summarise(&case, &Merged::default(), sklearn, Some(note.clone()));
            run.in_process_numpy_us = times.numpy.get(name).and_then(|t| Percentiles::of(t));
            run.pacing = format!(
                "in_process_us only: NumPy + scikit-learn (in_process_numpy_us: NumPy f32), back to back, {} queries",
                sklearn.map_or(0, <[f64]>::len)
            );
            runs.push(run);
        }
    } else if let Some(note) = python_client_note {
        notes.push(note);
    }

    machine.loadavg_end = machine::loadavg();
    machine.wall_s = wall.elapsed().as_secs_f64();
    let targets = report::targets(&runs);
    let report = Report { machine, runs, targets, command: options.command.clone(), notes: notes.clone() };

    if let Some(parent) = options.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    std::fs::write(&options.out, serde_json::to_string_pretty(&report)? + "\n")
        .with_context(|| format!("writing {}", options.out.display()))?;
    let markdown = options.out.with_extension("md");
    std::fs::write(&markdown, report::markdown_table(&report.runs))
        .with_context(|| format!("writing {}", markdown.display()))?;
    println!("{}", report::table(&report.runs));
    println!("{}", report::in_process_table(&report.runs));
    println!("All times in microseconds. added = rtt - floor, percentile by percentile (difference of percentiles).");
    println!(
        "Machine: {} x {} ({}), load {:?} -> {:?}; shared and noisy: other tenants compile concurrently.",
        report.machine.logical_cpus,
        report.machine.cpu_model,
        report.machine.kernel,
        report.machine.loadavg_start,
        report.machine.loadavg_end
    );
    for note in &report.notes {
        println!("note: {note}");
    }
    println!("\nTargets (shown, never asserted):\n{}", report::targets_text(&report.targets));
    println!("JSON: {}; Markdown table: {}", options.out.display(), markdown.display());
    if options.plot {
        let stem = options.out.file_stem().and_then(|s| s.to_str()).unwrap_or("latency");
        for ext in ["svg", "png"] {
            let path = options.out.with_file_name(format!("{stem}-cdf.{ext}"));
            match crate::plot::write_cdfs(&path, &panels) {
                Ok(()) => println!("CDF plot: {}", path.display()),
                Err(e) => println!("note: CDF plot {} not written: {e:#}", path.display()),
            }
        }
    }
    Ok(report)
}
