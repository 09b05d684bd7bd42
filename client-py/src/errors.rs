//! Rust errors as the Python exceptions of `sentinel.errors`.

use pyo3::PyErr;
use sentinel_client::ClientError;
use sentinel_client::wire::ErrorCode;

pyo3::import_exception!(sentinel.errors, SentinelError);
pyo3::import_exception!(sentinel.errors, MonitorUnavailable);
pyo3::import_exception!(sentinel.errors, InvalidInput);
pyo3::import_exception!(sentinel.errors, ProtocolMismatch);
pyo3::import_exception!(sentinel.errors, Rejected);
pyo3::import_exception!(sentinel.errors, EpisodeEnded);

/// Maps a client error to its Python exception. Daemon refusals that are about the caller's
/// data (shape, length, non-finite values, limits) are `InvalidInput`, like the same mistakes
/// caught before sending.
pub fn client_error(err: ClientError) -> PyErr {
    let text = err.to_string();
    match err {
        ClientError::Unavailable(_) => MonitorUnavailable::new_err(text),
        ClientError::ProtocolMismatch(_) => ProtocolMismatch::new_err(text),
        ClientError::InvalidInput(_) => InvalidInput::new_err(text),
        ClientError::EpisodeEnded(_) => EpisodeEnded::new_err(text),
        ClientError::Rejected { code, .. } => match code {
            ErrorCode::PayloadLength
            | ErrorCode::DimsMismatch
            | ErrorCode::NonFinite
            | ErrorCode::LimitExceeded
            | ErrorCode::BadRequest => InvalidInput::new_err(text),
            ErrorCode::EpisodeEnded => EpisodeEnded::new_err(text),
            // Episode ids are unique per daemon start: an unknown one means the daemon restarted.
            ErrorCode::UnknownEpisode => MonitorUnavailable::new_err(format!(
                "{text} (sentineld restarted: connect again and begin a new episode)"
            )),
            ErrorCode::ShuttingDown => MonitorUnavailable::new_err(text),
            ErrorCode::ProtocolVersion => ProtocolMismatch::new_err(text),
            _ => Rejected::new_err((text, code.name())),
        },
        ClientError::Ipc { .. } => SentinelError::new_err(text),
    }
}

/// An `InvalidInput` with `message`.
pub fn invalid(message: impl Into<String>) -> PyErr {
    InvalidInput::new_err(message.into())
}
