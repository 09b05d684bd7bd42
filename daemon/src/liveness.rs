//! The liveness watcher: a thread that lists iceoryx2 nodes, removes the stale resources of
//! dead ones, and reports which node ids are alive, so the event loop can finalise the
//! episodes of clients that died (SIGKILL) without listing nodes on the check path.

use std::collections::HashSet;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::node::{NodeListFailure, NodeView};
use iceoryx2::prelude::*;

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

fn list_nodes(config: &Config, started: Instant) -> Result<LivenessReport, NodeListFailure> {
    let mut alive = HashSet::new();
    Node::<ipc::Service>::list(config, |state| {
        match state {
            NodeState::Alive(view) => {
                alive.insert(view.id().value());
            }
            NodeState::Inaccessible(id) | NodeState::Undefined(id) => {
                alive.insert(id.value());
            }
            NodeState::Dead(view) => {
                tracing::info!(node = %view.id(), "removing resources of a dead node");
                let _ = view.try_remove_stale_resources();
            }
        }
        CallbackProgression::Continue
    })?;
    Ok(LivenessReport { started, alive })
}

fn watch(config: Config, period: Duration, stop: Arc<AtomicBool>, sender: Sender<LivenessReport>) {
    let mut reserve = Vec::with_capacity(FD_RESERVE);
    refill(&mut reserve);
    let mut failures = 0u64;
    let mut last_warning: Option<Instant> = None;
    while !stop.load(Ordering::Relaxed) {
        let started = Instant::now();
        let listed = match list_nodes(&config, started) {
            // Out of descriptors, most likely: list again with the reserve's given back.
            Err(_) if !reserve.is_empty() => {
                reserve.clear();
                let again = list_nodes(&config, started);
                refill(&mut reserve);
                again
            }
            other => other,
        };
        match listed {
            Ok(report) => {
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
        // Sleep in small steps so shutdown does not wait a whole period.
        let until = started + period;
        while !stop.load(Ordering::Relaxed) && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(10).min(period));
        }
    }
}
