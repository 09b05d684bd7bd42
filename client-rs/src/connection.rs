//! The connection to a running `sentineld`: its ports, the control round trip, and waits that
//! always end (answer, timeout, or the daemon found dead).

use std::sync::Mutex;
use std::time::{Duration, Instant};

use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::request_response::RequestResponseOpenError;
use sentinel_core::wire::{
    CheckHeader, ControlRequest, ControlResponse, FrameHeader, PROTOCOL_VERSION, ServiceNames, Verdict, control_flags,
    op,
};

use crate::ClientError;

/// The iceoryx2 service flavour of the client: thread-safe ports, so every type is `Send + Sync`.
pub(crate) type Ipc = ipc_threadsafe::Service;
pub(crate) type CheckClient = Client<Ipc, [f32], CheckHeader, Verdict, ()>;
type ControlClient = Client<Ipc, ControlRequest, (), ControlResponse, ()>;
type FramePublisher = Publisher<Ipc, [u8], FrameHeader>;
type VlmClient = Client<Ipc, ControlRequest, (), [u8], ()>;

/// How long one blocking wait sleeps before re-checking the response and the daemon's life.
const WAIT_SLICE: Duration = Duration::from_millis(20);
/// How often a long wait checks that the daemon's node is still alive (plus a jitter of up
/// to [`LIVENESS_JITTER`], so clients that wait together do not look together). A look is a
/// few system calls on the daemon's own monitor files, whatever the number of other nodes.
const LIVENESS_PERIOD: Duration = Duration::from_millis(100);
/// Largest extra delay of a liveness look (see [`LIVENESS_PERIOD`]).
const LIVENESS_JITTER: Duration = Duration::from_millis(50);

/// How a bounded wait for an answer ended.
pub(crate) enum Waited<T> {
    /// The answer.
    Answer(T),
    /// The server let go of the request without answering.
    Dropped,
    /// Nothing yet when the wait's end came.
    NotYet,
}

/// Settings of a connection.
#[derive(Debug, Clone)]
pub struct ConnectOptions {
    /// The daemon's service-name prefix (`service.prefix` in `sentineld.toml`).
    pub prefix: String,
    /// Longest wait for any answer of the daemon, and for the daemon to appear at connect.
    pub timeout: Duration,
    /// Floats the check request buffer holds before it has to grow (it grows by powers of two).
    pub initial_payload_len: usize,
}

impl Default for ConnectOptions {
    fn default() -> Self {
        Self { prefix: "sentinel".into(), timeout: Duration::from_secs(2), initial_payload_len: 16 * 1024 }
    }
}

impl ConnectOptions {
    /// Options for `prefix` with the default timeout.
    pub fn with_prefix(prefix: impl Into<String>) -> Self {
        Self { prefix: prefix.into(), ..Self::default() }
    }
}

/// The daemon's configured maxima, from its HELLO answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DaemonLimits {
    /// Largest B.
    pub max_batch: u32,
    /// Largest |A|.
    pub max_action_dim: u32,
    /// Largest h.
    pub max_horizon: u32,
    /// Largest number of scalars.
    pub max_scalars: u32,
}

/// Everything one connection owns. Shared by the [`crate::Monitor`] and its episodes.
pub(crate) struct Connection {
    pub(crate) options: ConnectOptions,
    names: ServiceNames,
    node: Node<Ipc>,
    control: ControlClient,
    pub(crate) check: CheckClient,
    frames_service: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], FrameHeader>,
    pub(crate) frames: Mutex<Option<FramePublisher>>,
    /// The `<prefix>/vlm` client, opened at the first request for VLM answers.
    vlm: Mutex<Option<VlmClient>>,
    daemon_wake: Notifier<Ipc>,
    // Kept so the wake-up service lives as long as the connection.
    _wake_service: iceoryx2::service::port_factory::event::PortFactory<Ipc>,
    wake: Listener<Ipc>,
    pub(crate) daemon_node_id: u128,
    pub(crate) daemon_pid: u32,
    pub(crate) limits: DaemonLimits,
    /// The monitor of the daemon's node (its iceoryx2 monitoring token), made at HELLO.
    daemon_monitor: Option<NodeMonitor>,
}

