//! The liveness watcher: a thread that lists iceoryx2 nodes, removes the stale resources of
//! dead ones, and reports which node ids are alive, so the event loop can finalise the
//! episodes of clients that died (SIGKILL) without listing nodes on the check path.

use std::collections::HashSet;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::node::NodeView;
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

fn watch(config: Config, period: Duration, stop: Arc<AtomicBool>, sender: Sender<LivenessReport>) {
    while !stop.load(Ordering::Relaxed) {
        let started = Instant::now();
        let mut alive = HashSet::new();
        let listed = Node::<ipc::Service>::list(&config, |state| {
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
        });
        match listed {
            Ok(()) => {
                if sender.send(LivenessReport { started, alive }).is_err() {
                    return;
                }
            }
            Err(e) => tracing::warn!(error = ?e, "cannot list iceoryx2 nodes"),
        }
        // Sleep in small steps so shutdown does not wait a whole period.
        let until = started + period;
        while !stop.load(Ordering::Relaxed) && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(10).min(period));
        }
    }
}
