//! Typed errors of the VLM monitor. None of them ever holds an API key.

use std::time::Duration;

use sentinel_core::config_file::ConfigFileError;
use thiserror::Error;

/// Errors of setting the monitor up or of starting an episode.
#[derive(Debug, Error)]
pub enum VlmError {
    /// The config file could not be read, its TOML did not parse (unknown key, wrong type) or a
    /// value is out of range; the message names the file (`inline text` for
    /// [`VlmConfig::from_toml_str`](crate::VlmConfig::from_toml_str)) and the key. The
    /// [`ConfigFileError`] is part of the message, not a `source` (a report that prints the
    /// chain would print it twice).
    #[error("VLM config: {0}")]
    File(ConfigFileError),
    /// The environment variable named by `provider.api_key_env` is unset or empty.
    #[error("VLM config: environment variable `{env}` (provider.api_key_env) is unset or empty")]
    MissingApiKey {
        /// Its name.
        env: String,
    },
    /// The runtime threads could not be started.
    #[error("VLM monitor: cannot start the runtime: {0}")]
    Runtime(std::io::Error),
    /// The HTTP client could not be built.
    #[error("VLM monitor: cannot build the HTTP client: {0}")]
    HttpClient(String),
    /// The episode lacks something the VLM needs.
    #[error("VLM episode: `{field}` {message}")]
    Episode {
        /// The missing or bad field (`description`, `time_limit_s`, ...).
        field: &'static str,
        /// What is wrong.
        message: String,
    },
    /// A prompt variant needs reference frames the task was not given.
    #[error("VLM episode: prompt variant `{variant}` needs {what}, and the task has none")]
    MissingReference {
        /// The variant.
        variant: sentinel_core::vlm::PromptVariant,
        /// "a success video" or "goal images".
        what: &'static str,
    },
    /// A frame was bad.
    #[error(transparent)]
    Frame(#[from] FrameError),
}

impl From<ConfigFileError> for VlmError {
    fn from(error: ConfigFileError) -> Self {
        VlmError::File(error)
    }
}

/// A frame that cannot be used.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum FrameError {
    /// The pixel buffer does not hold height x width x 3 bytes.
    #[error("frame: {len} bytes for {height}x{width} RGB (want {want})")]
    SizeMismatch {
        /// Rows.
        height: usize,
        /// Columns.
        width: usize,
        /// Bytes given.
        len: usize,
        /// Bytes wanted.
        want: usize,
    },
    /// Zero or more than 65535 rows or columns (JPEG's limit).
    #[error("frame: {height}x{width} is not a JPEG-encodable size (1..=65535 each)")]
    BadSize {
        /// Rows.
        height: usize,
        /// Columns.
        width: usize,
    },
    /// A frame's step is not after the previous frame's.
    #[error("frame: step {step} is not after the previous frame's step {previous}")]
    OutOfOrder {
        /// The step given.
        step: i64,
        /// The newest step so far.
        previous: i64,
    },
    /// The JPEG encoder failed.
    #[error("frame: JPEG encoding failed: {0}")]
    Encode(String),
}

/// Why one request attempt failed (never holds the key: texts from servers are redacted).
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RequestError {
    /// No full answer within `retry.timeout_s`.
    #[error("no answer within {0:?}")]
    Timeout(Duration),
    /// The connection failed (refused, reset, DNS, TLS).
    #[error("connection failed: {0}")]
    Connect(String),
    /// The server answered with an error status.
    #[error("HTTP {status}: {message}")]
    Status {
        /// The HTTP status code.
        status: u16,
        /// The error message from the body (the provider's `error.message`) or the body's start.
        message: String,
        /// The server's `Retry-After`, when it gave one.
        retry_after: Option<Duration>,
    },
    /// A 2xx answer whose body is not the provider's response format.
    #[error("malformed response: {0}")]
    Malformed(String),
    /// A 2xx answer without any text (refusal, safety block, empty content).
    #[error("no text in the response: {0}")]
    NoText(String),
}

impl RequestError {
    /// Whether a later attempt may succeed.
    pub fn is_retryable(&self) -> bool {
        match self {
            RequestError::Timeout(_) | RequestError::Connect(_) => true,
            RequestError::Status { status, .. } => matches!(status, 408 | 409 | 429) || *status >= 500,
            RequestError::Malformed(_) | RequestError::NoText(_) => false,
        }
    }
}
