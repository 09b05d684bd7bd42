//! Helpers of the integration tests: a real `sentineld` process per test (unique service
//! prefix, own temp folders), real client processes (this test binary re-run in client mode),
//! and a raw wire-level client written against iceoryx2 alone, as a third party would.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::ops::{Deref, DerefMut};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use iceoryx2::port::client::Client;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use sentinel_core::wire::{CheckHeader, ControlRequest, ControlResponse, ServiceNames, Verdict};
use sentinel_launcher::{Daemon, DaemonConfig, Launch};

/// A service prefix no other test (or test run) uses.
pub fn unique_prefix(name: &str) -> String {
    sentinel_launcher::unique_prefix("sentinel-test", name)
}

/// A caller's adjustment of the daemon's command ([`DaemonProcess::start_with`]).
type Configure = Box<dyn FnOnce(&mut Command)>;

/// A running `sentineld` ([`sentinel_launcher::Daemon`], which it derefs to: `prefix`, `child`,
/// `signal`, `log`, `stop`) with its folders; SIGTERM and wait on drop.
pub struct DaemonProcess {
    /// The process; declared first, so it is stopped before the folders are removed.
    pub daemon: Daemon,
    pub dir: tempfile::TempDir,
    pub config_path: PathBuf,
    pub log_path: PathBuf,
}

impl Deref for DaemonProcess {
    type Target = Daemon;
    fn deref(&self) -> &Daemon {
        &self.daemon
    }
}

impl DerefMut for DaemonProcess {
    fn deref_mut(&mut self) -> &mut Daemon {
        &mut self.daemon
    }
}

impl DaemonProcess {
    /// [`DaemonProcess::start`], then waits (up to 10 s) until the daemon serves: a raw client
    /// opens the services without waiting for them.
    pub fn start_serving(tag: &str, extra_config: &str) -> DaemonProcess {
        let mut daemon = DaemonProcess::start(tag, extra_config);
        daemon.daemon.wait_serving(Duration::from_secs(10)).expect("the test daemon serves");
        daemon
    }

