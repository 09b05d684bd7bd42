//! The Rust client's asynchronous check against a real `sentineld`: `submit` then `verdict`
//! gives verdicts bit-identical to `check` for the same batches (collected by `verdict` or by
//! the next `submit`), its errors are typed (a verdict without a submit, a check while a verdict
//! is uncollected, wrong lengths, another episode's buffer, a refused batch), a stalled daemon
//! is resent to within the timeout as for `check`, and a dead daemon gives `Unavailable`. Also
//! BEGIN's `uncalibrated: <reason>` on the episode.

mod common;

use std::time::Duration;

use common::{DaemonProcess, Stopped, test_batch, wait_until};
use sentinel_client::{ClientError, ConnectOptions, Episode, EpisodeSpec, Monitor, Verdict};
use sentinel_core::calibration::CalibrationFile;
use sentinel_core::wire::ErrorCode;

const B: usize = 16;
const H: usize = 8;
const K: usize = 4;
const A: usize = 3;
const Q: usize = 8;
const TASK: &str = "asyncq";

fn connect(daemon: &DaemonProcess, timeout: Duration) -> Monitor {
    Monitor::connect(ConnectOptions { timeout, ..ConnectOptions::with_prefix(&daemon.prefix) }).expect("connects")
}

/// A calibration of [`TASK`] whose low MMD threshold the drift of the test batches crosses.
fn calibration() -> CalibrationFile {
    CalibrationFile::constant(TASK, [("stac_mmd", 0.05), ("output_variance", 1e6)])
}

fn batch(q: usize) -> Vec<f32> {
    test_batch(11, q, B, H, A, Some(4))
}

fn executed(q: usize) -> Vec<f32> {
    batch(q)[..H * A].iter().map(|x| x + 0.01).collect()
}

/// Every field of a verdict that does not depend on the episode or the compute time, as bits.
fn bits(v: &Verdict) -> Vec<u64> {
    let mut out = vec![v.query_index, v.flags as u64, v.detector_mask as u64, v.alarm_mask as u64];
    out.extend([v.alarm_detectors as u64, v.error as u64, v.mmd_gamma.to_bits(), v.kde_bandwidth.to_bits()]);
    out.extend(v.values.iter().chain(&v.scores).chain(&v.thresholds).map(|x| x.to_bits()));
    out
}

fn begin(monitor: &Monitor) -> Episode {
    monitor.begin(EpisodeSpec::new(TASK, H, K, B, A)).expect("begins")
}

#[test]
fn submit_then_verdict_equals_check_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dir.path().join("cal")).unwrap();
    calibration().save(&dir.path().join("cal").join(format!("{TASK}.toml"))).unwrap();
    let daemon = DaemonProcess::start_in(common::unique_prefix("async-same"), dir, "");
    let monitor = connect(&daemon, Duration::from_secs(10));

    let mut sync = begin(&monitor);
    assert!(!sync.uncalibrated() && sync.uncalibrated_reason().is_none());
    let want: Vec<Verdict> =
        (0..Q).map(|q| sync.check_slice(&batch(q), Some(&executed(q)), &[]).expect("checked")).collect();
    sync.end(Some(false)).unwrap();
    assert!(want.iter().any(|v| v.alarm()), "the drift crosses the calibrated threshold");

    // Zero-copy submits; even queries collected by verdict(), odd ones by the next submit.
    let mut ep = begin(&monitor);
    let mut got = Vec::new();
    for q in 0..Q {
        let mut buffer = ep.loan(true).unwrap();
        buffer.batch_mut().copy_from_slice(&batch(q));
        buffer.executed_mut().unwrap().copy_from_slice(&executed(q));
        let previous = ep.submit(buffer).expect("submitted");
        assert!(ep.has_pending());
        assert_eq!(previous.is_some(), q > 0 && q % 2 == 0, "query {q}: the next submit collects an odd query");
        got.extend(previous);
        if q % 2 == 0 {
            assert_eq!(ep.next_query(), q as u64, "the index advances with the verdict, not the submit");
            got.push(ep.verdict().expect("verdict"));
            assert!(!ep.has_pending());
        }
    }
    got.push(ep.verdict().expect("the last verdict"));
    assert_eq!(ep.next_query(), Q as u64);
    ep.end(Some(false)).unwrap();
    assert_eq!(got.len(), Q);
    for (q, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_eq!(g.episode_id, ep.id());
        assert_eq!(bits(g), bits(w), "query {q}: async and sync verdicts differ");
    }

    // The copying convenience gives the same verdicts too.
    let mut slices = begin(&monitor);
    for (q, w) in want.iter().enumerate() {
        assert!(slices.submit_slice(&batch(q), Some(&executed(q)), &[]).unwrap().is_none());
        assert_eq!(bits(&slices.verdict().unwrap()), bits(w), "query {q}");
    }
}

