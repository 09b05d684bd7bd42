//! The floor: a bare iceoryx2 request-response echo built exactly like sentineld's transport
//! (same request and response types and sizes, same WaitSet + event wake-up on the server,
//! same listener `timed_wait` on the client), doing no work at all. Round trip minus this
//! floor is what Sentinel adds.

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use iceoryx2::port::client::Client;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use sentinel_core::wire::{CheckHeader, PROTOCOL_VERSION, Verdict};
use serde::{Deserialize, Serialize};

/// How a server waits for requests (sentineld's `service.wake`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum WakeMode {
    /// Sleep in a WaitSet until a client notifies.
    Event,
    /// Spin over the ports.
    #[value(name = "busy_poll")]
    BusyPoll,
}

impl WakeMode {
    /// The value of sentineld's `service.wake`.
    pub fn config_value(self) -> &'static str {
        match self {
            WakeMode::Event => "event",
            WakeMode::BusyPoll => "busy_poll",
        }
    }
}

/// Request-response service of the echo under `prefix`.
pub fn echo_service(prefix: &str) -> String {
    format!("{prefix}/bench-echo")
}

/// Event service the echo server listens on.
pub fn echo_wake(prefix: &str) -> String {
    format!("{prefix}/bench-echo-wake")
}

/// Event service echo client `index` listens on for its answers.
pub fn echo_client_wake(prefix: &str, index: u64) -> String {
    format!("{prefix}/bench-echo-client/{index}")
}

fn ipc<E: core::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> anyhow::Error {
    move |e| anyhow!("{what}: {e:?}")
}

fn service_name(name: &str) -> Result<ServiceName> {
    ServiceName::new(name).map_err(|e| anyhow!("service name {name:?}: {e:?}"))
}

type EchoServer = Server<ipc::Service, [f32], CheckHeader, Verdict, ()>;

/// Serves echo requests under `prefix` for up to `max_clients` clients until `terminate` is
/// set; prints `READY` on stdout once the services exist.
pub fn serve(prefix: &str, wake: WakeMode, max_clients: usize, terminate: Arc<AtomicBool>) -> Result<()> {
    let node = NodeBuilder::new()
        .name(&NodeName::new("sentinel-bench-echo").map_err(ipc("node name"))?)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(ipc("echo node"))?;
    let service = node
        .service_builder(&service_name(&echo_service(prefix))?)
        .request_response::<[f32], Verdict>()
        .request_user_header::<CheckHeader>()
        .max_servers(1)
        .max_clients(max_clients + 4)
        .max_nodes(max_clients + 8)
        .max_active_requests_per_client(2)
        .max_loaned_requests(2)
        .max_response_buffer_size(2)
        .create()
        .map_err(ipc("creating the echo service"))?;
    let server = service.server_builder().create().map_err(ipc("echo server"))?;
    let wake_service = node
        .service_builder(&service_name(&echo_wake(prefix))?)
        .event()
        .max_notifiers(max_clients + 4)
        .max_listeners(1)
        .max_nodes(max_clients + 8)
        .create()
        .map_err(ipc("creating the echo wake-up service"))?;
    let listener = wake_service.listener_builder().create().map_err(ipc("echo listener"))?;
    let mut notifiers: HashMap<u64, Notifier<ipc::Service>> = HashMap::with_capacity(max_clients);
    println!("READY");
    use std::io::Write;
    std::io::stdout().flush()?;

    match wake {
        WakeMode::Event => {
            // sentineld's loop: a WaitSet on the wake-up listener plus its housekeeping tick.
            let waitset = WaitSetBuilder::new()
                .signal_handling_mode(SignalHandlingMode::Disabled)
                .create::<ipc::Service>()
                .map_err(ipc("WaitSet"))?;
            let _listener_guard = waitset.attach_notification(&listener).map_err(ipc("WaitSet attach"))?;
            let _tick_guard = waitset.attach_interval(Duration::from_millis(100)).map_err(ipc("WaitSet tick"))?;
            while !terminate.load(Ordering::Relaxed) {
                let _ = waitset.wait_and_process_once(|_| CallbackProgression::Continue);
                let _ = listener.try_wait(|_| {});
                drain(&node, prefix, &server, &mut notifiers);
            }
        }
        WakeMode::BusyPoll => {
            while !terminate.load(Ordering::Relaxed) {
                let _ = listener.try_wait(|_| {});
                if drain(&node, prefix, &server, &mut notifiers) == 0 {
                    std::hint::spin_loop();
                }
            }
        }
    }
    Ok(())
}

/// Answers every pending request with a verdict-sized reply and wakes its client.
fn drain(
    node: &Node<ipc::Service>,
    prefix: &str,
    server: &EchoServer,
    notifiers: &mut HashMap<u64, Notifier<ipc::Service>>,
) -> usize {
    let mut served = 0;
    loop {
        let request = match server.receive() {
            Ok(Some(request)) => request,
            Ok(None) => break,
            Err(e) => {
                eprintln!("sentinel-bench echo server: receive failed: {e:?}");
                break;
            }
        };
        let header = *request.user_header();
        let reply = Verdict { episode_id: header.episode_id, query_index: header.query_index, ..Verdict::default() };
        let _ = request.send_copy(reply);
        drop(request);
        let client = header.episode_id;
        if !notifiers.contains_key(&client)
            && let Some(n) = open_notifier(node, &echo_client_wake(prefix, client))
        {
            notifiers.insert(client, n);
        }
        if let Some(n) = notifiers.get(&client) {
            let _ = n.notify();
        }
        served += 1;
    }
    served
}

