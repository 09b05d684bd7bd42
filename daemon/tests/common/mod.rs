//! Helpers of the integration tests: a real `sentineld` process per test (unique service
//! prefix, own temp folders), real client processes (this test binary re-run in client mode),
//! and a raw wire-level client written against iceoryx2 alone, as a third party would.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use iceoryx2::port::client::Client;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use sentinel_core::wire::{CheckHeader, ControlRequest, ControlResponse, ServiceNames, Verdict};

static COUNTER: AtomicUsize = AtomicUsize::new(0);

/// A service prefix no other test (or test run) uses.
pub fn unique_prefix(name: &str) -> String {
    let nanos = SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_nanos() % 1_000_000_000;
    format!("sentinel-test/{name}-{}-{}-{nanos}", std::process::id(), COUNTER.fetch_add(1, Ordering::Relaxed))
}

/// A running `sentineld`; SIGTERM and wait on drop.
pub struct DaemonProcess {
    pub child: Child,
    pub prefix: String,
    pub dir: tempfile::TempDir,
    pub config_path: PathBuf,
    pub log_path: PathBuf,
}

impl DaemonProcess {
    /// [`DaemonProcess::start`], then waits (up to 10 s) until the daemon serves: a raw client
    /// opens the services without waiting for them.
    pub fn start_serving(tag: &str, extra_config: &str) -> DaemonProcess {
        let daemon = DaemonProcess::start(tag, extra_config);
        let options = sentinel_client::ConnectOptions {
            timeout: Duration::from_secs(10),
            ..sentinel_client::ConnectOptions::with_prefix(&daemon.prefix)
        };
        drop(sentinel_client::Monitor::connect(options).expect("the test daemon serves"));
        daemon
    }

    /// Starts a daemon with `extra` TOML appended to a test config (recording into
    /// `<dir>/rec`, calibrations from `<dir>/cal`).
    pub fn start(name: &str, extra: &str) -> DaemonProcess {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("cal")).unwrap();
        Self::start_in(unique_prefix(name), dir, extra)
    }

    /// Starts (or restarts) a daemon for `prefix` using the folders of `dir`.
    pub fn start_in(prefix: String, dir: tempfile::TempDir, extra: &str) -> DaemonProcess {
        let config_path = dir.path().join("sentineld.toml");
        let config = format!(
            "[service]\nprefix = \"{prefix}\"\ntick_ms = 20\nliveness_ms = 100\n{extra}\n[tasks]\ndir = \"\"\ncalibration_dir = \"{}\"\nreload_poll_s = 0.2\n[recording]\ndir = \"{}\"\n[log]\nfilter = \"sentineld=debug\"\n",
            dir.path().join("cal").display(),
            dir.path().join("rec").display()
        );
        std::fs::write(&config_path, config).unwrap();
        let log_path = dir.path().join(format!("sentineld-{}.log", COUNTER.fetch_add(1, Ordering::Relaxed)));
        let log = std::fs::File::create(&log_path).unwrap();
        let child = Command::new(env!("CARGO_BIN_EXE_sentineld"))
            .arg("--config")
            .arg(&config_path)
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("sentineld starts");
        DaemonProcess { child, prefix, dir, config_path, log_path }
    }

    pub fn recordings(&self) -> PathBuf {
        self.dir.path().join("rec")
    }

    pub fn calibrations(&self) -> PathBuf {
        self.dir.path().join("cal")
    }

    pub fn pid(&self) -> i32 {
        self.child.id() as i32
    }

    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(self.pid(), sig) };
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log_path).unwrap_or_default()
    }

    /// SIGTERM, then waits for the exit (SIGKILL after 10 s).
    pub fn stop(&mut self) -> Option<std::process::ExitStatus> {
        self.signal(libc::SIGTERM);
        let deadline = Instant::now() + Duration::from_secs(10);
        while Instant::now() < deadline {
            if let Ok(Some(status)) = self.child.try_wait() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
        None
    }

    /// Gives the folders back (after the process ended) for a restart.
    pub fn into_dir(mut self) -> (String, tempfile::TempDir) {
        let _ = self.child.wait();
        let dir = std::mem::replace(&mut self.dir, tempfile::tempdir().unwrap());
        (self.prefix.clone(), dir)
    }
}

impl Drop for DaemonProcess {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            self.stop();
        }
    }
}

/// Stops the daemon (SIGSTOP) while it lives; continues it when dropped, even on a panic.
pub struct Stopped<'a>(&'a DaemonProcess);

impl<'a> Stopped<'a> {
    /// SIGSTOPs `daemon`.
    pub fn new(daemon: &'a DaemonProcess) -> Self {
        daemon.signal(libc::SIGSTOP);
        Stopped(daemon)
    }
}

impl Drop for Stopped<'_> {
    fn drop(&mut self) {
        self.0.signal(libc::SIGCONT);
    }
}

/// Waits until `f` holds (polling), panicking with `what` after `timeout`.
pub fn wait_until(timeout: Duration, what: &str, mut f: impl FnMut() -> bool) {
    let deadline = Instant::now() + timeout;
    while !f() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The single episode folder recorded under `<rec>/<task>/`, once complete.
pub fn recorded_episodes(rec: &Path, task: &str) -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(rec.join(task))
        .map(|entries| {
            entries
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.is_dir() && !p.to_string_lossy().contains(".partial-"))
                .collect()
        })
        .unwrap_or_default();
    dirs.sort();
    dirs
}

