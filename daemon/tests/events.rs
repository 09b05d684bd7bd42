//! The observation stream `<prefix>/events` against a real `sentineld`, read by a plain
//! iceoryx2 subscriber (as a third party would): a calibration reload, then BEGIN, every check
//! with exactly the values of its verdict, and END with its label, in order with consecutive
//! sequence numbers; a subscriber that never reads loses its oldest events, counts them from
//! the sequence numbers, and costs the policy nothing (every check answered); `enabled = false`
//! creates no service.

mod common;

use std::time::{Duration, Instant};

use common::{DaemonProcess, test_batch};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use sentinel_client::{ConnectOptions, EpisodeSpec, Monitor, Verdict};
use sentinel_core::calibration::CalibrationFile;
use sentinel_core::wire::{Event, ServiceNames, decode_text, event_kind, reload_flags, success_label};

type Ipc = ipc_threadsafe::Service;
const SHAPE: (usize, usize, usize, usize) = (16, 8, 4, 2); // B, h, k, |A|

struct Observer {
    _node: Node<Ipc>,
    subscriber: Subscriber<Ipc, Event, ()>,
}

fn subscribe(prefix: &str) -> Result<Observer, String> {
    let names = ServiceNames::new(prefix).unwrap();
    let node = NodeBuilder::new().signal_handling_mode(SignalHandlingMode::Disabled).create::<Ipc>().unwrap();
    let service = node
        .service_builder(&ServiceName::new(&names.events()).unwrap())
        .publish_subscribe::<Event>()
        .open()
        .map_err(|e| format!("{e:?}"))?;
    let subscriber = service.subscriber_builder().create().map_err(|e| format!("{e:?}"))?;
    Ok(Observer { _node: node, subscriber })
}

impl Observer {
    /// Every event waiting, in order.
    fn drain(&self, out: &mut Vec<Event>) {
        while let Some(sample) = self.subscriber.receive().unwrap() {
            out.push(*sample.payload());
        }
    }

