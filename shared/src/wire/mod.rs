//! The shared-memory wire protocol spoken between `sentineld` and its clients.
//!
//! Everything a client written against the official iceoryx2 0.10.0 bindings needs is here and
//! in `docs/wire.md`: the service names ([`ServiceNames`]), the `#[repr(C)]` message types with
//! their versioned iceoryx2 type names ([`ControlRequest`], [`ControlResponse`],
//! [`CheckHeader`], [`Verdict`], [`FrameHeader`]), the payload layout of a check
//! ([`CheckLayout`]), the detector slots of a verdict ([`detector`]) and the error codes
//! ([`ErrorCode`]). Every field is a fixed-width integer, `f64` or a byte array, largest first,
//! with explicit padding, so ctypes, C and C++ see the same layout as Rust.

mod codes;
mod events;
mod messages;
mod names;
mod text;

pub use codes::{ErrorCode, UnknownErrorCode, error_code};
pub use events::{EVENT_TEXT_LEN, Event, event_kind, reload_flags};
pub use messages::{
    CheckHeader, CheckLayout, ControlRequest, ControlResponse, FrameHeader, Verdict, check_flags, control_flags,
    detector, op, success_label, verdict_flags, vlm_status,
};
pub use names::{ServiceNameError, ServiceNames};
pub use text::{TextError, decode_text, encode_text};

/// The protocol version. Every request carries it; the daemon refuses any other value with
/// [`ErrorCode::ProtocolVersion`]. A change of any layout also changes the type names (the
/// `v1` in `sentinel.v1.*`), so iceoryx2 itself refuses to connect mismatched peers.
pub const PROTOCOL_VERSION: u32 = 1;

/// Length of the fixed-size message field of responses (UTF-8, NUL-padded).
pub const MESSAGE_LEN: usize = 128;
/// Length of the task name field of [`ControlRequest`].
pub const TASK_NAME_LEN: usize = 64;
/// Length of the comma-separated scalar names field of [`ControlRequest`].
pub const SCALAR_NAMES_LEN: usize = 256;
/// Length of the free-text task description field of [`ControlRequest`].
pub const DESCRIPTION_LEN: usize = 1024;
/// Number of detector slots in a [`Verdict`].
pub const MAX_DETECTORS: usize = 16;
/// Most per-query scalars an episode may carry (slots `SCALAR_BASE..SCALAR_BASE + MAX_SCALARS`).
pub const MAX_SCALARS: usize = 8;
