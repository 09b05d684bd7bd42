//! The Prometheus endpoint of a real `sentineld` (`[metrics]`, docs/metrics.md): the test does
//! a known number of checks, episodes, refusals and alarms, scrapes `/metrics` over HTTP and
//! checks that every counter equals what it did; other paths answer 404, other methods 405; a
//! connection past `metrics.max_connections` is closed at once and counted; with `[metrics]`
//! left out the daemon listens on no TCP socket at all. (The Python suite parses the same text
//! with prometheus_client's parser: client-py/tests/test_metrics_scrape.py.)

mod common;
#[path = "../vlm/tests/mock/mod.rs"]
mod mock;

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

use common::{
    DaemonProcess, RawClient, begin_request, check_header, check_until, openai_vlm_toml, test_batch, unique_prefix,
    vlm_episode_spec, wait_until,
};
use sentinel_client::{ConnectOptions, EpisodeSpec, Monitor};
use sentinel_core::calibration::CalibrationFile;
use sentinel_core::wire::{CheckHeader, ControlRequest, error_code, op};

const LONG: Duration = Duration::from_secs(30);
const SHAPE: (usize, usize, usize, usize) = (16, 8, 4, 2); // B, h, k, |A|

fn calibration(task: &str, stac_mmd: f64) -> CalibrationFile {
    CalibrationFile::constant(task, [("stac_mmd", stac_mmd), ("output_variance", 1e9)])
}

/// The address the daemon logged for its endpoint (`listen` port 0: a free port).
fn metrics_address(daemon: &DaemonProcess) -> SocketAddr {
    let mut found = None;
    wait_until(LONG, "the metrics endpoint's log line", || {
        let log = daemon.log();
        found = log.lines().find_map(|l| {
            let rest = l.split("metrics endpoint listening on http://").nth(1)?;
            rest.split("/metrics").next()?.parse().ok()
        });
        found.is_some()
    });
    found.unwrap()
}

/// One HTTP/1.1 request; (status, body), or `None` when the connection was closed unanswered.
fn try_http(address: SocketAddr, method: &str, path: &str) -> Option<(u16, String)> {
    let mut s = TcpStream::connect(address).ok()?;
    s.set_read_timeout(Some(LONG)).unwrap();
    write!(s, "{method} {path} HTTP/1.1\r\nHost: {address}\r\nConnection: close\r\n\r\n").ok()?;
    let mut raw = String::new();
    s.read_to_string(&mut raw).ok()?;
    let (head, body) = raw.split_once("\r\n\r\n")?;
    let status = head.split_whitespace().nth(1).and_then(|c| c.parse().ok())?;
    Some((status, body.to_string()))
}

fn http(address: SocketAddr, method: &str, path: &str) -> (u16, String) {
    try_http(address, method, path).expect("an HTTP answer")
}

/// The samples of a scrape: (name, labels) -> value. A minimal reader of the lines this daemon
/// writes (label values without quotes or escapes); the Python suite uses a real parser.
fn samples(text: &str) -> BTreeMap<(String, BTreeMap<String, String>), f64> {
    let mut out = BTreeMap::new();
    for line in text.lines().filter(|l| !l.starts_with('#') && !l.is_empty()) {
        let (series, value) = line.rsplit_once(' ').unwrap();
        let value: f64 = match value {
            "+Inf" => f64::INFINITY,
            v => v.parse().unwrap_or_else(|_| panic!("{line}")),
        };
        let (name, labels) = match series.split_once('{') {
            Some((name, rest)) => {
                let labels = rest.trim_end_matches('}');
                let map = labels
                    .split("\",")
                    .filter(|p| !p.is_empty())
                    .map(|p| {
                        let (k, v) = p.split_once("=\"").unwrap();
                        (k.to_string(), v.trim_end_matches('"').to_string())
                    })
                    .collect();
                (name.to_string(), map)
            }
            None => (series.to_string(), BTreeMap::new()),
        };
        out.insert((name, labels), value);
    }
    out
}

struct Scrape(BTreeMap<(String, BTreeMap<String, String>), f64>);

impl Scrape {
    fn take(address: SocketAddr) -> Scrape {
        let (status, body) = http(address, "GET", "/metrics");
        assert_eq!(status, 200, "{body}");
        Scrape(samples(&body))
    }

    /// The value of the series `name{labels}` (exactly those labels), if present.
    fn get(&self, name: &str, labels: &[(&str, &str)]) -> Option<f64> {
        let labels = labels.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        self.0.get(&(name.to_string(), labels)).copied()
    }

    fn value(&self, name: &str, labels: &[(&str, &str)]) -> f64 {
        self.get(name, labels).unwrap_or_else(|| panic!("no series {name}{labels:?}"))
    }
}