#[test]
fn async_errors_are_typed_and_the_episode_goes_on() {
    let daemon = DaemonProcess::start_serving("async-errors", "");
    let monitor = connect(&daemon, Duration::from_secs(10));
    let mut ep = begin(&monitor);
    let invalid = |r: Result<_, ClientError>, what: &str| match r {
        Err(ClientError::InvalidInput(m)) => m,
        Err(e) => panic!("{what}: {e}"),
        Ok(_) => panic!("{what} succeeded"),
    };

    let m = invalid(ep.verdict().map(|_| ()), "a verdict without a submit");
    assert!(m.contains("submit"), "{m}");
    invalid(ep.verdict_within(Duration::ZERO).map(|_| ()), "a zero wait without a submit");
    invalid(ep.submit_slice(&batch(0)[1..], None, &[]).map(|_| ()), "a short batch");
    invalid(ep.submit_slice(&batch(0), Some(&executed(0)[1..]), &[]).map(|_| ()), "a short chunk");
    invalid(ep.submit_slice(&batch(0), None, &[1.0]).map(|_| ()), "a scalar the episode has not");
    let other = begin(&monitor);
    invalid(ep.submit(other.loan(false).unwrap()).map(|_| ()), "another episode's buffer");
    assert!(!ep.has_pending(), "nothing was sent");

    assert!(ep.submit_slice(&batch(0), None, &[]).unwrap().is_none());
    let m = invalid(ep.check_slice(&batch(1), None, &[]).map(|_| ()), "a check while a verdict is uncollected");
    assert!(m.contains("verdict()"), "{m}");
    assert_eq!(ep.verdict().unwrap().query_index, 0, "the submitted query is still collected");

    // A batch the daemon refuses: the same error as check, from verdict; the query is retried.
    let mut bad = batch(1);
    bad[5] = f32::NAN;
    ep.submit_slice(&bad, None, &[]).unwrap();
    match ep.verdict() {
        Err(ClientError::Rejected { code: ErrorCode::NonFinite, .. }) => {}
        other => panic!("a NaN batch: {other:?}"),
    }
    assert_eq!(ep.next_query(), 1);
    ep.submit_slice(&bad, None, &[]).unwrap();
    ep.submit_slice(&batch(1), None, &[]).expect_err("the next submit returns the previous query's refusal");
    assert!(!ep.has_pending(), "the new buffer was not sent");
    ep.submit_slice(&batch(1), None, &[]).unwrap();
    assert_eq!(ep.verdict().unwrap().query_index, 1);

    // Nothing answered yet (the daemon is stopped): the wait ends without a verdict, the query
    // stays submitted and its verdict comes once the daemon goes on.
    {
        let _stopped = Stopped::new(&daemon);
        ep.submit_slice(&batch(2), None, &[]).unwrap();
        assert!(ep.verdict_within(Duration::from_millis(50)).unwrap().is_none());
        assert!(ep.has_pending());
    }
    assert_eq!(ep.verdict().unwrap().query_index, 2);

    // end() collects an uncollected verdict first (the query is scored), then the episode is over.
    ep.submit_slice(&batch(3), None, &[]).unwrap();
    ep.end(Some(true)).unwrap();
    assert!(matches!(ep.verdict(), Err(ClientError::EpisodeEnded(_))));
    assert!(matches!(ep.submit_slice(&batch(4), None, &[]), Err(ClientError::EpisodeEnded(_))));
    let status = sentinel_client::query_status(&daemon.prefix, Duration::from_secs(5)).unwrap();
    assert_eq!(status.checks_served, 4 + 2, "queries 0-3 of this episode scored, and two NaN refusals answered");
}