/// The iceoryx2 monitoring concept of the client's service flavour.
type Monitoring = <Ipc as iceoryx2::service::Service>::Monitoring;
/// A monitor of one node: its state from the node's own token files, in O(1).
type NodeMonitor = <Monitoring as iceoryx2_cal::monitoring::Monitoring>::Monitor;

/// What a look at one node's monitor found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum NodeLife {
    /// The node's process holds its token.
    Alive,
    /// The token is there and nobody holds it: the process died without cleaning up.
    Dead,
    /// No token: the node was removed (a clean exit, or its stale resources were cleaned).
    Gone,
    /// The state cannot be told now (permissions, an interrupt, a token being made or cleaned).
    Unknown,
}

/// The monitor of node `node_id` in the domain of `config`: the same token files that
/// `Node::list` inspects for this node, without listing (or reading the details of) any
/// other node. `None` when iceoryx2 cannot name the files.
pub(crate) fn node_monitor(config: &Config, node_id: u128) -> Option<NodeMonitor> {
    use iceoryx2_cal::monitoring::MonitoringBuilder;
    use iceoryx2_cal::named_concept::{NamedConceptBuilder, NamedConceptConfiguration, NamedConceptMgmt};
    // As iceoryx2's `node_monitoring_config` and `UniqueNodeId::as_file_name` (crate-private).
    let monitoring = <Monitoring as NamedConceptMgmt>::Configuration::default()
        .prefix(&config.global.prefix)
        .suffix(&config.global.node.monitor_suffix)
        .path_hint(&config.global.node_dir());
    let name = FileName::new(node_id.to_string().as_bytes()).ok()?;
    <Monitoring as iceoryx2_cal::monitoring::Monitoring>::Builder::new(&name).config(&monitoring).monitor().ok()
}

/// The life of the node `monitor` watches.
pub(crate) fn node_life(monitor: &NodeMonitor) -> NodeLife {
    use iceoryx2_cal::monitoring::{MonitoringMonitor, State};
    match monitor.state() {
        Ok(State::Alive) => NodeLife::Alive,
        Ok(State::Dead) => NodeLife::Dead,
        Ok(State::DoesNotExist) => NodeLife::Gone,
        Err(_) => NodeLife::Unknown,
    }
}

/// A pseudo-random duration in `[0, span)` drawn from this node's id and `salt`: spreads the
/// resends, liveness looks and connect retries of clients that started together, without a
/// random-number dependency.
pub(crate) fn jitter(node_id: u128, salt: u64, span: Duration) -> Duration {
    let span_us = span.as_micros() as u64;
    if span_us == 0 {
        return Duration::ZERO;
    }
    // splitmix64 of the id's halves and the salt.
    let mut z = (node_id as u64) ^ ((node_id >> 64) as u64).rotate_left(17) ^ salt.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    Duration::from_micros(z % span_us)
}

/// The environment variable naming the runtime directory of a sentineld with a private
/// iceoryx2 domain (its `service.runtime_dir`, e.g. `/run/sentinel`).
pub(crate) const RUNTIME_DIR_ENV: &str = "SENTINEL_RUNTIME_DIR";

/// Whether `$SENTINEL_RUNTIME_DIR` names a daemon's private domain.
fn private_domain() -> bool {
    std::env::var_os(RUNTIME_DIR_ENV).is_some_and(|v| !v.is_empty())
}

/// The iceoryx2 configuration of the daemon's domain: with `$SENTINEL_RUNTIME_DIR`, the
/// `iceoryx2.toml` the daemon wrote there; without, iceoryx2's own (its config files, else its
/// defaults).
pub(crate) fn iceoryx2_config() -> Result<Config, ClientError> {
    domain_config().map(without_dead_node_scans)
}

/// `config` without iceoryx2's scans for dead nodes at node creation, node destruction and
/// service open. Each scan reads and parses the details file of every node of the domain (or
/// of the service: every client of the daemon's services), so with N clients starting or
/// exiting together they cost O(N) each, O(N^2) in all: the join burst and end storm of issue
/// 21. Dead nodes are still cleaned: by the daemon's liveness thread (within `liveness_ms`) and
/// at its start, and by a client that finds the daemon itself dead.
fn without_dead_node_scans(mut config: Config) -> Config {
    config.global.node.cleanup_dead_nodes_on_creation = false;
    config.global.node.cleanup_dead_nodes_on_destruction = false;
    config.global.service.cleanup_dead_nodes_on_open = false;
    config
}

