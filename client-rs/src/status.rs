//! `sentinel status`: one STATUS round trip without registering as a client, and the detailed
//! status (`STATUS_DETAIL` on `<prefix>/vlm`, JSON: version, calibrations, alarms, recording).

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::request_response::RequestResponseOpenError;
use sentinel_core::wire::{ControlRequest, ControlResponse, ServiceNames, op};

use crate::ClientError;
use crate::connection::Ipc;

/// The daemon's counters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DaemonStatus {
    /// The daemon's process id.
    pub pid: u32,
    /// Seconds since start.
    pub uptime_s: f64,
    /// Registered clients.
    pub clients: u32,
    /// Open episodes.
    pub open_episodes: u32,
    /// Episodes begun since start.
    pub episodes_begun: u64,
    /// Checks answered since start.
    pub checks_served: u64,
    /// Compute-time percentiles of the recent checks in microseconds: p50, p99, p99.9, max
    /// (NaN before the first check).
    pub compute_us: [f64; 4],
    /// How many recent checks the percentiles cover.
    pub compute_samples: u32,
}

impl From<&ControlResponse> for DaemonStatus {
    fn from(r: &ControlResponse) -> Self {
        Self {
            pid: r.daemon_pid,
            uptime_s: r.uptime_s,
            clients: r.clients,
            open_episodes: r.open_episodes,
            episodes_begun: r.episodes_begun,
            checks_served: r.checks_served,
            compute_us: [r.compute_us_p50, r.compute_us_p99, r.compute_us_p999, r.compute_us_max],
            compute_samples: r.compute_samples,
        }
    }
}

/// Asks the daemon serving `prefix` for its status, waiting at most `timeout`.
pub fn query_status(prefix: &str, timeout: Duration) -> Result<DaemonStatus, ClientError> {
    status_round_trip::<ControlResponse, _>(prefix, op::STATUS, ServiceNames::control, timeout, |answer| {
        Ok(DaemonStatus::from(&crate::connection::check_control_answer(*answer)?))
    })
}

/// The answer type of a status service (`ControlResponse` for STATUS, bytes for
/// STATUS_DETAIL). iceoryx2 opens and receives sized and slice payloads through different
/// impls, so [`impl_status_answer`] writes the same code for each.
trait StatusAnswer: core::fmt::Debug + IceoryxSend {
    /// Opens the request-response service `service` (a server must serve it: else
    /// `Unavailable`, naming `prefix`) and a client of it.
    fn open_client(
        node: &Node<Ipc>,
        service: &ServiceName,
        prefix: &str,
    ) -> Result<Client<Ipc, ControlRequest, (), Self, ()>, ClientError>;

    /// The answer to `pending` if it is in, through `read`.
    fn try_receive<T>(
        pending: &PendingResponse<Ipc, ControlRequest, (), Self, ()>,
        read: impl FnOnce(&Self) -> Result<T, ClientError>,
    ) -> Result<Option<T>, ClientError>;
}

/// Why the status service of `prefix` cannot be opened, in words: no daemon (the usual case,
/// without iceoryx2's variant name), or what else iceoryx2 reports.
fn unavailable_reason(prefix: &str, e: RequestResponseOpenError) -> String {
    match e {
        // A service still being created is no daemon serving yet either.
        RequestResponseOpenError::DoesNotExist | RequestResponseOpenError::HangsInCreation => {
            format!("no sentineld serves prefix {prefix:?}")
        }
        other => format!("cannot open the status service of prefix {prefix:?} (iceoryx2: {other})"),
    }
}

/// Implements [`StatusAnswer`] for an answer type.
macro_rules! impl_status_answer {
    ($res:ty) => {
        impl StatusAnswer for $res {
            fn open_client(
                node: &Node<Ipc>,
                service: &ServiceName,
                prefix: &str,
            ) -> Result<Client<Ipc, ControlRequest, (), Self, ()>, ClientError> {
                let service = node
                    .service_builder(service)
                    .request_response::<ControlRequest, $res>()
                    .open()
                    .map_err(|e| ClientError::Unavailable(unavailable_reason(prefix, e)))?;
                if service.dynamic_config().number_of_servers() == 0 {
                    return Err(ClientError::Unavailable(format!("no sentineld serves prefix {prefix:?}")));
                }
                service.client_builder().create().map_err(ClientError::ipc("status client"))
            }

            fn try_receive<T>(
                pending: &PendingResponse<Ipc, ControlRequest, (), Self, ()>,
                read: impl FnOnce(&Self) -> Result<T, ClientError>,
            ) -> Result<Option<T>, ClientError> {
                pending
                    .receive()
                    .map_err(ClientError::ipc("receiving the status"))?
                    .map(|a| read(a.payload()))
                    .transpose()
            }
        }
    };
}

impl_status_answer!(ControlResponse);
impl_status_answer!([u8]);

