//! The daemon's iceoryx2 services and ports, created (or re-opened after a crash) at start.

use iceoryx2::identifiers::UniqueClientId;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::server::Server;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::dynamic_config::request_response::ClientDetails;
use iceoryx2::service::port_factory::request_response::PortFactory as RequestResponseFactory;
use sentinel_core::wire::{CheckHeader, ControlRequest, ControlResponse, FrameHeader, ServiceNames, Verdict};

use crate::config::DaemonConfig;

/// Responses of `<prefix>/vlm` (VLM answers, STATUS_DETAIL) preallocated by the daemon: at
/// most this many can be unread by their clients at once; a further request then goes
/// unanswered (logged) until one is read or its client has gone (`docs/sentineld.md`, "Known
/// limits").
pub const VLM_RESPONSE_POOL: usize = 64;

/// Every port the event loop serves.
pub struct Ports {
    /// The daemon's node.
    pub node: Node<ipc::Service>,
    /// HELLO, BEGIN, END, STATUS, BYE.
    pub control: Server<ipc::Service, ControlRequest, (), ControlResponse, ()>,
    /// Checks.
    pub check: Server<ipc::Service, [f32], CheckHeader, Verdict, ()>,
    /// Frames.
    pub frames: Subscriber<ipc::Service, [u8], FrameHeader>,
    /// Requests for the VLM answers of an episode (answered with JSON).
    pub vlm: Server<ipc::Service, ControlRequest, (), [u8], ()>,
    names: ServiceNames,
    control_service: RequestResponseFactory<ipc::Service, ControlRequest, (), ControlResponse, ()>,
    check_service: RequestResponseFactory<ipc::Service, [f32], CheckHeader, Verdict, ()>,
    /// Most requests the check service can have in flight at once, over every client: the
    /// capacity of the daemon's per-wake-up receive buffer.
    pub max_pending_checks: usize,
    /// The same for the control service.
    pub max_pending_control: usize,
}