/// [`iceoryx2_config`] as the domain gives it.
fn domain_config() -> Result<Config, ClientError> {
    let Some(dir) = std::env::var_os(RUNTIME_DIR_ENV).filter(|v| !v.is_empty()) else {
        return Ok(quiet_global_config().clone());
    };
    let file = std::path::Path::new(&dir).join("iceoryx2.toml");
    let unavailable = |why: String| {
        ClientError::Unavailable(format!(
            "{RUNTIME_DIR_ENV}={}: {why} (is sentineld running with service.runtime_dir set to it, and does \
             this process run as the daemon's user?)",
            std::path::Path::new(&dir).display()
        ))
    };
    if let Err(e) = std::fs::File::open(&file) {
        return Err(unavailable(format!("cannot read {}: {e}", file.display())));
    }
    let path = FilePath::new(file.as_os_str().as_encoded_bytes())
        .map_err(|e| unavailable(format!("{} is not an iceoryx2 file path: {e:?}", file.display())))?;
    Config::from_file(&path).map_err(|e| unavailable(format!("cannot load {}: {e:?}", file.display())))
}

/// `Config::global_config()` without its warning "No config file was loaded, a config with
/// default values will be used", printed on stderr by every process that has no iceoryx2
/// config file (the usual case) whatever its own log level is for.
///
/// The first call looks for the files iceoryx2 would load (`config/iceoryx2.toml`,
/// `$HOME/.config/iceoryx2/iceoryx2.toml`, `/etc/iceoryx2/iceoryx2.toml`). Only when none is
/// there does it raise iceoryx2's log level to `Error` for the duration of the
/// `global_config()` call, then put the level back: with a file present, a file iceoryx2 cannot
/// read is still reported, and errors are never hidden. A global config the application set up
/// itself is used as is.
fn quiet_global_config() -> &'static Config {
    static FIRST: std::sync::Once = std::sync::Once::new();
    FIRST.call_once(|| {
        if iceoryx2_config_file_may_exist() {
            let _ = Config::global_config();
            return;
        }
        let before = iceoryx2_log::get_log_level();
        if before < LogLevel::Error as u8 {
            iceoryx2::prelude::set_log_level(LogLevel::Error);
        }
        let _ = Config::global_config();
        if before < LogLevel::Error as u8 {
            iceoryx2::prelude::set_log_level(log_level_of(before));
        }
    });
    Config::global_config()
}

/// Whether one of the files `Config::global_config()` tries may be there (anything but "not
/// found" counts, as does an unknown home folder).
fn iceoryx2_config_file_may_exist() -> bool {
    let Some(home) = std::env::var_os("HOME").filter(|h| !h.is_empty()) else {
        return true;
    };
    let candidates = [
        std::path::PathBuf::from("config/iceoryx2.toml"),
        std::path::Path::new(&home).join(".config/iceoryx2/iceoryx2.toml"),
        std::path::PathBuf::from("/etc/iceoryx2/iceoryx2.toml"),
    ];
    candidates.iter().any(|path| !matches!(std::fs::metadata(path), Err(e) if e.kind() == std::io::ErrorKind::NotFound))
}

/// The [`LogLevel`] `iceoryx2_log::get_log_level` encodes as `level`.
fn log_level_of(level: u8) -> LogLevel {
    match level {
        0 => LogLevel::Trace,
        1 => LogLevel::Debug,
        2 => LogLevel::Info,
        3 => LogLevel::Warn,
        4 => LogLevel::Error,
        _ => LogLevel::Fatal,
    }
}

fn service_name(name: &str) -> Result<ServiceName, ClientError> {
    ServiceName::new(name).map_err(|e| ClientError::InvalidInput(format!("service name {name:?}: {e:?}")))
}

