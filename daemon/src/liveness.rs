//! The liveness watcher: a thread that looks at every iceoryx2 node's monitor, removes the
//! stale resources of dead ones, and reports which node ids are alive, so the event loop can
//! finalise the episodes of clients that died (SIGKILL) without listing nodes on the check path.
//!
//! Cost of one period: one read of the node directory's names and, per node, a look at its
//! monitoring token (a handful of `stat`/`open`/`fcntl(F_GETLK)` calls); no node's details
//! file is read or parsed. iceoryx2's `Node::list`, which also reads and parses every node's
//! details (TOML), runs only when a node was found dead (to remove its stale resources), at
//! most once per [`CLEAN_EVERY`] for the same dead nodes.

use std::collections::HashSet;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::node::{NodeListFailure, NodeView};
use iceoryx2::prelude::*;
use iceoryx2_cal::monitoring::{MonitoringBuilder, MonitoringMonitor, State};
use iceoryx2_cal::named_concept::{NamedConceptBuilder, NamedConceptConfiguration, NamedConceptMgmt};

/// The iceoryx2 monitoring concept of the daemon's service flavour.
type Monitoring = <ipc::Service as iceoryx2::service::Service>::Monitoring;
/// The configuration of the node monitors (their directory, prefix and suffix).
type MonitoringConfig = <Monitoring as NamedConceptMgmt>::Configuration;

/// Shortest time between two full listings (`Node::list`) that clean the same dead nodes.
pub const CLEAN_EVERY: Duration = Duration::from_secs(10);

/// One listing of the nodes.
#[derive(Debug)]
pub struct LivenessReport {
    /// When the listing started: only clients registered before it can be judged by it.
    pub started: Instant,
    /// Node ids alive (or not inspectable, which counts as alive).
    pub alive: HashSet<u128>,
}

/// The watcher thread.
pub struct LivenessWatcher {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    reports: Receiver<LivenessReport>,
}

impl LivenessWatcher {
    /// Lists nodes every `period` using `config`.
    pub fn start(config: Config, period: Duration) -> std::io::Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let (sender, reports) = channel();
        let s = stop.clone();
        let thread = std::thread::Builder::new()
            .name("sentineld-liveness".into())
            .spawn(move || watch(config, period, s, sender))?;
        Ok(Self { stop, thread: Some(thread), reports })
    }

    /// The newest report since the last call, if any.
    pub fn latest(&self) -> Option<LivenessReport> {
        self.reports.try_iter().last()
    }
}

impl Drop for LivenessWatcher {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            // It waits for its next period parked: wake it so the drop does not wait that long.
            t.thread().unpark();
            let _ = t.join();
        }
    }
}

/// Removes the stale resources of every dead node; returns how many were dead.
pub fn clean_dead_nodes(config: &Config) -> usize {
    let mut dead = 0;
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            dead += 1;
            if let Err(e) = view.try_remove_stale_resources() {
                tracing::debug!(error = ?e, "stale resources of a dead node not removed yet");
            }
        }
        CallbackProgression::Continue
    });
    dead
}

/// File descriptors the watcher keeps open (on `/dev/null`) and closes when a listing fails,
/// so that it can still list the nodes when the process has run out of descriptors.
const FD_RESERVE: usize = 8;
/// Shortest time between two warnings about failed listings.
const WARN_EVERY: Duration = Duration::from_secs(10);

/// Tops `reserve` up to [`FD_RESERVE`] descriptors (as many as can be opened).
fn refill(reserve: &mut Vec<std::fs::File>) {
    while reserve.len() < FD_RESERVE {
        match std::fs::File::open("/dev/null") {
            Ok(f) => reserve.push(f),
            Err(_) => break,
        }
    }
}

/// The node monitors' configuration in the domain of `config` (as iceoryx2's crate-private
/// `node_monitoring_config`).
fn monitoring_config(config: &Config) -> MonitoringConfig {
    MonitoringConfig::default()
        .prefix(&config.global.prefix)
        .suffix(&config.global.node.monitor_suffix)
        .path_hint(&config.global.node_dir())
}

/// What one look at the monitors found.
struct Looked {
    report: LivenessReport,
    /// Ids of the nodes found dead.
    dead: Vec<u128>,
}

