//! Admission by cost: oversize BEGINs (the audit's among them) get typed refusals and leave a
//! live daemon; the memory budget of the open episodes is released at END; a pusht-sized
//! bystander at 10 Hz sees no timeout while the largest admissible episode runs back to back.

mod common;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use common::*;
use sentinel_client::{ClientError, ConnectOptions, EpisodeSpec, Monitor};
use sentinel_core::quantile::nearest_rank;
use sentinel_core::wire::{CheckHeader, ControlRequest, ErrorCode, decode_text, encode_text, error_code, op};

fn connect(prefix: &str, timeout: Duration) -> Monitor {
    Monitor::connect(ConnectOptions { timeout, ..ConnectOptions::with_prefix(prefix) })
        .expect("connects to the test daemon")
}

fn raw_begin(raw: &RawClient, task: &str, (b, h, k, a): (u32, u32, u32, u32), time_limit_s: f64) -> (u32, String) {
    let mut r = ControlRequest {
        op: op::BEGIN,
        horizon: h,
        exec_horizon: k,
        batch: b,
        action_dim: a,
        rate_hz: 10.0,
        time_limit_s,
        ..Default::default()
    };
    encode_text(&mut r.task, task);
    let answer = raw.control(r);
    (answer.error, decode_text(&answer.message).unwrap_or("").to_string())
}

#[test]
fn oversize_begins_get_typed_refusals_and_the_daemon_stays_up() {
    // Recording on (the audit's case): the recording buffers are part of the cost.
    let mut daemon = DaemonProcess::start("admit", "");
    let monitor = connect(&daemon.prefix, Duration::from_secs(10)); // waits for the daemon
    let raw = RawClient::open(&daemon.prefix);
    let cases = [
        // The audit: B = 1024, h = 256, |A| = 64, k = 1, time limit 100 s (used to reserve 67 GB).
        ((1024, 256, 1, 64), 100.0, "limits.max_check_madds"),
        // Within every per-dimension maximum, far over the compute budget.
        ((1024, 256, 128, 64), 0.0, "limits.max_check_madds"),
        ((1024, 16, 8, 64), 1e9, "limits.max_check_madds"),
        // Over a per-dimension maximum.
        ((1025, 16, 8, 2), 0.0, "maximum 1024"),
        ((8, 257, 8, 2), 0.0, "maximum 256"),
    ];
    for (shape, time_limit, needle) in cases {
        let (code, message) = raw_begin(&raw, "big", shape, time_limit);
        eprintln!("BEGIN {shape:?}: code {code}: {message}");
        assert_eq!(code, error_code::LIMIT_EXCEEDED, "{shape:?}: {message}");
        assert!(message.contains(needle), "{shape:?}: {message}");
    }
    // Checks claiming such shapes (no episode was begun for them) are refused too.
    let huge = CheckHeader { episode_id: 0x42, batch: 1024, horizon: 256, action_dim: 64, ..Default::default() };
    assert_eq!(raw.check(huge, &[0.0; 64]).error, error_code::UNKNOWN_EPISODE);
    let v = raw.check(CheckHeader { batch: 1 << 20, ..huge }, &[0.0; 64]);
    assert_eq!(v.error, error_code::LIMIT_EXCEEDED);
    // The daemon is alive and serves a normal episode.
    assert!(matches!(daemon.child.try_wait(), Ok(None)), "sentineld is still running");
    let (b, h, k, a) = (16, 8, 4, 2);
    let mut ep = monitor.begin(EpisodeSpec::new("small", h, k, b, a)).unwrap();
    for q in 0..3 {
        let v = ep.check_slice(&test_batch(3, q, b, h, a, None), None, &[]).unwrap();
        assert_eq!(v.error, 0);
    }
    ep.end(Some(true)).unwrap();
    assert_eq!(daemon.stop().and_then(|s| s.code()), Some(0), "clean exit after the oversize requests");
}

#[test]
fn the_open_episodes_memory_budget_is_shared_and_released_at_end() {
    // B = 256, h = 50, k = 25, |A| = 32 (D = 800) holds about 14 MiB with recording off.
    let daemon = DaemonProcess::start("budget", "[limits]\nmax_episode_bytes = 20000000\nmax_open_bytes = 40000000\n");
    let monitor = connect(&daemon.prefix, Duration::from_secs(10));
    let spec = EpisodeSpec::new("vla", 50, 25, 256, 32);
    let first = monitor.begin(spec.clone()).unwrap();
    let mut second = monitor.begin(spec.clone()).unwrap();
    let refused = monitor.begin(spec.clone()).err().expect("a third is over limits.max_open_bytes");
    let message = refused.to_string();
    eprintln!("third episode: {message}");
    assert_eq!(refused.code(), Some(ErrorCode::LimitExceeded), "{message}");
    assert!(message.contains("limits.max_open_bytes"), "{message}");
    // Over the per-episode budget on its own.
    let big = monitor.begin(EpisodeSpec::new("vla", 50, 25, 399, 32)).err().expect("over max_episode_bytes");
    assert!(big.to_string().contains("limits.max_episode_bytes"), "{big}");
    second.end(None).unwrap();
    let third = monitor.begin(spec).expect("room again once one ended");
    drop((first, third));
}