impl Connection {
    /// Opens the daemon's services (waiting up to the timeout for them to appear) and says HELLO.
    pub(crate) fn open(options: ConnectOptions) -> Result<Connection, ClientError> {
        let names = ServiceNames::new(&options.prefix).map_err(|e| ClientError::InvalidInput(e.to_string()))?;
        let deadline = Instant::now() + options.timeout;
        // Retries of the steps below are spread by a per-process jitter (no node id yet).
        let seed = u128::from(std::process::id()) << 64
            | u128::from(
                std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.subsec_nanos()),
            );
        let mut tries = 0u64;
        let mut pause = |base_ms: u64| {
            tries += 1;
            let base = Duration::from_millis(base_ms);
            std::thread::sleep(base + jitter(seed, tries, base));
        };
        let node_name = NodeName::new("sentinel-client").map_err(ClientError::ipc("node name"))?;
        let node = loop {
            let created = iceoryx2_config().and_then(|config| {
                NodeBuilder::new()
                    .name(&node_name)
                    .config(&config)
                    .signal_handling_mode(SignalHandlingMode::Disabled)
                    .create::<Ipc>()
                    .map_err(ClientError::ipc("node creation"))
            });
            match created {
                Ok(node) => break node,
                // A private domain whose daemon has not written its file yet, or is leaving the
                // domain the file names (a starting daemon moves to a fresh iceoryx2 prefix when
                // its old one is unusable): read the file again until the timeout.
                Err(_) if private_domain() && Instant::now() < deadline => pause(50),
                Err(e) => return Err(e),
            }
        };

        let control_service = loop {
            let opened = node
                .service_builder(&service_name(&names.control())?)
                .request_response::<ControlRequest, ControlResponse>()
                .open();
            match opened {
                Ok(s) if s.dynamic_config().number_of_servers() > 0 => break s,
                Ok(_)
                | Err(RequestResponseOpenError::DoesNotExist)
                | Err(RequestResponseOpenError::HangsInCreation) => {
                    if Instant::now() >= deadline {
                        return Err(ClientError::Unavailable(format!(
                            "no sentineld serves prefix {:?} (waited {:?})",
                            names.prefix(),
                            options.timeout
                        )));
                    }
                    pause(10);
                }
                Err(RequestResponseOpenError::IncompatibleRequestOrResponseType) => {
                    return Err(ClientError::ProtocolMismatch(format!(
                        "{} has other message types than sentinel.v{PROTOCOL_VERSION}",
                        names.control()
                    )));
                }
                Err(e) => return Err(ClientError::ipc("opening the control service")(e)),
            }
        };
        let control = control_service.client_builder().create().map_err(ClientError::ipc("control client"))?;

        let check_service = node
            .service_builder(&service_name(&names.check())?)
            .request_response::<[f32], Verdict>()
            .request_user_header::<CheckHeader>()
            .open()
            .map_err(|e| match e {
                RequestResponseOpenError::IncompatibleRequestOrResponseType => {
                    ClientError::ProtocolMismatch(format!("{} has other message types", names.check()))
                }
                e => ClientError::Unavailable(format!("opening {}: {e:?}", names.check())),
            })?;
        let check = check_service
            .client_builder()
            .initial_max_slice_len(options.initial_payload_len.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(ClientError::ipc("check client"))?;

        let frames_service = node
            .service_builder(&service_name(&names.frames())?)
            .publish_subscribe::<[u8]>()
            .user_header::<FrameHeader>()
            .open()
            .map_err(|e| ClientError::Unavailable(format!("opening {}: {e:?}", names.frames())))?;

        let daemon_wake = node
            .service_builder(&service_name(&names.daemon_wake())?)
            .event()
            .open()
            .map_err(|e| ClientError::Unavailable(format!("opening {}: {e:?}", names.daemon_wake())))?
            .notifier_builder()
            .create()
            .map_err(ClientError::ipc("daemon notifier"))?;

        let node_id = node.id().value();
        let wake_service = node
            .service_builder(&service_name(&names.client_wake(node_id))?)
            .event()
            .max_notifiers(2)
            .max_listeners(1)
            .max_nodes(3)
            .create()
            .map_err(ClientError::ipc("creating the wake-up service"))?;
        let wake = wake_service.listener_builder().create().map_err(ClientError::ipc("wake-up listener"))?;

        let mut conn = Connection {
            options,
            names,
            node,
            control,
            check,
            frames_service,
            frames: Mutex::new(None),
            vlm: Mutex::new(None),
            daemon_wake,
            _wake_service: wake_service,
            wake,
            daemon_node_id: 0,
            daemon_pid: 0,
            limits: DaemonLimits { max_batch: 0, max_action_dim: 0, max_horizon: 0, max_scalars: 0 },
            daemon_monitor: None,
        };
        let mut hello = conn.request(op::HELLO);
        hello.flags = control_flags::WANTS_WAKE;
        let answer = conn.control_round_trip(&hello)?;
        conn.daemon_node_id = answer.daemon_node_id();
        conn.daemon_pid = answer.daemon_pid;
        conn.daemon_monitor = node_monitor(conn.node.config(), conn.daemon_node_id);
        conn.limits = DaemonLimits {
            max_batch: answer.max_batch,
            max_action_dim: answer.max_action_dim,
            max_horizon: answer.max_horizon,
            max_scalars: answer.max_scalars,
        };
        Ok(conn)
    }