/// What a client process does (passed as JSON in `SENTINEL_TEST_CLIENT`).
#[derive(serde::Serialize, serde::Deserialize, Debug, Clone)]
pub struct ClientPlan {
    pub prefix: String,
    pub task: String,
    pub queries: usize,
    pub batch: usize,
    pub horizon: usize,
    pub exec: usize,
    pub action_dim: usize,
    pub seed: u64,
    /// After this many checks: print READY and sleep (to be killed).
    pub hang_after: Option<usize>,
    /// One JSON line per verdict.
    pub out: PathBuf,
}

/// Starts this test binary as a client process running `plan`.
pub fn spawn_client(plan: &ClientPlan) -> Child {
    Command::new(std::env::current_exe().unwrap())
        .args(["--ignored", "--exact", "client_process", "--nocapture", "--test-threads=1"])
        .env("SENTINEL_TEST_CLIENT", serde_json::to_string(plan).unwrap())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("client process starts")
}

/// Waits for a client process to print READY.
pub fn wait_ready(child: &mut Child) {
    let stdout = child.stdout.take().unwrap();
    let mut lines = BufReader::new(stdout).lines();
    loop {
        match lines.next() {
            Some(Ok(line)) if line.contains("READY") => return,
            Some(Ok(_)) => continue,
            _ => panic!("client process ended before READY"),
        }
    }
}

/// Deterministic test batch `[B, h, A]` of query `q`; from `drift_at` on the samples split
/// into two modes.
pub fn test_batch(seed: u64, q: usize, b: usize, h: usize, a: usize, drift_at: Option<usize>) -> Vec<f32> {
    use rand::{RngExt, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed.wrapping_mul(1_000_003).wrapping_add(q as u64));
    let mut out = vec![0.0f32; b * h * a];
    for s in 0..b {
        let mode = if drift_at.is_some_and(|d| q >= d) && s % 2 == 1 { 2.0 } else { 0.0 };
        for t in 0..h {
            for c in 0..a {
                let base = (((q * h / 2 + t) as f32) * 0.2 + c as f32).sin();
                out[(s * h + t) * a + c] = base + mode + 0.1 * (rng.random::<f32>() - 0.5);
            }
        }
    }
    out
}

type Ipc = ipc_threadsafe::Service;

/// A check sent by a [`RawClient`], not yet answered.
pub type RawPendingCheck = iceoryx2::pending_response::PendingResponse<Ipc, [f32], CheckHeader, Verdict, ()>;

/// A client speaking the wire protocol with iceoryx2 alone (no sentinel-client), polling for
/// answers: what a third-party client does with the official bindings.
pub struct RawClient {
    pub node: Node<Ipc>,
    control: Client<Ipc, ControlRequest, (), ControlResponse, ()>,
    check: Client<Ipc, [f32], CheckHeader, Verdict, ()>,
    wake: Notifier<Ipc>,
}

impl RawClient {
    pub fn open(prefix: &str) -> RawClient {
        let names = ServiceNames::new(prefix).unwrap();
        let node = NodeBuilder::new().signal_handling_mode(SignalHandlingMode::Disabled).create::<Ipc>().unwrap();
        let name = |n: String| ServiceName::new(&n).unwrap();
        let control = node
            .service_builder(&name(names.control()))
            .request_response::<ControlRequest, ControlResponse>()
            .open()
            .unwrap()
            .client_builder()
            .create()
            .unwrap();
        let check = node
            .service_builder(&name(names.check()))
            .request_response::<[f32], Verdict>()
            .request_user_header::<CheckHeader>()
            .open()
            .unwrap()
            .client_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .unwrap();
        let wake = node
            .service_builder(&name(names.daemon_wake()))
            .event()
            .open()
            .unwrap()
            .notifier_builder()
            .create()
            .unwrap();
        RawClient { node, control, check, wake }
    }

    pub fn control(&self, mut request: ControlRequest) -> ControlResponse {
        request.set_node_id(self.node.id().value());
        request.pid = std::process::id();
        self.control_as_is(request)
    }

    /// This client's node id.
    pub fn node_id(&self) -> u128 {
        self.node.id().value()
    }

    /// Sends `request` as it is (its node id untouched) and waits for the answer.
    pub fn control_as_is(&self, request: ControlRequest) -> ControlResponse {
        let pending = self.control.send_copy(request).unwrap();
        self.wake.notify().unwrap();
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            if let Some(r) = pending.receive().unwrap() {
                return *r.payload();
            }
            assert!(Instant::now() < deadline, "no control answer");
            std::thread::sleep(Duration::from_micros(200));
        }
    }

    /// Sends a check without waiting for its verdict.
    pub fn send_check(&self, header: CheckHeader, payload: &[f32]) -> RawPendingCheck {
        let mut request = self.check.loan_slice_uninit(payload.len().max(1)).unwrap();
        *request.user_header_mut() = header;
        let request =
            if payload.is_empty() { request.write_from_fn(|_| 0.0) } else { request.write_from_slice(payload) };
        let pending = request.send().unwrap();
        self.wake.notify().unwrap();
        pending
    }

    pub fn check(&self, header: CheckHeader, payload: &[f32]) -> Verdict {
        let pending = self.send_check(header, payload);
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            if let Some(r) = pending.receive().unwrap() {
                return *r.payload();
            }
            assert!(Instant::now() < deadline, "no verdict");
            std::thread::sleep(Duration::from_micros(200));
        }
    }
}
