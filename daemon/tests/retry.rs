//! Retry-safe checks against a real daemon: a resend of the last scored query gets its verdict
//! again (never scored twice), a check its client abandoned is not scored, and the Rust client
//! resends within its timeout and, after a timeout, goes on with the same query index.

mod common;

use std::time::{Duration, Instant};

use common::*;
use sentinel_client::{ClientError, ConnectOptions, EpisodeSpec, Monitor};
use sentinel_core::wire::{CheckHeader, Verdict, decode_text, detector, error_code};

const B: usize = 8;
const H: usize = 6;
const K: usize = 3;
const A: usize = 2;

fn header(episode_id: u64, q: u64) -> CheckHeader {
    check_header(episode_id, q, B, H, A)
}

fn begin(raw: &RawClient, task: &str) -> u64 {
    let r = raw.control(begin_request(task, H, K, B, A));
    assert_eq!(r.error, 0, "{}", decode_text(&r.message).unwrap());
    r.episode_id
}

#[track_caller]
fn ok(v: &Verdict, q: u64) {
    assert_eq!((v.error, v.query_index), (0, q), "{}", decode_text(&v.message).unwrap());
}

/// The same verdict, field by field (compute time included: it is not computed again).
#[track_caller]
fn same(a: &Verdict, b: &Verdict) {
    assert_eq!(
        (a.episode_id, a.query_index, a.flags, a.detector_mask),
        (b.episode_id, b.query_index, b.flags, b.detector_mask)
    );
    assert_eq!(a.values, b.values);
    assert_eq!(a.scores, b.scores);
    assert_eq!(a.compute_us, b.compute_us);
}

#[test]
fn a_resent_query_gets_its_verdict_again_and_the_episode_goes_on() {
    let daemon = DaemonProcess::start_serving("resend", "");
    let raw = RawClient::open(&daemon.prefix);
    let id = begin(&raw, "resend");
    let (d0, d1, d2) =
        (test_batch(3, 0, B, H, A, None), test_batch(3, 1, B, H, A, None), test_batch(3, 2, B, H, A, None));
    let v0 = raw.check(header(id, 0), &d0);
    ok(&v0, 0);
    // The client missed v0 (timed out) and sends query 0 again: the same verdict, not scored again.
    let again = raw.check(header(id, 0), &d0);
    same(&again, &v0);
    // Even with other data: a query index is scored once.
    same(&raw.check(header(id, 0), &d2), &v0);
    let v1 = raw.check(header(id, 1), &d1);
    ok(&v1, 1);
    assert!(v1.scores[detector::STAC_MMD] >= v0.scores[detector::STAC_MMD]);
    same(&raw.check(header(id, 1), &d1), &v1);
    // Only the last scored query is kept: an older index is out of order.
    let old = raw.check(header(id, 0), &d0);
    assert_eq!(old.error, error_code::OUT_OF_ORDER);
    let v2 = raw.check(header(id, 2), &d2);
    ok(&v2, 2);
    // The resends did not count as queries: the cumulative score is what three queries give.
    let fresh = RawClient::open(&daemon.prefix);
    let id2 = begin(&fresh, "resend");
    for (q, d) in [&d0, &d1, &d2].into_iter().enumerate() {
        let v = fresh.check(header(id2, q as u64), d);
        ok(&v, q as u64);
        if q == 2 {
            assert_eq!(v.scores, v2.scores);
        }
    }
}

#[test]
fn an_abandoned_check_is_not_scored_and_its_resend_is() {
    let daemon = DaemonProcess::start_serving("abandon", "");
    let raw = RawClient::open(&daemon.prefix);
    let id = begin(&raw, "abandon");
    let data = test_batch(4, 0, B, H, A, None);
    let tripled: Vec<f32> = data.iter().map(|x| 3.0 * x).collect();
    {
        let _stopped = Stopped::new(&daemon);
        std::thread::sleep(Duration::from_millis(100));
        // Sent while the daemon cannot serve, then given up on (a client's timeout).
        drop(raw.send_check(header(id, 0), &tripled));
    }
    let v = raw.check(header(id, 0), &data);
    ok(&v, 0);
    // Query 0 was scored on the resent data: the abandoned batch's variance is 9 times larger.
    let reference = RawClient::open(&daemon.prefix);
    let id2 = begin(&reference, "abandon");
    let expected = reference.check(header(id2, 0), &data);
    assert_eq!(v.values[detector::OUTPUT_VARIANCE], expected.values[detector::OUTPUT_VARIANCE]);
    ok(&raw.check(header(id, 1), &test_batch(4, 1, B, H, A, None)), 1);
    wait_until(Duration::from_secs(5), "the abandoned check in the log", || {
        daemon.log().contains("check abandoned by its client")
    });
}

#[test]
fn the_client_resends_within_its_timeout_and_goes_on_after_a_timeout() {
    let daemon = DaemonProcess::start("clientretry", "");
    let timeout = Duration::from_millis(1000);
    let monitor = Monitor::connect(ConnectOptions { timeout, ..ConnectOptions::with_prefix(&daemon.prefix) }).unwrap();
    let mut episode = monitor.begin(EpisodeSpec::new("retry", H, K, B, A)).unwrap();
    episode.check_slice(&test_batch(5, 0, B, H, A, None), None, &[]).unwrap();

    // The daemon stalls for 0.7 s: past the client's resend at 0.5 s, within its timeout.
    let started = Instant::now();
    let v = {
        let stopped = Stopped::new(&daemon);
        std::thread::scope(|s| {
            s.spawn(move || {
                std::thread::sleep(Duration::from_millis(700));
                drop(stopped);
            });
            episode.check_slice(&test_batch(5, 1, B, H, A, None), None, &[])
        })
    }
    .expect("answered within the timeout");
    assert_eq!(v.query_index, 1);
    eprintln!("retry: check answered after a 0.7 s stall in {:?} (timeout {timeout:?})", started.elapsed());
    // The resend reached the daemon: answered from the kept verdict, or dropped as abandoned
    // once the first request's answer was in.
    wait_until(Duration::from_secs(5), "the resend in the daemon's log", || {
        let log = daemon.log();
        log.contains("check resent: answered with the verdict first sent")
            || log.contains("check abandoned by its client")
    });

    // The daemon stalls past the timeout: Unavailable, then the same query goes through.
    {
        let _stopped = Stopped::new(&daemon);
        let err = episode.check_slice(&test_batch(5, 2, B, H, A, None), None, &[]).unwrap_err();
        assert!(matches!(err, ClientError::Unavailable(_)), "{err}");
        assert_eq!(episode.next_query(), 2);
    }
    let v = episode.check_slice(&test_batch(5, 2, B, H, A, None), None, &[]).expect("the episode goes on");
    assert_eq!(v.query_index, 2);
    let v = episode.check_slice(&test_batch(5, 3, B, H, A, None), None, &[]).unwrap();
    assert_eq!(v.query_index, 3);
    episode.end(Some(true)).unwrap();
}