/// The TCP sockets `pid` listens on (from its fds and /proc/net/tcp{,6}): their local ports.
fn listening_ports(pid: i32) -> Vec<u16> {
    let inodes: Vec<String> = std::fs::read_dir(format!("/proc/{pid}/fd"))
        .unwrap()
        .flatten()
        .filter_map(|e| std::fs::read_link(e.path()).ok())
        .filter_map(|l| l.to_str()?.strip_prefix("socket:[")?.strip_suffix(']').map(str::to_owned))
        .collect();
    let mut ports = Vec::new();
    for table in ["tcp", "tcp6"] {
        let text = std::fs::read_to_string(format!("/proc/{pid}/net/{table}")).unwrap_or_default();
        for line in text.lines().skip(1) {
            let f: Vec<&str> = line.split_whitespace().collect();
            if f.len() > 9 && f[3] == "0A" && inodes.iter().any(|i| i == f[9]) {
                let port = f[1].rsplit(':').next().unwrap();
                ports.push(u16::from_str_radix(port, 16).unwrap());
            }
        }
    }
    ports
}

fn shaped_header(episode_id: u64, query_index: u64) -> CheckHeader {
    let (b, h, _, a) = SHAPE;
    check_header(episode_id, query_index, b, h, a)
}

#[test]
fn a_scrape_counts_what_the_clients_did() {
    let dir = tempfile::tempdir().unwrap();
    let cal = dir.path().join("cal");
    std::fs::create_dir_all(&cal).unwrap();
    calibration("alarming", 1e-6).save(&cal.join("alarming.toml")).unwrap();
    let mut daemon = DaemonProcess::start_in(
        unique_prefix("metrics"),
        dir,
        "[metrics]\nlisten = \"127.0.0.1:0\"\nmax_connections = 2\ntimeout_s = 2.0\n",
    );
    let address = metrics_address(&daemon);
    assert_eq!(listening_ports(daemon.pid()), vec![address.port()], "one listener: the endpoint");
    let (b, h, k, a) = SHAPE;

    // Before any client: the series of checks naming no episode exist, at zero.
    let s = Scrape::take(address);
    assert_eq!(s.value("sentinel_checks_total", &[("task", ""), ("outcome", "unknown_episode")]), 0.0);
    assert_eq!(s.value("sentinel_calibrated_tasks", &[]), 1.0);
    assert_eq!(s.value("sentinel_build_info", &[("version", env!("CARGO_PKG_VERSION"))]), 1.0);

    let monitor = Monitor::connect(ConnectOptions {
        timeout: Duration::from_secs(10),
        ..ConnectOptions::with_prefix(&daemon.prefix)
    })
    .unwrap();
    // A calibrated task: 8 drifting checks raise the alarm (stac_mmd); ended as a failure.
    let mut e = monitor.begin(EpisodeSpec::new("alarming", h, k, b, a)).unwrap();
    let mut alarms = 0;
    for q in 0..8 {
        alarms += e.check_slice(&test_batch(3, q, b, h, a, Some(3)), None, &[]).unwrap().alarm() as usize;
    }
    assert!(alarms > 0, "the calibrated task alarms");
    e.end(Some(false)).unwrap();
    // An uncalibrated task: 5 checks, ended as a success.
    let mut e = monitor.begin(EpisodeSpec::new("plain", h, k, b, a)).unwrap();
    for q in 0..5 {
        assert!(!e.check_slice(&test_batch(4, q, b, h, a, None), None, &[]).unwrap().alarm());
    }
    e.end(Some(true)).unwrap();

    // A raw client: 2 good checks, one out of order, one for an unknown episode, then BYE with
    // its episode open (aborted: client_left).
    let raw = RawClient::open(&daemon.prefix);
    let begun = raw.control(begin_request("plain", h, k, b, a));
    assert_eq!(begun.error, 0);
    for q in 0..2 {
        let v = raw.check(shaped_header(begun.episode_id, q), &test_batch(5, q as usize, b, h, a, None));
        assert_eq!(v.error, 0);
    }
    let v = raw.check(shaped_header(begun.episode_id, 7), &test_batch(5, 7, b, h, a, None));
    assert_eq!(v.error, error_code::OUT_OF_ORDER);
    let v = raw.check(shaped_header(0x1234_5678_9abc, 0), &test_batch(5, 0, b, h, a, None));
    assert_eq!(v.error, error_code::UNKNOWN_EPISODE);
    assert_eq!(raw.control(ControlRequest { op: op::BYE, ..Default::default() }).error, 0);

    let s = Scrape::take(address);
    let checks = |task: &str, outcome: &str| s.value("sentinel_checks_total", &[("task", task), ("outcome", outcome)]);
    assert_eq!(checks("alarming", "ok"), 8.0);
    assert_eq!(checks("plain", "ok"), 7.0);
    assert_eq!(checks("plain", "out_of_order"), 1.0);
    assert_eq!(checks("plain", "non_finite"), 0.0, "every outcome has a series from the task's first BEGIN");
    assert_eq!(checks("", "unknown_episode"), 1.0);
    let total: f64 = s.0.iter().filter(|((name, _), _)| name == "sentinel_checks_total").map(|(_, v)| v).sum();
    assert_eq!(total, 17.0, "every check answered is counted once");
    assert_eq!(s.value("sentinel_episodes_begun_total", &[("task", "alarming")]), 1.0);
    assert_eq!(s.value("sentinel_episodes_begun_total", &[("task", "plain")]), 2.0);
    assert_eq!(s.value("sentinel_episodes_ended_total", &[("task", "alarming"), ("success", "false")]), 1.0);
    assert_eq!(s.value("sentinel_episodes_ended_total", &[("task", "plain"), ("success", "true")]), 1.0);
    assert_eq!(s.value("sentinel_episodes_ended_total", &[("task", "plain"), ("success", "false")]), 0.0);
    assert_eq!(s.value("sentinel_episodes_aborted_total", &[("task", "plain"), ("reason", "client_left")]), 1.0);
    assert_eq!(s.value("sentinel_alarms_total", &[("task", "alarming"), ("detector", "stac_mmd")]), 1.0);
    assert_eq!(s.value("sentinel_alarms_total", &[("task", "alarming"), ("detector", "output_variance")]), 0.0);
    assert_eq!(s.get("sentinel_alarms_total", &[("task", "plain"), ("detector", "stac_mmd")]), None, "uncalibrated");
    assert_eq!(s.value("sentinel_alarmed_episodes_total", &[("task", "alarming")]), 1.0);
    assert_eq!(s.value("sentinel_alarmed_episodes_total", &[("task", "plain")]), 0.0);
    // Compute times of the scored checks (the refused one is not one).
    assert_eq!(s.value("sentinel_check_compute_seconds_count", &[("task", "alarming")]), 8.0);
    assert_eq!(s.value("sentinel_check_compute_seconds_count", &[("task", "plain")]), 7.0);
    assert_eq!(s.value("sentinel_check_compute_seconds_bucket", &[("task", "plain"), ("le", "+Inf")]), 7.0);
    let sum = s.value("sentinel_check_compute_seconds_sum", &[("task", "plain")]);
    assert!(sum > 0.0 && sum < 7.0, "{sum}");
    assert_eq!(s.value("sentinel_open_episodes", &[]), 0.0);
    assert_eq!(s.value("sentinel_clients", &[]), 1.0, "the Monitor is still connected; the raw client left");
    assert_eq!(s.value("sentinel_recording_failures_total", &[]), 0.0);
    // Recording is on (the test config): its bytes and finished folders, once the writer is done.
    wait_until(LONG, "3 recordings written", || {
        let s = Scrape::take(address);
        s.value("sentinel_recordings_written_total", &[]) == 3.0
            && s.value("sentinel_recording_bytes_written_total", &[]) > 0.0
    });

    // SIGHUP: one forced reload.
    assert_eq!(Scrape::take(address).get("sentinel_calibration_reloads_total", &[("trigger", "sighup")]), None);
    daemon.signal(libc::SIGHUP);
    wait_until(LONG, "a SIGHUP reload counted", || {
        Scrape::take(address).get("sentinel_calibration_reloads_total", &[("trigger", "sighup")]) == Some(1.0)
    });

    // Other paths and methods.
    assert_eq!(http(address, "GET", "/").0, 404);
    assert_eq!(http(address, "GET", "/metrics/x").0, 404);
    assert_eq!(http(address, "POST", "/metrics").0, 405);
    let (status, body) = http(address, "HEAD", "/metrics");
    assert_eq!((status, body.as_str()), (200, ""));

    // Two idle connections hold both slots: a third is closed at once, unanswered; once the idle
    // ones time out (metrics.timeout_s) the endpoint serves again and shows the refusal. (A
    // machine so slow that the idle ones timed out before the third came gets another try.)
    let mut closed = false;
    for _ in 0..5 {
        let idle: Vec<TcpStream> = (0..2).map(|_| TcpStream::connect(address).unwrap()).collect();
        closed = try_http(address, "GET", "/metrics").is_none();
        drop(idle);
        if closed {
            break;
        }
    }
    assert!(closed, "a connection past metrics.max_connections is closed unanswered");
    let mut refused = 0.0;
    wait_until(LONG, "the endpoint serves again", || {
        let Some((200, body)) = try_http(address, "GET", "/metrics") else { return false };
        refused = Scrape(samples(&body)).value("sentinel_metrics_connections_refused_total", &[]);
        true
    });
    assert!(refused >= 1.0, "{refused}");
    daemon.stop();
}