fn open_notifier(node: &Node<ipc::Service>, name: &str) -> Option<Notifier<ipc::Service>> {
    let name = ServiceName::new(name).ok()?;
    node.service_builder(&name).event().open().ok()?.notifier_builder().create().ok()
}

type Ipc = ipc_threadsafe::Service;

/// A client of the echo, with the ports and wait loop of `sentinel_client`.
pub struct EchoClient {
    _node: Node<Ipc>,
    client: Client<Ipc, [f32], CheckHeader, Verdict, ()>,
    notifier: Notifier<Ipc>,
    _wake_service: iceoryx2::service::port_factory::event::PortFactory<Ipc>,
    listener: Listener<Ipc>,
    index: u64,
    seq: u64,
    timeout: Duration,
}

impl EchoClient {
    /// Opens the echo under `prefix` (waiting up to `timeout` for the server) as client `index`,
    /// with room for requests of `payload_len` floats.
    pub fn open(prefix: &str, index: u64, payload_len: usize, timeout: Duration) -> Result<EchoClient> {
        let node = NodeBuilder::new()
            .name(&NodeName::new("sentinel-bench-echo-client").map_err(ipc("node name"))?)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .map_err(ipc("echo client node"))?;
        let deadline = Instant::now() + timeout;
        let service = loop {
            let opened = node
                .service_builder(&service_name(&echo_service(prefix))?)
                .request_response::<[f32], Verdict>()
                .request_user_header::<CheckHeader>()
                .open();
            match opened {
                Ok(s) if s.dynamic_config().number_of_servers() > 0 => break s,
                _ if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(10)),
                Ok(_) => bail!("the echo service under {prefix:?} has no server"),
                Err(e) => bail!("opening the echo service under {prefix:?}: {e:?}"),
            }
        };
        let client = service
            .client_builder()
            .initial_max_slice_len(payload_len.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(ipc("echo client"))?;
        let notifier = node
            .service_builder(&service_name(&echo_wake(prefix))?)
            .event()
            .open()
            .map_err(ipc("opening the echo wake-up service"))?
            .notifier_builder()
            .create()
            .map_err(ipc("echo notifier"))?;
        let wake_service = node
            .service_builder(&service_name(&echo_client_wake(prefix, index))?)
            .event()
            .max_notifiers(2)
            .max_listeners(1)
            .max_nodes(3)
            .create()
            .map_err(ipc("creating the echo client's wake-up service"))?;
        let listener = wake_service.listener_builder().create().map_err(ipc("echo client listener"))?;
        Ok(EchoClient { _node: node, client, notifier, _wake_service: wake_service, listener, index, seq: 0, timeout })
    }

    /// One round trip of `batch`: copied into a loaned request (not timed), then timed from
    /// send to the reply read, like a check.
    pub fn round_trip(&mut self, batch: &[f32]) -> Result<Duration> {
        let mut request = self.client.loan_slice(batch.len()).map_err(ipc("loaning an echo request"))?;
        *request.user_header_mut() = CheckHeader {
            episode_id: self.index,
            query_index: self.seq,
            protocol_version: PROTOCOL_VERSION,
            batch: batch.len() as u32,
            ..CheckHeader::default()
        };
        request.payload_mut().copy_from_slice(batch);
        self.seq += 1;
        let start = Instant::now();
        let pending = request.send().map_err(ipc("sending an echo request"))?;
        let _ = self.notifier.notify();
        let deadline = start + self.timeout;
        loop {
            if let Some(reply) = pending.receive().map_err(ipc("receiving an echo reply"))? {
                let verdict: Verdict = *reply.payload();
                std::hint::black_box(verdict);
                return Ok(start.elapsed());
            }
            if !pending.is_connected() {
                // The server lets go of a request right after answering it: the reply may have
                // landed between the receive above and this check (read it once more).
                if let Some(reply) = pending.receive().map_err(ipc("receiving an echo reply"))? {
                    let verdict: Verdict = *reply.payload();
                    std::hint::black_box(verdict);
                    return Ok(start.elapsed());
                }
                bail!("the echo server dropped request {} without answering", self.seq - 1);
            }
            let now = Instant::now();
            if now >= deadline {
                bail!("no echo reply within {:?}", self.timeout);
            }
            self.listener
                .timed_wait(|_| {}, (deadline - now).min(Duration::from_millis(20)))
                .map_err(ipc("waiting for an echo wake-up"))?;
        }
    }
}

/// The `echo-server` process: serves until SIGTERM or SIGINT.
pub fn run_server_process(prefix: &str, wake: WakeMode, max_clients: usize) -> Result<()> {
    let terminate = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGTERM, terminate.clone()).context("SIGTERM handler")?;
    signal_hook::flag::register(signal_hook::consts::SIGINT, terminate.clone()).context("SIGINT handler")?;
    serve(prefix, wake, max_clients, terminate)
}
