//! `sentinel top` against a real `sentineld` (the launcher's, found beside the test binary or
//! by `$SENTINELD_BIN`: build it first, `cargo build -p sentineld`) and a client whose episode
//! turns erratic: `--once`, started before the alarm, prints it within its one refresh; the
//! interactive view under tmux (send-keys, capture-pane) shows it, sorts, filters and quits.
//! The tmux test skips, saying so, only where tmux is not installed.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use sentinel_client::{ConnectOptions, Episode, EpisodeSpec, Monitor};
use sentinel_core::calibration::CalibrationFile;
use sentinel_launcher::{Daemon, DaemonConfig, Launch};

const TASK: &str = "erratic";
const SHAPE: (usize, usize, usize, usize) = (16, 8, 4, 2); // B, h, k, |A|

fn start_daemon(dir: &Path, name: &str) -> Daemon {
    let cal = dir.join("cal");
    std::fs::create_dir_all(&cal).unwrap();
    CalibrationFile::constant(TASK, [("stac_mmd", 0.05), ("output_variance", 10.0)])
        .save(&cal.join("erratic.toml"))
        .unwrap();
    let mut config = DaemonConfig::new(sentinel_launcher::unique_prefix("sentinel-test", name));
    config.tasks.dir = Some(PathBuf::new());
    config.tasks.calibration_dir = Some(cal);
    config.recording.dir = Some(PathBuf::new());
    let mut daemon = Launch::new(config, dir).spawn().expect("sentineld starts (build it: cargo build -p sentineld)");
    daemon.wait_serving(Duration::from_secs(10)).expect("sentineld serves");
    daemon
}

/// Batch of query `q`: a smooth chunk plus small noise; erratic (two modes) from `erratic_at` on.
fn batch(q: usize, erratic_at: usize) -> Vec<f32> {
    let (b, h, _, a) = SHAPE;
    let mut state = 0x9e37_79b9_7f4a_7c15u64 ^ q as u64;
    let mut noise = move || {
        state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        ((state >> 40) as f32 / (1u64 << 24) as f32) - 0.5
    };
    let mut out = vec![0.0f32; b * h * a];
    for s in 0..b {
        let mode = if q >= erratic_at && s % 2 == 1 { 2.0 } else { 0.0 };
        for t in 0..h {
            for c in 0..a {
                out[(s * h + t) * a + c] = (((q * h / 2 + t) as f32) * 0.2 + c as f32).sin() + mode + 0.05 * noise();
            }
        }
    }
    out
}

/// Checks queries until the verdict alarms (the episode turns erratic at query 3); returns
/// the episode, still open, and the query that alarmed.
fn run_until_alarm(monitor: &Monitor) -> (Episode, u64) {
    let (b, h, k, a) = SHAPE;
    let mut episode = monitor.begin(EpisodeSpec::new(TASK, h, k, b, a)).unwrap();
    assert!(!episode.uncalibrated());
    for q in 0..40 {
        let v = episode.check_slice(&batch(q, 3), None, &[]).unwrap();
        if v.alarm() {
            return (episode, v.query_index);
        }
    }
    panic!("the erratic episode never alarmed");
}

fn connect(prefix: &str) -> Monitor {
    Monitor::connect(ConnectOptions { timeout: Duration::from_secs(10), ..ConnectOptions::with_prefix(prefix) })
        .expect("connects")
}