#[test]
fn a_stalled_daemon_is_resent_to_on_the_async_path_too() {
    let daemon = DaemonProcess::start_serving("async-retry", "");
    let timeout = Duration::from_millis(1000);
    let monitor = connect(&daemon, timeout);
    let mut ep = begin(&monitor);
    ep.submit_slice(&batch(0), None, &[]).unwrap();
    ep.verdict().unwrap();

    // Stalled for 0.7 s: past the resend at half the timeout, within the timeout.
    let v = {
        let stopped = Stopped::new(&daemon);
        ep.submit_slice(&batch(1), None, &[]).unwrap();
        std::thread::scope(|s| {
            s.spawn(move || {
                std::thread::sleep(Duration::from_millis(700));
                drop(stopped);
            });
            ep.verdict()
        })
    }
    .expect("answered within the timeout");
    assert_eq!(v.query_index, 1);
    wait_until(Duration::from_secs(5), "the resend in the daemon's log", || {
        let log = daemon.log();
        log.contains("check resent: answered with the verdict first sent")
            || log.contains("check abandoned by its client")
    });

    // Stalled past the timeout: Unavailable, then the same query index goes through.
    {
        let _stopped = Stopped::new(&daemon);
        ep.submit_slice(&batch(2), None, &[]).unwrap();
        assert!(matches!(ep.verdict(), Err(ClientError::Unavailable(_))));
        assert!(!ep.has_pending());
        assert_eq!(ep.next_query(), 2);
    }
    ep.submit_slice(&batch(2), None, &[]).unwrap();
    assert_eq!(ep.verdict().expect("the episode goes on").query_index, 2);
    ep.end(Some(true)).unwrap();
}

#[test]
fn a_dead_daemon_is_unavailable_to_a_submitted_query() {
    let mut daemon = DaemonProcess::start_serving("async-dead", "");
    let monitor = connect(&daemon, Duration::from_secs(5));
    let mut ep = begin(&monitor);
    ep.submit_slice(&batch(0), None, &[]).unwrap();
    ep.verdict().unwrap();
    // Stopped first so that the query is surely unanswered when the daemon dies.
    daemon.signal(libc::SIGSTOP);
    ep.submit_slice(&batch(1), None, &[]).unwrap();
    daemon.signal(libc::SIGKILL);
    let _ = daemon.child.wait();
    match ep.verdict() {
        Err(ClientError::Unavailable(m)) => {
            assert!(m.contains("died") || m.contains("gone") || m.contains("dropped"), "{m}")
        }
        other => panic!("a dead daemon: {other:?}"),
    }
    // Submitting again fails now or at its verdict, always as Unavailable.
    let again = ep.submit_slice(&batch(1), None, &[]).and_then(|_| ep.verdict());
    assert!(matches!(again, Err(ClientError::Unavailable(_))), "{again:?}");
}

#[test]
fn a_rejected_calibration_file_is_the_episodes_uncalibrated_reason() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dir.path().join("cal")).unwrap();
    let mut bad = calibration();
    *bad.thresholds.get_mut("stac_mmd").unwrap() = -1.0;
    let sealed = sentinel_core::calibration::seal(&toml::to_string(&bad).unwrap());
    std::fs::write(dir.path().join("cal").join(format!("{TASK}.toml")), sealed).unwrap();
    let daemon = DaemonProcess::start_in(common::unique_prefix("async-uncal"), dir, "");
    let monitor = connect(&daemon, Duration::from_secs(10));
    let ep = begin(&monitor);
    assert!(ep.uncalibrated());
    let reason = ep.uncalibrated_reason().expect("the daemon says why");
    assert!(reason.contains("negative") && !reason.starts_with("uncalibrated"), "{reason}");
    let plain = monitor.begin(EpisodeSpec::new("nocal", H, K, B, A)).unwrap();
    assert!(plain.uncalibrated() && plain.uncalibrated_reason().is_none(), "no file: no reason");
}