/// Looks at the monitor of every node: alive (or not inspectable, which counts as alive),
/// dead, or gone (a node removed between the directory read and the look).
fn look(monitoring: &MonitoringConfig, started: Instant) -> Result<Looked, NodeListFailure> {
    let names = <Monitoring as NamedConceptMgmt>::list_cfg(monitoring).map_err(|e| match e {
        iceoryx2_cal::named_concept::NamedConceptListError::InsufficientPermissions => {
            NodeListFailure::InsufficientPermissions
        }
        _ => NodeListFailure::InternalError,
    })?;
    let mut alive = HashSet::with_capacity(names.len());
    let mut dead = Vec::new();
    for name in names {
        // Not a node's token: skipped, as `Node::list` does.
        let Some(id) = core::str::from_utf8(name.as_bytes()).ok().and_then(|n| n.parse::<u128>().ok()) else {
            continue;
        };
        let state = <Monitoring as iceoryx2_cal::monitoring::Monitoring>::Builder::new(&name)
            .config(monitoring)
            .monitor()
            .map_err(|_| NodeListFailure::InternalError)
            .and_then(|m| m.state().map_err(|_| NodeListFailure::InternalError));
        match state {
            Ok(State::Alive) | Err(_) => {
                alive.insert(id);
            }
            Ok(State::Dead) => dead.push(id),
            Ok(State::DoesNotExist) => {}
        }
    }
    Ok(Looked { report: LivenessReport { started, alive }, dead })
}

/// Removes the stale resources of the dead nodes (one full `Node::list`).
fn clean(config: &Config) {
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            tracing::info!(node = %view.id(), "removing resources of a dead node");
            let _ = view.try_remove_stale_resources();
        }
        CallbackProgression::Continue
    });
}

fn watch(config: Config, period: Duration, stop: Arc<AtomicBool>, sender: Sender<LivenessReport>) {
    let mut reserve = Vec::with_capacity(FD_RESERVE);
    refill(&mut reserve);
    let monitoring = monitoring_config(&config);
    let mut failures = 0u64;
    let mut last_warning: Option<Instant> = None;
    // The dead nodes the last cleaning was for, and when it ran.
    let mut cleaned: Vec<u128> = Vec::new();
    let mut last_clean: Option<Instant> = None;
    // Nodes alive at the last look: fewer now means clients left (see crate::heap::give_memory_back).
    let mut last_alive = 0usize;
    while !stop.load(Ordering::Relaxed) {
        let started = Instant::now();
        let looked = match look(&monitoring, started) {
            // Out of descriptors, most likely: look again with the reserve's given back.
            Err(_) if !reserve.is_empty() => {
                reserve.clear();
                let again = look(&monitoring, started);
                refill(&mut reserve);
                again
            }
            other => other,
        };
        match looked {
            Ok(Looked { report, mut dead }) => {
                dead.sort_unstable();
                // A dead node not cleaned before is cleaned now; the same ones again (their
                // resources could not be removed yet) at most once per CLEAN_EVERY.
                let new_dead = dead.iter().any(|id| cleaned.binary_search(id).is_err());
                if !dead.is_empty() && (new_dead || last_clean.is_none_or(|t| t.elapsed() >= CLEAN_EVERY)) {
                    clean(&config);
                    last_clean = Some(Instant::now());
                }
                cleaned = dead;
                if report.alive.len() < last_alive {
                    crate::heap::give_memory_back();
                }
                last_alive = report.alive.len();
                if failures > 0 {
                    tracing::info!(failures, "listing iceoryx2 nodes again");
                    failures = 0;
                    last_warning = None;
                }
                if sender.send(report).is_err() {
                    return;
                }
            }
            Err(e) => {
                failures += 1;
                if last_warning.is_none_or(|t| t.elapsed() >= WARN_EVERY) {
                    tracing::warn!(
                        error = ?e,
                        failures,
                        reserve = reserve.len(),
                        "cannot list iceoryx2 nodes: dead clients are not detected until it works again"
                    );
                    last_warning = Some(Instant::now());
                }
            }
        }
        if reserve.len() < FD_RESERVE {
            refill(&mut reserve);
        }
        // Parked until the next period (one wake-up per period, not a poll of the stop flag:
        // an idle daemon should not wake a core 100 times a second); the drop unparks it.
        let until = started + period;
        while !stop.load(Ordering::Relaxed) {
            let Some(left) = until.checked_duration_since(Instant::now()).filter(|d| !d.is_zero()) else { break };
            std::thread::park_timeout(left);
        }
    }
}