/// One status request of `op` to the daemon serving `prefix` on the request-response service
/// `service` (answering `Res`), without registering as a client: opens a node, the service's
/// client and the daemon's wake-up notifier, sends, and polls for the answer until `timeout`;
/// `read` turns the answer into the result.
fn status_round_trip<Res, T>(
    prefix: &str,
    op: u32,
    service: fn(&ServiceNames) -> String,
    timeout: Duration,
    read: impl Fn(&Res) -> Result<T, ClientError>,
) -> Result<T, ClientError>
where
    Res: StatusAnswer + ?Sized,
{
    let names = ServiceNames::new(prefix).map_err(|e| ClientError::InvalidInput(e.to_string()))?;
    let node = NodeBuilder::new()
        .config(&crate::connection::iceoryx2_config()?)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(ClientError::ipc("node creation"))?;
    let name = |n: String| ServiceName::new(&n).map_err(|e| ClientError::InvalidInput(format!("{n:?}: {e:?}")));
    let client = Res::open_client(&node, &name(service(&names))?, prefix)?;
    let wake = node
        .service_builder(&name(names.daemon_wake())?)
        .event()
        .open()
        .map_err(|e| ClientError::Unavailable(format!("opening {}: {e:?}", names.daemon_wake())))?
        .notifier_builder()
        .create()
        .map_err(ClientError::ipc("daemon notifier"))?;
    let request = ControlRequest { op, pid: std::process::id(), ..ControlRequest::default() };
    let pending = client.send_copy(request).map_err(ClientError::ipc("sending the status request"))?;
    let _ = wake.notify();
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(answer) = Res::try_receive(&pending, &read)? {
            return Ok(answer);
        }
        if Instant::now() >= deadline {
            return Err(ClientError::Unavailable(format!("no status answer within {timeout:?}")));
        }
        // Status is rare and not latency-critical: poll instead of owning a wake-up service.
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// A calibration in force, from [`StatusDetail`].
#[derive(Debug, Clone, PartialEq)]
pub struct CalibratedTask {
    /// The task.
    pub task: String,
    /// The calibration file.
    pub file: String,
    /// `conformal` or `reference`.
    pub quantile: String,
    /// Threshold per detector.
    pub thresholds: BTreeMap<String, f64>,
    /// When the daemon loaded it (Unix seconds).
    pub loaded_unix_s: f64,
}

/// A calibration file the daemon refuses (its task runs uncalibrated), from [`StatusDetail`].
#[derive(Debug, Clone, PartialEq)]
pub struct RejectedCalibration {
    /// The task it leaves uncalibrated.
    pub task: String,
    /// The file.
    pub file: String,
    /// Why.
    pub reason: String,
}

/// The daemon's detailed status (`STATUS_DETAIL`, `docs/wire.md`): the main fields typed, the
/// whole document in [`StatusDetail::json`].
#[derive(Debug, Clone, PartialEq)]
pub struct StatusDetail {
    /// The daemon's version (`sentineld --version`).
    pub version: String,
    /// The wire protocol version it speaks.
    pub protocol_version: u32,
    /// Its service prefix.
    pub prefix: String,
    /// Its process id.
    pub pid: u32,
    /// Seconds since start.
    pub uptime_s: f64,
    /// Calibrations in force.
    pub calibrated: Vec<CalibratedTask>,
    /// Rejected calibration files.
    pub rejected: Vec<RejectedCalibration>,
    /// The JSON document as sent.
    pub json: serde_json::Value,
}

impl StatusDetail {
    /// Reads the typed fields of the daemon's JSON; a missing one is a protocol mismatch.
    pub fn from_json(json: serde_json::Value) -> Result<StatusDetail, ClientError> {
        let bad = |what: &str| ClientError::ProtocolMismatch(format!("status detail without {what}"));
        let text = |v: &serde_json::Value, key: &str| v[key].as_str().map(str::to_owned).ok_or_else(|| bad(key));
        let calibration = &json["calibration"];
        let calibrated = calibration["calibrated"]
            .as_array()
            .ok_or_else(|| bad("calibration.calibrated"))?
            .iter()
            .map(|c| {
                let thresholds = c["thresholds"]
                    .as_object()
                    .ok_or_else(|| bad("thresholds"))?
                    .iter()
                    .map(|(k, v)| v.as_f64().map(|v| (k.clone(), v)).ok_or_else(|| bad("a numeric threshold")))
                    .collect::<Result<_, _>>()?;
                Ok(CalibratedTask {
                    task: text(c, "task")?,
                    file: text(c, "file")?,
                    quantile: text(c, "quantile")?,
                    thresholds,
                    loaded_unix_s: c["loaded_unix_s"].as_f64().ok_or_else(|| bad("loaded_unix_s"))?,
                })
            })
            .collect::<Result<_, ClientError>>()?;
        let rejected = calibration["rejected"]
            .as_array()
            .ok_or_else(|| bad("calibration.rejected"))?
            .iter()
            .map(|r| {
                Ok(RejectedCalibration { task: text(r, "task")?, file: text(r, "file")?, reason: text(r, "reason")? })
            })
            .collect::<Result<_, ClientError>>()?;
        Ok(StatusDetail {
            version: text(&json, "version")?,
            protocol_version: json["protocol_version"].as_u64().ok_or_else(|| bad("protocol_version"))? as u32,
            prefix: text(&json, "prefix")?,
            pid: json["pid"].as_u64().ok_or_else(|| bad("pid"))? as u32,
            uptime_s: json["uptime_s"].as_f64().ok_or_else(|| bad("uptime_s"))?,
            calibrated,
            rejected,
            json,
        })
    }
}

/// Asks the daemon serving `prefix` for its detailed status (works with or without a VLM
/// monitor), waiting at most `timeout`.
pub fn query_status_detail(prefix: &str, timeout: Duration) -> Result<StatusDetail, ClientError> {
    status_round_trip::<[u8], _>(prefix, op::STATUS_DETAIL, ServiceNames::vlm, timeout, |payload| {
        let json: serde_json::Value = serde_json::from_slice(payload)
            .map_err(|e| ClientError::ProtocolMismatch(format!("the status detail is not JSON: {e}")))?;
        let error = json["error"].as_u64().unwrap_or(0) as u32;
        if error != 0 {
            let mut message = [0u8; sentinel_core::wire::MESSAGE_LEN];
            sentinel_core::wire::encode_text(&mut message, json["message"].as_str().unwrap_or(""));
            return Err(ClientError::from_wire(error, &message));
        }
        StatusDetail::from_json(json)
    })
}
