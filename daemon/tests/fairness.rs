//! Fair service: a client that connects after N clients checking back to back (saturating the
//! daemon) still gets every check answered, and so do its control requests and frames.
//! Figures are printed (run with `--nocapture`), not asserted as times.

mod common;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use common::*;
use sentinel_client::{ConnectOptions, EpisodeSpec, Monitor};
use sentinel_core::episode::Episode;
use sentinel_core::wire::{ControlRequest, PROTOCOL_VERSION, op};

const B: usize = 8;
const H: usize = 8;
const K: usize = 4;
const A: usize = 2;

fn connect(prefix: &str, timeout: Duration) -> Monitor {
    Monitor::connect(ConnectOptions { timeout, ..ConnectOptions::with_prefix(prefix) })
        .expect("connects to the test daemon")
}

/// What one round measured.
struct Round {
    saturating: usize,
    late_answered: usize,
    late_sent: usize,
    late_ms: Vec<f64>,
    status_ms: Vec<f64>,
    saturating_checks: usize,
    seconds: f64,
    frames_recorded: usize,
}

/// The nearest-rank percentile of a sorted sample, NaN for none (printed, never asserted on).
fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() { f64::NAN } else { sentinel_core::quantile::nearest_rank(sorted, q) }
}

/// `n` saturating clients (threads, each its own node), then a late client checking at 10 Hz
/// with a 2 s timeout, publishing one frame per check, while a raw client sends STATUS.
fn round(n: usize, late_checks: usize) -> Round {
    let daemon = DaemonProcess::start(&format!("fair{n}"), "");
    let stop = Arc::new(AtomicBool::new(false));
    let done = Arc::new(AtomicUsize::new(0));
    let started = Arc::new(AtomicUsize::new(0));
    let mut threads = Vec::new();
    for i in 0..n {
        let (prefix, stop, done, started) = (daemon.prefix.clone(), stop.clone(), done.clone(), started.clone());
        threads.push(std::thread::spawn(move || {
            let monitor = connect(&prefix, Duration::from_secs(20));
            let mut episode = monitor.begin(EpisodeSpec::new("saturate", H, K, B, A)).expect("begin");
            let mut q = 0;
            while !stop.load(Ordering::Relaxed) {
                let data = test_batch(i as u64, q, B, H, A, None);
                episode.check_slice(&data, None, &[]).expect("saturating check");
                q += 1;
                if q == 5 {
                    started.fetch_add(1, Ordering::Relaxed);
                }
                done.fetch_add(1, Ordering::Relaxed);
            }
            episode.end(Some(true)).expect("end");
        }));
    }
    wait_until(Duration::from_secs(60), "the saturating clients to run", || started.load(Ordering::Relaxed) == n);

    let begun = Instant::now();
    let before = done.load(Ordering::Relaxed);
    let late = connect(&daemon.prefix, Duration::from_secs(2));
    let status = RawClient::open(&daemon.prefix);
    let mut episode = late.begin(EpisodeSpec::new("late", H, K, B, A)).expect("the late client's begin");
    let frame = vec![7u8; 8 * 8 * 3];
    let (mut late_answered, mut late_ms, mut status_ms) = (0, Vec::new(), Vec::new());
    for q in 0..late_checks {
        let tick = Instant::now();
        episode.frame((q * K) as u64, 8, 8, 3, &frame).expect("frame");
        let data = test_batch(99, q, B, H, A, None);
        let t = Instant::now();
        match episode.check_slice(&data, None, &[]) {
            Ok(v) => {
                assert_eq!(v.query_index + 1, episode.next_query());
                late_answered += 1;
                late_ms.push(t.elapsed().as_secs_f64() * 1e3);
            }
            Err(e) => eprintln!("late client, check {q}: {e}"),
        }
        let t = Instant::now();
        let r =
            status.control(ControlRequest { op: op::STATUS, protocol_version: PROTOCOL_VERSION, ..Default::default() });
        assert_eq!(r.error, 0, "STATUS during saturation");
        status_ms.push(t.elapsed().as_secs_f64() * 1e3);
        if let Some(rest) = Duration::from_millis(100).checked_sub(tick.elapsed()) {
            std::thread::sleep(rest);
        }
    }
    episode.end(Some(true)).expect("the late client's end");
    let saturating_checks = done.load(Ordering::Relaxed) - before;
    let seconds = begun.elapsed().as_secs_f64();
    stop.store(true, Ordering::Relaxed);
    for t in threads {
        t.join().unwrap();
    }
    let mut dirs = Vec::new();
    wait_until(Duration::from_secs(10), "the late episode's recording", || {
        dirs = recorded_episodes(&daemon.recordings(), "late");
        !dirs.is_empty()
    });
    let rec = Episode::load(&dirs[0]).unwrap();
    let frames_recorded = rec.frames.map_or(0, |f| f.len());
    late_ms.sort_by(f64::total_cmp);
    status_ms.sort_by(f64::total_cmp);
    Round {
        saturating: n,
        late_answered,
        late_sent: late_checks,
        late_ms,
        status_ms,
        saturating_checks,
        seconds,
        frames_recorded,
    }
}

#[test]
fn a_late_client_among_saturating_clients_gets_every_check_answered() {
    let late_checks = 20;
    let mut rounds = Vec::new();
    for n in [2, 4, 8] {
        rounds.push(round(n, late_checks));
    }
    for r in &rounds {
        eprintln!(
            "fairness: {} saturating clients ({:.0} checks/s together): late client {}/{} answered, \
             round trip p50 {:.2} ms max {:.2} ms; STATUS p50 {:.2} ms max {:.2} ms; frames recorded {}/{}",
            r.saturating,
            r.saturating_checks as f64 / r.seconds,
            r.late_answered,
            r.late_sent,
            percentile(&r.late_ms, 0.5),
            percentile(&r.late_ms, 1.0),
            percentile(&r.status_ms, 0.5),
            percentile(&r.status_ms, 1.0),
            r.frames_recorded,
            r.late_sent,
        );
    }
    for r in &rounds {
        assert_eq!(r.late_answered, r.late_sent, "late client among {} saturating clients", r.saturating);
        assert!(r.saturating_checks > 0, "the saturating clients kept checking");
        assert_eq!(r.frames_recorded, r.late_sent, "every frame of the late client recorded");
    }
}
