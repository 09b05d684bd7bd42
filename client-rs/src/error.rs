//! The client's typed errors.

use sentinel_core::wire::ErrorCode;

/// Everything a client call can fail with.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// No daemon serves the prefix, it died or restarted, or it did not answer within the
    /// timeout. Connect again (and begin a new episode) once it is back.
    #[error("sentineld is unavailable: {0}")]
    Unavailable(String),
    /// The daemon speaks another protocol version (or type layout).
    #[error("protocol mismatch: {0}")]
    ProtocolMismatch(String),
    /// The caller's arguments are wrong (shape, length, text too long); nothing was sent.
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// The daemon answered with an error code; the episode is still usable unless the code
    /// says otherwise (`unknown_episode`, `episode_ended`).
    #[error("sentineld refused the request: {code}: {message}")]
    Rejected {
        /// The wire error code.
        code: ErrorCode,
        /// The daemon's message.
        message: String,
    },
    /// The episode was already ended by this client.
    #[error("episode {0:#x} was already ended")]
    EpisodeEnded(u64),
    /// An iceoryx2 call failed (shared memory exhausted, permissions, ...).
    #[error("iceoryx2 {what} failed: {detail}")]
    Ipc {
        /// The operation.
        what: &'static str,
        /// iceoryx2's error.
        detail: String,
    },
}

impl ClientError {
    pub(crate) fn ipc<E: core::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> ClientError {
        move |e| ClientError::Ipc { what, detail: format!("{e:?}") }
    }

    /// Maps a wire error code and message to the matching error.
    pub(crate) fn from_wire(code: u32, message: &[u8]) -> ClientError {
        let message = sentinel_core::wire::decode_text(message).unwrap_or("<message not UTF-8>").to_owned();
        match ErrorCode::from_code(code) {
            Ok(Some(ErrorCode::ProtocolVersion)) => ClientError::ProtocolMismatch(message),
            Ok(Some(code)) => ClientError::Rejected { code, message },
            Ok(None) => ClientError::Ipc { what: "decode", detail: "an error of code 0".into() },
            Err(unknown) => ClientError::ProtocolMismatch(format!("{unknown}: {message}")),
        }
    }

    /// The daemon's error code, if the daemon refused the request.
    pub fn code(&self) -> Option<ErrorCode> {
        match self {
            ClientError::Rejected { code, .. } => Some(*code),
            ClientError::ProtocolMismatch(_) => Some(ErrorCode::ProtocolVersion),
            _ => None,
        }
    }
}