    /// Starts a daemon with `extra` TOML added to a test config (recording into `<dir>/rec`,
    /// calibrations from `<dir>/cal`). `extra` continues the `[service]` table: bare keys set
    /// service keys, tables after them other sections.
    pub fn start(name: &str, extra: &str) -> DaemonProcess {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("cal")).unwrap();
        Self::start_in(unique_prefix(name), dir, extra)
    }

    /// Starts a daemon with its own folders whose VLM monitor runs `vlm_toml` (written to
    /// `<dir>/vlm.toml`, see [`openai_vlm_toml`]); `extra` as for [`DaemonProcess::start`].
    pub fn start_with_vlm(name: &str, vlm_toml: &str, extra: &str) -> DaemonProcess {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("cal")).unwrap();
        let vlm_path = dir.path().join("vlm.toml");
        std::fs::write(&vlm_path, vlm_toml).unwrap();
        Self::launch(unique_prefix(name), dir, extra, Some(vlm_path), None)
    }

    /// [`DaemonProcess::start`], with `configure` adjusting the command before the spawn
    /// (resource limits, environment).
    pub fn start_with(name: &str, extra: &str, configure: impl FnOnce(&mut Command) + 'static) -> DaemonProcess {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("cal")).unwrap();
        Self::launch(unique_prefix(name), dir, extra, None, Some(Box::new(configure)))
    }

    /// Starts (or restarts) a daemon for `prefix` using the folders of `dir`.
    pub fn start_in(prefix: String, dir: tempfile::TempDir, extra: &str) -> DaemonProcess {
        Self::launch(prefix, dir, extra, None, None)
    }

    fn launch(
        prefix: String,
        dir: tempfile::TempDir,
        extra: &str,
        vlm: Option<PathBuf>,
        configure: Option<Configure>,
    ) -> DaemonProcess {
        let mut config = DaemonConfig::new(prefix);
        config.vlm.config = vlm;
        config.service.tick_ms = Some(20);
        config.service.liveness_ms = Some(100);
        config.tasks.dir = Some(PathBuf::new());
        config.tasks.calibration_dir = Some(dir.path().join("cal"));
        config.tasks.reload_poll_s = Some(0.2);
        config.recording.dir = Some(dir.path().join("rec"));
        config.log.filter = Some("sentineld=debug".into());
        config.merge_toml(&format!("[service]\n{extra}")).expect("the test's extra config is TOML");
        let mut launch = Launch::new(config, dir.path())
            .binary(env!("CARGO_BIN_EXE_sentineld"))
            .log_file(format!("sentineld-{}.log", sentinel_launcher::next_count()));
        if let Some(configure) = configure {
            launch = launch.configure(configure);
        }
        let daemon = launch.spawn().expect("sentineld starts");
        let (config_path, log_path) = (daemon.config_path().to_path_buf(), daemon.log_path().to_path_buf());
        DaemonProcess { daemon, dir, config_path, log_path }
    }

    pub fn recordings(&self) -> PathBuf {
        self.dir.path().join("rec")
    }

    pub fn calibrations(&self) -> PathBuf {
        self.dir.path().join("cal")
    }

    pub fn pid(&self) -> i32 {
        self.daemon.pid() as i32
    }

    /// Gives the folders back (after the process ended) for a restart.
    pub fn into_dir(mut self) -> (String, tempfile::TempDir) {
        let _ = self.daemon.child.wait();
        let dir = std::mem::replace(&mut self.dir, tempfile::tempdir().unwrap());
        (self.daemon.prefix.clone(), dir)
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

/// A BEGIN request of `task` with shape `(h, k, B, |A|)`; node id, pid, rate and time limit
/// unset.
pub fn begin_request(task: &str, h: usize, k: usize, b: usize, a: usize) -> ControlRequest {
    let mut begin = ControlRequest {
        op: sentinel_core::wire::op::BEGIN,
        horizon: h as u32,
        exec_horizon: k as u32,
        batch: b as u32,
        action_dim: a as u32,
        ..Default::default()
    };
    sentinel_core::wire::encode_text(&mut begin.task, task);
    begin
}

/// The header of check `query_index` of episode `episode_id`, a batch of shape `(B, h, |A|)`;
/// no flags.
pub fn check_header(episode_id: u64, query_index: u64, b: usize, h: usize, a: usize) -> CheckHeader {
    CheckHeader {
        episode_id,
        query_index,
        batch: b as u32,
        horizon: h as u32,
        action_dim: a as u32,
        ..Default::default()
    }
}

/// A `vlm.toml` asking the OpenAI-compatible server at `base_url` (a test's mock server) for
/// `model`: `provider` adds keys to `[provider]`; `retry` and `task` are the bodies of `[retry]`
/// and `[task]`.
pub fn openai_vlm_toml(base_url: &str, model: &str, provider: &str, retry: &str, task: &str) -> String {
    format!(
        "[provider]\nkind = \"openai_compatible\"\nbase_url = \"{base_url}\"\nmodel = \"{model}\"\n{provider}\n\
         [retry]\n{retry}\n[task]\n{task}\n"
    )
}

/// The episode the VLM tests run: `task` described ("push the block"), h = 16, k = 8, B = 8,
/// |A| = 2, at 10 Hz with a 30 s time limit.
pub fn vlm_episode_spec(task: &str) -> sentinel_client::EpisodeSpec {
    sentinel_client::EpisodeSpec {
        description: "push the block".into(),
        time_limit_s: Some(30.0),
        rate_hz: Some(10.0),
        ..sentinel_client::EpisodeSpec::new(task, 16, 8, 8, 2)
    }
}

/// Publishes `frame` (`height`, `width`, RGB pixels) and checks a [`vlm_episode_spec`] batch,
/// query after query (20 ms apart), until `done` holds for a verdict (up to `timeout`);
/// returns the number of checks.
pub fn check_until(
    episode: &mut sentinel_client::Episode,
    frame: (usize, usize, &[u8]),
    timeout: Duration,
    what: &str,
    mut done: impl FnMut(&sentinel_client::Verdict) -> bool,
) -> usize {
    let mut q = 0usize;
    wait_until(timeout, what, || {
        episode.frame(q as u64 * 8, frame.0, frame.1, 3, frame.2).unwrap();
        let v = episode.check_slice(&test_batch(7, q, 8, 16, 2, None), None, &[]).unwrap();
        q += 1;
        std::thread::sleep(Duration::from_millis(20));
        done(&v)
    });
    q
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
    /// Its node.
    pub node: Node<Ipc>,
    /// The control port (for tests that drive an in-process daemon and cannot block on
    /// [`RawClient::control`]).
    pub control: Client<Ipc, ControlRequest, (), ControlResponse, ()>,
    /// The check port.
    pub check: Client<Ipc, [f32], CheckHeader, Verdict, ()>,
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