    /// The service names of this connection.
    pub(crate) fn names(&self) -> &ServiceNames {
        &self.names
    }

    /// A control request of `op` carrying this client's identity.
    pub(crate) fn request(&self, op: u32) -> ControlRequest {
        let mut r = ControlRequest { op, pid: std::process::id(), ..ControlRequest::default() };
        r.set_node_id(self.node.id().value());
        r
    }

    /// Sends a control request and waits for its answer; a wire error becomes a typed error.
    pub(crate) fn control_round_trip(&self, request: &ControlRequest) -> Result<ControlResponse, ClientError> {
        let pending = self.control.send_copy(*request).map_err(ClientError::ipc("sending a control request"))?;
        self.wake_daemon();
        let answer = self.wait(&pending, "control request")?;
        check_control_answer(answer)
    }

    /// Wakes the daemon after a send.
    pub(crate) fn wake_daemon(&self) {
        // A failed notification only costs latency: the daemon also polls on its tick.
        let _ = self.daemon_wake.notify();
    }

    /// Waits for the answer to `pending`: until it arrives, the timeout passes, or the daemon
    /// is found dead. Never blocks longer than the timeout.
    pub(crate) fn wait<P, H, R>(
        &self,
        pending: &PendingResponse<Ipc, P, H, R, ()>,
        what: &str,
    ) -> Result<R, ClientError>
    where
        P: core::fmt::Debug + iceoryx2::prelude::IceoryxSend + ?Sized,
        H: core::fmt::Debug + iceoryx2::prelude::ZeroCopySend,
        R: core::fmt::Debug + iceoryx2::prelude::ZeroCopySend + Copy,
    {
        let receive = || -> Result<Option<R>, ClientError> {
            Ok(pending.receive().map_err(ClientError::ipc("receiving a response"))?.map(|r| *r.payload()))
        };
        self.wait_with(what, receive, || pending.is_connected())
    }

    /// As [`Connection::wait`], for an answer of bytes (the VLM answers).
    pub(crate) fn wait_bytes(
        &self,
        pending: &PendingResponse<Ipc, ControlRequest, (), [u8], ()>,
        what: &str,
    ) -> Result<Vec<u8>, ClientError> {
        let receive = || -> Result<Option<Vec<u8>>, ClientError> {
            Ok(pending.receive().map_err(ClientError::ipc("receiving a response"))?.map(|r| r.payload().to_vec()))
        };
        self.wait_with(what, receive, || pending.is_connected())
    }

    /// The wait loop: `receive` until it gives the answer, the timeout passes, or the daemon is
    /// found dead or lets go of the request (`connected` false).
    fn wait_with<T>(
        &self,
        what: &str,
        receive: impl Fn() -> Result<Option<T>, ClientError>,
        connected: impl Fn() -> bool,
    ) -> Result<T, ClientError> {
        match self.wait_until(Instant::now() + self.options.timeout, receive, connected)? {
            Waited::Answer(response) => Ok(response),
            Waited::Dropped => Err(ClientError::Unavailable(format!("sentineld dropped the {what} without answering"))),
            Waited::NotYet => {
                Err(ClientError::Unavailable(format!("no answer to the {what} within {:?}", self.options.timeout)))
            }
        }
    }