#[test]
fn a_bystander_sees_no_timeouts_next_to_the_largest_admissible_episode() {
    // The default budget (limits.max_check_madds = 5e8) is sized for optimised builds; a debug
    // build computes some 15 times slower, so it gets a budget 10 times smaller.
    let budget: u64 = if cfg!(debug_assertions) { 50_000_000 } else { 500_000_000 };
    let daemon = DaemonProcess::start("bystander", &format!("[limits]\nmax_check_madds = {budget}\n"));
    // The largest episode the budget admits at D = 800 (h = 50, k = 25, |A| = 32).
    let (h, k, a) = (50, 25, 32);
    let b = (2u64..).take_while(|&b| sentineld::admission::check_madds(b, 800) <= budget).last().unwrap() as usize;
    let monitor = connect(&daemon.prefix, Duration::from_secs(30));
    let over = monitor.begin(EpisodeSpec::new("vla_big", h, k, b + 1, a)).err().expect("B + 1 is over budget");
    assert!(over.to_string().contains("limits.max_check_madds"), "{over}");
    let stop = Arc::new(AtomicBool::new(false));
    let big = {
        let (prefix, stop) = (daemon.prefix.clone(), stop.clone());
        std::thread::spawn(move || {
            let monitor = connect(&prefix, Duration::from_secs(30));
            let mut ep = monitor.begin(EpisodeSpec::new("vla_big", h, k, b, a)).expect("admitted");
            let batches = [test_batch(5, 0, b, h, a, None), test_batch(5, 1, b, h, a, None)];
            let mut compute = Vec::new();
            let mut q = 0;
            while !stop.load(Ordering::Relaxed) {
                let v = ep.check_slice(&batches[q % 2], None, &[]).expect("big check");
                assert_eq!(v.error, 0);
                compute.push(v.compute_us / 1e3);
                q += 1;
            }
            ep.end(None).unwrap();
            compute
        })
    };
    // pusht-sized bystander at 10 Hz, 2 s client timeout.
    let (pb, ph, pk, pa) = (256, 16, 8, 2);
    let monitor = connect(&daemon.prefix, Duration::from_secs(2));
    std::thread::sleep(Duration::from_millis(500)); // let the big episode start
    let mut ep = monitor.begin(EpisodeSpec::new("pusht", ph, pk, pb, pa)).unwrap();
    let batches: Vec<Vec<f32>> = (0..4).map(|q| test_batch(9, q, pb, ph, pa, None)).collect();
    let (mut latency_ms, mut timeouts, mut errors) = (Vec::new(), 0, 0);
    let queries = 80; // 8 s at 10 Hz
    let start = Instant::now();
    for q in 0..queries {
        let due = start + Duration::from_millis(100 * q as u64);
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let sent = Instant::now();
        match ep.check_slice(&batches[q % 4], None, &[]) {
            Ok(v) if v.error == 0 => latency_ms.push(sent.elapsed().as_secs_f64() * 1e3),
            Ok(_) => errors += 1,
            Err(ClientError::Unavailable(m)) => {
                eprintln!("bystander query {q}: {m}");
                timeouts += 1;
            }
            Err(e) => panic!("bystander query {q}: {e}"),
        }
    }
    stop.store(true, Ordering::Relaxed);
    let mut compute = big.join().expect("the big episode ran");
    compute.sort_by(f64::total_cmp);
    latency_ms.sort_by(f64::total_cmp);
    eprintln!(
        "big episode B={b} D=800 ({:.2e} multiply-adds, budget {:.1e}) back to back: {} checks, compute ms p50 {:.1}, max {:.1}",
        sentineld::admission::check_madds(b as u64, 800) as f64,
        budget as f64,
        compute.len(),
        nearest_rank(&compute, 0.5),
        compute[compute.len() - 1]
    );
    eprintln!(
        "bystander pusht 10 Hz: {} answered, round trip ms p50 {:.1}, p90 {:.1}, p99 {:.1}, max {:.1}; {timeouts} timeouts (2 s), {errors} errors",
        latency_ms.len(),
        nearest_rank(&latency_ms, 0.5),
        nearest_rank(&latency_ms, 0.9),
        nearest_rank(&latency_ms, 0.99),
        latency_ms[latency_ms.len() - 1]
    );
    assert_eq!((timeouts, errors), (0, 0));
    ep.end(Some(true)).unwrap();
}