/// The VLM series: a local OpenAI-compatible server answering "failure"; the scrape counts every
/// request the episode's answers hold (status, latency) and the decisions, and the VLM alarm.
#[test]
fn vlm_requests_and_the_vlm_alarm_are_counted() {
    use mock::{Api, Expect, MockServer, Reply, answer, red_blue_frame};
    let server = MockServer::start(Expect::new(Api::OpenAi, "metrics-model", None), |_| {
        Reply::Answer(answer("**Overall assessment:** failure"))
    });
    let vlm = openai_vlm_toml(
        &server.url("/v1"),
        "metrics-model",
        "",
        "timeout_s = 30\nretries = 0",
        "schedule = { every_seconds = 0.5 }\ncalls_per_episode = 3",
    );
    let daemon = DaemonProcess::start_with_vlm("metrics-vlm", &vlm, "[metrics]\nlisten = \"127.0.0.1:0\"\n");
    let address = metrics_address(&daemon);
    let monitor = Monitor::connect(ConnectOptions {
        timeout: Duration::from_secs(10),
        ..ConnectOptions::with_prefix(&daemon.prefix)
    })
    .unwrap();
    let mut e = monitor.begin(vlm_episode_spec("vlmtask")).unwrap();
    let frame = red_blue_frame();
    let q = check_until(
        &mut e,
        (frame.height(), frame.width(), frame.pixels()),
        LONG,
        "the VLM's alarm in a verdict",
        |v| v.vlm_alarm(),
    );
    e.end(Some(false)).unwrap();
    // Every query of the episode has landed once none is in flight.
    let mut record = None;
    wait_until(LONG, "the episode's last VLM query", || {
        let r = e.vlm_answers().unwrap().record;
        let done = !r.status.in_flight;
        record = Some(r);
        done
    });
    let record = record.unwrap();
    let requests = record.queries.iter().map(|q| q.answers.len()).sum::<usize>() as f64;
    assert!(requests >= 1.0);
    let provider = [("provider", "openai_compatible")];
    wait_until(LONG, "every VLM request counted", || {
        Scrape::take(address).get("sentinel_vlm_request_seconds_count", &provider) == Some(requests)
    });
    let s = Scrape::take(address);
    let labels = |k: &'static str, v: &'static str| [("provider", "openai_compatible"), (k, v)];
    assert_eq!(s.value("sentinel_vlm_requests_total", &labels("status", "ok")), requests);
    assert_eq!(s.get("sentinel_vlm_requests_total", &labels("status", "error")), None);
    assert_eq!(s.value("sentinel_vlm_queries_total", &labels("state", "failure")), record.queries.len() as f64);
    assert_eq!(
        s.value("sentinel_vlm_request_seconds_bucket", &[("provider", "openai_compatible"), ("le", "+Inf")]),
        requests
    );
    assert_eq!(s.value("sentinel_alarms_total", &[("task", "vlmtask"), ("detector", "vlm")]), 1.0);
    assert_eq!(s.value("sentinel_alarmed_episodes_total", &[("task", "vlmtask")]), 1.0, "combine = or");
    assert_eq!(s.value("sentinel_checks_total", &[("task", "vlmtask"), ("outcome", "ok")]), q as f64);
}

#[test]
fn without_metrics_the_daemon_listens_on_no_tcp_port() {
    let daemon = DaemonProcess::start_serving("metrics-off", "");
    assert!(!daemon.log().contains("metrics endpoint listening"));
    assert_eq!(listening_ports(daemon.pid()), Vec::<u16>::new());
}

#[test]
fn a_taken_address_is_a_start_up_error_naming_the_key() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let address = taken.local_addr().unwrap();
    let mut daemon = DaemonProcess::start("metrics-taken", &format!("[metrics]\nlisten = \"{address}\"\n"));
    let status = daemon.child.wait().unwrap();
    assert!(!status.success());
    let log = daemon.log();
    assert!(log.contains("metrics.listen") && log.contains(&address.to_string()), "{log}");
    // The OS error is written once (it was doubled: the message and its source both held it).
    let line = log.lines().find(|l| l.contains("cannot listen")).unwrap_or_else(|| panic!("{log}"));
    assert_eq!(line.matches("os error").count(), 1, "{line}");
    assert!(line.ends_with("cannot listen: Address already in use (os error 98)"), "{line}");
}