    /// As [`Connection::wait`] for a check and, if it was sent again, its resend (the first
    /// answer of either), but only until `until`, saying how it ended instead of failing.
    /// Errors only when the daemon is found dead or gone, or iceoryx2 fails.
    pub(crate) fn wait_check_until(
        &self,
        pending: &PendingResponse<Ipc, [f32], CheckHeader, Verdict, ()>,
        resent: Option<&PendingResponse<Ipc, [f32], CheckHeader, Verdict, ()>>,
        until: Instant,
    ) -> Result<Waited<Verdict>, ClientError> {
        let receive = || -> Result<Option<Verdict>, ClientError> {
            for p in std::iter::once(pending).chain(resent) {
                if let Some(r) = p.receive().map_err(ClientError::ipc("receiving a response"))? {
                    return Ok(Some(*r.payload()));
                }
            }
            Ok(None)
        };
        self.wait_until(until, receive, || pending.is_connected() || resent.is_some_and(|p| p.is_connected()))
    }

    /// Polls `receive` until it gives the answer, `until` passes, or the server lets go of
    /// the request (`connected` false); checks the daemon's life every [`LIVENESS_PERIOD`]
    /// (jittered).
    fn wait_until<T>(
        &self,
        until: Instant,
        receive: impl Fn() -> Result<Option<T>, ClientError>,
        connected: impl Fn() -> bool,
    ) -> Result<Waited<T>, ClientError> {
        let node_id = self.node.id().value();
        let mut looks = 0u64;
        let mut next_look = || {
            looks += 1;
            LIVENESS_PERIOD + jitter(node_id, looks, LIVENESS_JITTER)
        };
        let mut next_liveness = Instant::now() + next_look();
        loop {
            if let Some(response) = receive()? {
                return Ok(Waited::Answer(response));
            }
            if !connected() {
                // The server let go of the request: either the answer is in (read it once more)
                // or the daemon dropped it (it died, restarted, or could not answer).
                if let Some(response) = receive()? {
                    return Ok(Waited::Answer(response));
                }
                return Ok(Waited::Dropped);
            }
            let now = Instant::now();
            if now >= until {
                return Ok(Waited::NotYet);
            }
            if now >= next_liveness {
                self.ensure_daemon_alive()?;
                next_liveness = now + next_look();
            }
            let slice = (until - now).min(WAIT_SLICE);
            self.wake.timed_wait(|_| {}, slice).map_err(ClientError::ipc("waiting for a wake-up"))?;
        }
    }

    /// `Unavailable` when the daemon's node is dead or gone (a dead daemon's stale resources
    /// are removed). Costs a look at the daemon's own monitor files (a few system calls),
    /// whatever the number of other clients: no node is listed while the daemon lives.
    pub(crate) fn ensure_daemon_alive(&self) -> Result<(), ClientError> {
        let Some(monitor) = &self.daemon_monitor else {
            return Ok(()); // before HELLO, or iceoryx2 cannot name the files: the timeout bounds waits
        };
        match node_life(monitor) {
            NodeLife::Alive | NodeLife::Unknown => Ok(()),
            NodeLife::Dead => {
                // Rare (once per daemon death): the one listing that gives the node's view.
                let id = self.daemon_node_id;
                let _ = Node::<Ipc>::list(self.node.config(), |s| match s {
                    NodeState::Dead(view) if iceoryx2::node::NodeView::id(&view).value() == id => {
                        let _ = view.try_remove_stale_resources();
                        CallbackProgression::Stop
                    }
                    _ => CallbackProgression::Continue,
                });
                Err(ClientError::Unavailable(format!("sentineld (pid {}) died", self.daemon_pid)))
            }
            NodeLife::Gone => Err(ClientError::Unavailable(format!("sentineld (pid {}) is gone", self.daemon_pid))),
        }
    }

    /// The frames publisher, created at the first frame with room for frames of `len` bytes.
    pub(crate) fn with_frames<T>(
        &self,
        len: usize,
        f: impl FnOnce(&FramePublisher) -> Result<T, ClientError>,
    ) -> Result<T, ClientError> {
        let mut guard = self.frames.lock().unwrap_or_else(|p| p.into_inner());
        if guard.is_none() {
            let publisher = self
                .frames_service
                .publisher_builder()
                .initial_max_slice_len(len.max(1))
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .max_loaned_samples(1)
                .create()
                .map_err(ClientError::ipc("frames publisher"))?;
            *guard = Some(publisher);
        }
        f(guard.as_ref().expect("just created"))
    }