fn top_once(prefix: &str, refresh_ms: u64) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_sentinel"))
        .args(["top", "--once", "--prefix", prefix, "--refresh-ms", &refresh_ms.to_string()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn output(child: std::process::Child) -> String {
    let out = child.wait_with_output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "{text}\n{}", String::from_utf8_lossy(&out.stderr));
    text
}

#[test]
fn top_once_shows_the_alarm_raised_during_its_refresh() {
    let dir = tempfile::tempdir().unwrap();
    let daemon = start_daemon(dir.path(), "top-once");
    let monitor = connect(&daemon.prefix);
    // Started first: its one refresh (3 s) spans the checks, the alarm among them.
    let top = top_once(&daemon.prefix, 3000);
    std::thread::sleep(Duration::from_millis(300));
    let (mut episode, alarm_query) = run_until_alarm(&monitor);
    let id = episode.id();
    let frame = output(top);
    let row =
        frame.lines().find(|l| l.starts_with(&format!("{id:016x}"))).unwrap_or_else(|| panic!("no row:\n{frame}"));
    assert!(row.contains(TASK) && row.contains("ALARM"), "{row}\n{frame}");
    assert!(row.contains("stac_mmd") && row.contains("/0.050 [!"), "the bar is past its threshold: {row}");
    assert!(frame.contains("RECENT ALARMS (1)"), "{frame}");
    assert!(frame.contains(&format!("{id:016x} {TASK:<16} query {alarm_query:>5}  stac_mmd")), "{frame}");
    assert!(frame.contains("open episodes 1"), "the status line: {frame}");
    assert!(frame.contains(" 0 lost"), "{frame}");

    // Ended: a later `--once` learns it from the history a new subscriber is handed.
    episode.end(Some(false)).unwrap();
    let frame = output(top_once(&daemon.prefix, 300));
    assert!(frame.contains("OPEN EPISODES (0"), "{frame}");
    assert!(
        frame.contains(&format!(
            "{id:016x} {TASK:<16} {:>5} queries  failure    ended by client  (alarmed)",
            alarm_query + 1
        )),
        "{frame}"
    );
}

fn tmux(args: &[&str]) -> std::process::Output {
    Command::new("tmux").args(args).output().expect("tmux runs")
}

/// Kills the test's tmux server (its own socket) however the test ends.
struct TmuxServer(String);

impl Drop for TmuxServer {
    fn drop(&mut self) {
        let _ = tmux(&["-S", &self.0, "kill-server"]);
    }
}

#[test]
fn the_interactive_view_under_tmux_shows_sorts_filters_and_quits() {
    if Command::new("tmux").arg("-V").output().is_err() {
        eprintln!("SKIPPED: tmux is not installed (apt-get install -y tmux)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let daemon = start_daemon(dir.path(), "top-tmux");
    let monitor = connect(&daemon.prefix);
    let (episode, _) = run_until_alarm(&monitor);
    let id = episode.id();
    let session = format!("sentinel-top-{}", std::process::id());
    let command = format!("{} top --prefix {} --refresh-ms 200", env!("CARGO_BIN_EXE_sentinel"), daemon.prefix);
    let socket = dir.path().join("tmux.sock");
    let socket = socket.to_str().unwrap();
    let _server = TmuxServer(socket.to_owned());
    let t = |args: &[&str]| {
        let mut all = vec!["-S", socket];
        all.extend_from_slice(args);
        tmux(&all)
    };
    let started = t(&["new-session", "-d", "-s", &session, "-x", "200", "-y", "40", &command]);
    assert!(started.status.success(), "{}", String::from_utf8_lossy(&started.stderr));
    let cap = |s: &str| String::from_utf8_lossy(&t(&["capture-pane", "-p", "-t", s]).stdout).into_owned();
    let wait = |what: &str, ok: &dyn Fn(&str) -> bool| {
        let deadline = Instant::now() + Duration::from_secs(15);
        loop {
            let screen = cap(&session);
            if ok(&screen) {
                return screen;
            }
            assert!(Instant::now() < deadline, "timed out waiting for {what}; the screen:\n{screen}");
            std::thread::sleep(Duration::from_millis(100));
        }
    };
    // A row of the open-episodes table (the recent alarms' lines start with "ALARM").
    let row = format!("│{id:016x} {TASK}");
    let screen = wait("the alarmed row", &|s| s.lines().any(|l| l.contains(&row) && l.contains("ALARM")));
    eprintln!("{screen}");
    assert!(screen.contains("sentinel top") && screen.contains("open episodes 1"), "{screen}");
    assert!(screen.contains(&format!("ALARM {id:016x}")), "recent alarms: {screen}");
    t(&["send-keys", "-t", &session, "s"]);
    wait("sort by task", &|s| s.contains("sort task"));
    t(&["send-keys", "-t", &session, "/", "n", "o", "p", "e", "Enter"]);
    let screen = wait("the filter", &|s| s.contains("task ~ \"nope\""));
    assert!(!screen.contains(&row), "filtered out: {screen}");
    t(&["send-keys", "-t", &session, "/", "Escape"]);
    wait("the filter cleared", &|s| s.contains(&row));
    t(&["send-keys", "-t", &session, "q"]);
    let deadline = Instant::now() + Duration::from_secs(10);
    while t(&["has-session", "-t", &session]).status.success() {
        assert!(Instant::now() < deadline, "`q` did not quit: {}", cap(&session));
        std::thread::sleep(Duration::from_millis(100));
    }
}