    /// Receives until an event satisfies `last` (up to 20 s).
    fn until(&self, out: &mut Vec<Event>, what: &str, last: impl Fn(&Event) -> bool) {
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            self.drain(out);
            if out.iter().any(&last) {
                return;
            }
            assert!(Instant::now() < deadline, "timed out waiting for {what}; got {} events", out.len());
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

fn connect(prefix: &str) -> Monitor {
    Monitor::connect(ConnectOptions { timeout: Duration::from_secs(10), ..ConnectOptions::with_prefix(prefix) })
        .expect("connects")
}

fn assert_consecutive(events: &[Event]) {
    for pair in events.windows(2) {
        assert_eq!(pair[1].sequence, pair[0].sequence + 1, "a gap: {} then {}", pair[0].sequence, pair[1].sequence);
    }
}

fn assert_same_as_verdict(e: &Event, v: &Verdict) {
    assert_eq!(e.kind, event_kind::CHECK);
    assert_eq!((e.episode_id, e.query_index), (v.episode_id, v.query_index));
    assert_eq!(e.values.map(f64::to_bits), v.values.map(f64::to_bits), "values of query {}", v.query_index);
    assert_eq!(e.scores.map(f64::to_bits), v.scores.map(f64::to_bits), "scores of query {}", v.query_index);
    assert_eq!(e.thresholds.map(f64::to_bits), v.thresholds.map(f64::to_bits));
    assert_eq!(
        (e.flags, e.detector_mask, e.alarm_mask, e.alarm_detectors, e.vlm_status, e.error),
        (v.flags, v.detector_mask, v.alarm_mask, v.alarm_detectors, v.vlm_status, v.error)
    );
    assert_eq!(e.compute_us.to_bits(), v.compute_us.to_bits());
}

#[test]
fn a_subscriber_sees_the_reload_begin_every_check_and_the_end_in_order() {
    let daemon = DaemonProcess::start_serving("events-order", "");
    let observer = subscribe(&daemon.prefix).expect("the daemon created <prefix>/events");
    let mut events = Vec::new();
    // A calibration appears: the poll reloads it and says so on the stream.
    CalibrationFile::constant("alarming", [("stac_mmd", 1e-6), ("output_variance", 10.0)])
        .save(&daemon.calibrations().join("alarming.toml"))
        .unwrap();
    observer.until(&mut events, "the reload", |e| e.kind == event_kind::RELOAD && e.calibrated_tasks == 1);
    let reload = events.last().unwrap();
    assert_eq!((reload.rejected_files, reload.flags & reload_flags::FORCED), (0, 0));
    assert!(reload.flags & reload_flags::CHANGED != 0);

    let (b, h, k, a) = SHAPE;
    let monitor = connect(&daemon.prefix);
    let mut episode = monitor.begin(EpisodeSpec::new("alarming", h, k, b, a)).unwrap();
    assert!(!episode.uncalibrated());
    let verdicts: Vec<Verdict> =
        (0..8).map(|q| episode.check_slice(&test_batch(5, q, b, h, a, Some(3)), None, &[]).unwrap()).collect();
    assert!(verdicts.iter().any(Verdict::alarm), "the drifting episode alarms");
    let id = episode.id();
    episode.end(Some(true)).unwrap();
    observer.until(&mut events, "the END", |e| e.kind == event_kind::END);

    assert_consecutive(&events);
    let start = events.iter().position(|e| e.kind == event_kind::BEGIN).expect("a BEGIN");
    let episode_events = &events[start..];
    assert_eq!(episode_events.len(), 1 + 8 + 1, "BEGIN, 8 checks, END and nothing else");
    let begin = &episode_events[0];
    assert_eq!(begin.episode_id, id);
    assert_eq!(decode_text(&begin.task), Ok("alarming"));
    assert_eq!((begin.batch, begin.horizon, begin.exec_horizon, begin.action_dim), (16, 8, 4, 2));
    assert_eq!(begin.flags & sentinel_core::wire::control_flags::UNCALIBRATED, 0);
    for (e, v) in episode_events[1..9].iter().zip(&verdicts) {
        assert_same_as_verdict(e, v);
        assert_eq!(decode_text(&e.task), Ok("alarming"));
        assert_eq!(e.alarm(), v.alarm());
    }
    let end = &episode_events[9];
    assert_eq!((end.episode_id, end.query_index, end.success, end.aborted), (id, 8, success_label::SUCCESS, 0));
    assert_eq!(decode_text(&end.text), Ok("ended by client"));
    let last = verdicts.last().unwrap();
    assert_eq!(end.scores.map(f64::to_bits), last.scores.map(f64::to_bits));
    assert_eq!((end.alarm_mask, end.alarm()), (last.alarm_mask, last.alarm()));
    assert!(events.windows(2).all(|w| w[0].unix_ns <= w[1].unix_ns), "time stamps in order");
}

#[test]
fn a_subscriber_that_never_reads_loses_its_oldest_events_and_can_count_them() {
    let daemon = DaemonProcess::start_serving("events-overflow", "\n[events]\nbuffer = 4\nhistory = 0\n");
    let observer = subscribe(&daemon.prefix).expect("the daemon created <prefix>/events");
    let (b, h, k, a) = SHAPE;
    let monitor = connect(&daemon.prefix);
    let mut episode = monitor.begin(EpisodeSpec::new("free", h, k, b, a)).unwrap();
    for q in 0..30 {
        let v = episode.check_slice(&test_batch(6, q, b, h, a, None), None, &[]).unwrap();
        assert_eq!((v.error, v.query_index), (0, q as u64), "every check is answered");
    }
    episode.end(None).unwrap();
    // Nothing was read while the episode ran: only the newest 4 events are left.
    let mut events = Vec::new();
    observer.until(&mut events, "the END", |e| e.kind == event_kind::END);
    assert_eq!(events.len(), 4, "the queue holds `buffer` events");
    assert_consecutive(&events);
    let end = events.last().unwrap();
    assert_eq!((end.success, end.aborted, end.query_index), (success_label::UNKNOWN, 0, 30));
    // BEGIN, 30 checks, END were published (sequence 1 is the first event of this daemon).
    assert!(end.sequence >= 32, "sequence {}", end.sequence);
    let lost = events[0].sequence - 1;
    assert_eq!(lost + events.len() as u64, end.sequence, "what was lost is what the sequence numbers skip");
    assert!(events[..3].iter().all(|e| e.kind == event_kind::CHECK && e.episode_id == end.episode_id));
    // The daemon still serves, and the subscriber reads what comes next.
    let mut again = monitor.begin(EpisodeSpec::new("free", h, k, b, a)).unwrap();
    again.end(Some(false)).unwrap();
    let mut more = Vec::new();
    observer.until(&mut more, "the second END", |e| e.kind == event_kind::END);
    assert_eq!(more.len(), 2);
    assert_eq!(more[0].sequence, end.sequence + 1);
    assert_eq!((more[0].kind, more[1].kind, more[1].success), (event_kind::BEGIN, event_kind::END, 0));
}

#[test]
fn events_off_creates_no_service() {
    let daemon = DaemonProcess::start_serving("events-off", "\n[events]\nenabled = false\n");
    assert!(subscribe(&daemon.prefix).is_err(), "no <prefix>/events service");
    let monitor = connect(&daemon.prefix);
    let (b, h, k, a) = SHAPE;
    let mut episode = monitor.begin(EpisodeSpec::new("free", h, k, b, a)).unwrap();
    episode.check_slice(&test_batch(1, 0, b, h, a, None), None, &[]).unwrap();
    episode.end(None).unwrap();
}