    /// The VLM monitor's answers of `episode_id` (open, or recently ended), from `<prefix>/vlm`.
    pub(crate) fn vlm_answers(&self, episode_id: u64) -> Result<sentinel_core::vlm::VlmReply, ClientError> {
        let mut guard = self.vlm.lock().unwrap_or_else(|p| p.into_inner());
        if guard.is_none() {
            let service = self
                .node
                .service_builder(&service_name(&self.names.vlm())?)
                .request_response::<ControlRequest, [u8]>()
                .open()
                .map_err(|e| match e {
                    RequestResponseOpenError::IncompatibleRequestOrResponseType => {
                        ClientError::ProtocolMismatch(format!("{} has other message types", self.names.vlm()))
                    }
                    e => ClientError::Unavailable(format!(
                        "opening {} (a sentineld with VLM answers): {e:?}",
                        self.names.vlm()
                    )),
                })?;
            *guard = Some(service.client_builder().create().map_err(ClientError::ipc("vlm client"))?);
        }
        let client = guard.as_ref().expect("just opened");
        let mut request = self.request(op::VLM_ANSWERS);
        request.episode_id = episode_id;
        let pending = client.send_copy(request).map_err(ClientError::ipc("sending a VLM answers request"))?;
        self.wake_daemon();
        let body = self.wait_bytes(&pending, "VLM answers request")?;
        let reply: sentinel_core::vlm::VlmReply = serde_json::from_slice(&body)
            .map_err(|e| ClientError::ProtocolMismatch(format!("VLM answers are not the expected JSON: {e}")))?;
        if reply.error != 0 {
            let mut message = [0u8; sentinel_core::wire::MESSAGE_LEN];
            sentinel_core::wire::encode_text(&mut message, &reply.message);
            return Err(ClientError::from_wire(reply.error, &message));
        }
        Ok(reply)
    }

    /// Tells the daemon this client leaves (best effort; waits at most the timeout).
    pub(crate) fn say_bye(&self) {
        if let Ok(pending) = self.control.send_copy(self.request(op::BYE)) {
            self.wake_daemon();
            let _ = self.wait(&pending, "bye");
        }
    }
}

/// A control answer as a result: its wire error as a typed error, another protocol version
/// as [`ClientError::ProtocolMismatch`].
pub(crate) fn check_control_answer(answer: ControlResponse) -> Result<ControlResponse, ClientError> {
    if answer.error != 0 {
        return Err(ClientError::from_wire(answer.error, &answer.message));
    }
    if answer.protocol_version != PROTOCOL_VERSION {
        return Err(ClientError::ProtocolMismatch(format!(
            "sentineld speaks protocol {}, this client {PROTOCOL_VERSION}",
            answer.protocol_version
        )));
    }
    Ok(answer)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jitter_stays_in_its_span_and_spreads() {
        let span = Duration::from_millis(50);
        let draws: Vec<Duration> = (0..64).map(|salt| jitter(0x1234_5678_9abc_def0_u128 << 7, salt, span)).collect();
        assert!(draws.iter().all(|d| *d < span), "{draws:?}");
        let distinct: std::collections::BTreeSet<_> = draws.iter().collect();
        assert!(distinct.len() > 32, "64 draws, {} distinct", distinct.len());
        assert_eq!(jitter(1, 1, Duration::ZERO), Duration::ZERO);
    }

    #[test]
    fn a_node_monitor_sees_its_node_alive_then_gone() {
        let config = iceoryx2_config().unwrap();
        let node = NodeBuilder::new().config(&config).create::<Ipc>().unwrap();
        let monitor = node_monitor(&config, node.id().value()).expect("the monitor files can be named");
        assert_eq!(node_life(&monitor), NodeLife::Alive);
        // Agrees with iceoryx2's own listing.
        let listed = Node::<Ipc>::state_of(&config, *node.id()).unwrap();
        assert!(matches!(listed, Some(NodeState::Alive(_))), "{listed:?}");
        drop(node);
        assert_eq!(node_life(&monitor), NodeLife::Gone);
        // An id no node has.
        let nobody = node_monitor(&config, 12_345).unwrap();
        assert_eq!(node_life(&nobody), NodeLife::Gone);
    }
}