/// Why the services could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum PortsError {
    /// An iceoryx2 call failed.
    #[error("{what}: {detail}")]
    Ipc {
        /// What was being done.
        what: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// Another daemon serves the prefix.
    #[error("another sentineld already serves prefix {0:?}")]
    AlreadyServed(String),
    /// The iceoryx2 domain (`service.runtime_dir`) could not be set up.
    #[error(transparent)]
    Runtime(#[from] crate::runtime::RuntimeError),
}

fn ipc_err<E: core::fmt::Debug>(what: impl Into<String>) -> impl FnOnce(E) -> PortsError {
    let what = what.into();
    move |e| PortsError::Ipc { what, detail: format!("{e:?}") }
}

fn service_name(name: &str) -> Result<ServiceName, PortsError> {
    ServiceName::new(name).map_err(ipc_err(format!("service name {name:?}")))
}

impl Ports {
    /// Cleans up dead nodes, then creates (or opens, when live clients still hold them from a
    /// previous daemon) every service with the configured capacities.
    /// The listener for the clients' wake-up notifications comes separately, so a WaitSet can
    /// borrow it while the ports are in use.
    pub fn create(config: &DaemonConfig) -> Result<(Ports, Listener<ipc::Service>), PortsError> {
        let names = ServiceNames::new(&config.service.prefix).map_err(ipc_err("service prefix"))?;
        // The daemon's iceoryx2 domain (service.runtime_dir): every node, listing and clean-up
        // of the daemon uses its configuration, never iceoryx2's global one.
        let mut runtime = crate::runtime::Runtime::prepare(&config.service)?;
        let dead = crate::liveness::clean_dead_nodes(runtime.config());
        if dead > 0 {
            tracing::info!(dead, "removed stale resources of dead nodes");
        }
        let node = runtime.create_node("sentineld")?;
        if runtime.dir().is_none() {
            tracing::warn!(
                root = %runtime.config().global.root_path(),
                "iceoryx2's default domain, shared by every local user: any local user can block this daemon \
                 (fill or corrupt its shared iceoryx2 files); to avoid it give the daemon a private domain: \
                 service.runtime_dir (systemd: RuntimeDirectory=sentinel, runtime_dir = \"/run/sentinel\"; \
                 clients: SENTINEL_RUNTIME_DIR), see docs/sentineld.md"
            );
        }
        tracing::info!(runtime_dir = ?runtime.dir(), iceoryx2_prefix = runtime.prefix(), "iceoryx2 domain");
        let s = &config.service;
        let clients = s.max_clients + 8;
        let nodes = s.max_clients + 16;

        let control_service = node
            .service_builder(&service_name(&names.control())?)
            .request_response::<ControlRequest, ControlResponse>()
            .max_servers(2)
            .max_clients(clients)
            .max_nodes(nodes)
            .max_active_requests_per_client(4)
            .max_response_buffer_size(4)
            .open_or_create()
            .map_err(ipc_err(format!("creating {}", names.control())))?;
        if control_service.dynamic_config().number_of_servers() > 0 {
            return Err(PortsError::AlreadyServed(names.prefix().to_owned()));
        }
        let check_service = node
            .service_builder(&service_name(&names.check())?)
            .request_response::<[f32], Verdict>()
            .request_user_header::<CheckHeader>()
            .max_servers(2)
            .max_clients(clients)
            .max_nodes(nodes)
            // One request in flight, plus the previous ones the daemon keeps borrowed.
            .max_active_requests_per_client(s.held_requests_per_client + 2)
            .max_loaned_requests(2)
            .max_response_buffer_size(2)
            .open_or_create()
            .map_err(ipc_err(format!("creating {}", names.check())))?;
        let frames_service = node
            .service_builder(&service_name(&names.frames())?)
            .publish_subscribe::<[u8]>()
            .user_header::<FrameHeader>()
            .max_publishers(clients)
            .max_subscribers(2)
            .max_nodes(nodes)
            .subscriber_max_buffer_size(4)
            .subscriber_max_borrowed_samples(2)
            .history_size(0)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(ipc_err(format!("creating {}", names.frames())))?;
        let vlm_service = node
            .service_builder(&service_name(&names.vlm())?)
            .request_response::<ControlRequest, [u8]>()
            .max_servers(2)
            .max_clients(clients)
            .max_nodes(nodes)
            .max_active_requests_per_client(2)
            .max_response_buffer_size(2)
            .open_or_create()
            .map_err(ipc_err(format!("creating {}", names.vlm())))?;
        let wake_service = node
            .service_builder(&service_name(&names.daemon_wake())?)
            .event()
            .max_notifiers(clients + 8)
            .max_listeners(2)
            .max_nodes(nodes)
            .open_or_create()
            .map_err(ipc_err(format!("creating {}", names.daemon_wake())))?;

        let control = control_service.server_builder().create().map_err(ipc_err("control server"))?;
        let check = check_service.server_builder().create().map_err(ipc_err("check server"))?;
        let frames =
            frames_service.subscriber_builder().buffer_size(4).create().map_err(ipc_err("frames subscriber"))?;
        let vlm = vlm_service
            .server_builder()
            .initial_max_slice_len(64 * 1024)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            // iceoryx2 would preallocate responses for every client's every buffered answer
            // (thousands), and each client that leaves costs a scan of them in every one of
            // the 255 segments a growing slice may use: milliseconds of the event loop per
            // `sentinel status`. The daemon answers one request at a time and clients read
            // their answer at once, so a small pool serves them (docs/sentineld.md, limits).
            .override_response_preallocation(|n| n.min(VLM_RESPONSE_POOL))
            .create()
            .map_err(ipc_err("vlm server"))?;
        let wake = wake_service.listener_builder().create().map_err(ipc_err("wake-up listener"))?;
        let max_pending_checks = clients * (s.held_requests_per_client + 2);
        let max_pending_control = clients * 4;
        let ports = Ports {
            node,
            control,
            check,
            frames,
            vlm,
            names,
            control_service,
            check_service,
            max_pending_checks,
            max_pending_control,
        };
        Ok((ports, wake))
    }

    /// The service names.
    pub fn names(&self) -> &ServiceNames {
        &self.names
    }

    /// The node that created the control client port `origin` (what a control request's
    /// `ActiveRequest::origin` names): the sender's real identity, whatever node id it wrote.
    pub fn control_sender(&self, origin: UniqueClientId) -> Option<u128> {
        client_node(|f| self.control_service.dynamic_config().list_clients(f), origin)
    }

    /// The node that created the check client port `origin`.
    pub fn check_sender(&self, origin: UniqueClientId) -> Option<u128> {
        client_node(|f| self.check_service.dynamic_config().list_clients(f), origin)
    }

    /// A notifier on a client's wake-up service (`None` if the client has none).
    pub fn client_notifier(&self, node_id: u128) -> Option<Notifier<ipc::Service>> {
        let name = ServiceName::new(&self.names.client_wake(node_id)).ok()?;
        let service = self.node.service_builder(&name).event().open().ok()?;
        service.notifier_builder().create().ok()
    }
}

/// The node id of the client port `origin` of a request-response service, from the service's
/// dynamic configuration (walks the connected clients; allocates nothing).
fn client_node(
    list: impl FnOnce(&mut dyn FnMut(&ClientDetails) -> CallbackProgression),
    origin: UniqueClientId,
) -> Option<u128> {
    let mut node = None;
    list(&mut |details| {
        if details.client_id == origin {
            node = Some(details.node_id.value());
            CallbackProgression::Stop
        } else {
            CallbackProgression::Continue
        }
    });
    node
}
