//! Error codes carried in the `error` field of [`super::Verdict`] and [`super::ControlResponse`].

/// The error codes as plain `u32` constants, for readers of the wire format.
pub mod error_code {
    /// No error.
    pub const OK: u32 = 0;
    /// The request's `protocol_version` is not [`crate::wire::PROTOCOL_VERSION`].
    pub const PROTOCOL_VERSION: u32 = 1;
    /// The request named an episode id this daemon never issued (or a previous daemon did).
    pub const UNKNOWN_EPISODE: u32 = 2;
    /// The episode was already ended (by the client, or aborted by the daemon).
    pub const EPISODE_ENDED: u32 = 3;
    /// `query_index` is not the episode's next query index.
    pub const OUT_OF_ORDER: u32 = 4;
    /// The payload's element count does not match what the header announces.
    pub const PAYLOAD_LENGTH: u32 = 5;
    /// The header's batch, horizon, action dim or scalar count differ from the episode's.
    pub const DIMS_MISMATCH: u32 = 6;
    /// The payload holds NaN, infinity or a magnitude above 1e15.
    pub const NON_FINITE: u32 = 7;
    /// B, h, |A|, the scalar count or a frame is above the daemon's configured maximum.
    pub const LIMIT_EXCEEDED: u32 = 8;
    /// A malformed request: unknown op, k >= h, empty or invalid UTF-8 text, and the like.
    pub const BAD_REQUEST: u32 = 9;
    /// The daemon already holds its configured maximum of open episodes or clients.
    pub const CAPACITY: u32 = 10;
    /// The daemon is shutting down and takes no new episodes.
    pub const SHUTTING_DOWN: u32 = 11;
    /// An unexpected failure inside the daemon (logged there).
    pub const INTERNAL: u32 = 12;
    /// A check or END for an episode that another client (node) began: an episode belongs to
    /// the node that sent its BEGIN.
    pub const NOT_OWNER: u32 = 13;
}

/// An error code as a Rust enum; `ErrorCode::from_code(c)` maps the wire value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum ErrorCode {
    /// See [`error_code::PROTOCOL_VERSION`].
    ProtocolVersion = error_code::PROTOCOL_VERSION,
    /// See [`error_code::UNKNOWN_EPISODE`].
    UnknownEpisode = error_code::UNKNOWN_EPISODE,
    /// See [`error_code::EPISODE_ENDED`].
    EpisodeEnded = error_code::EPISODE_ENDED,
    /// See [`error_code::OUT_OF_ORDER`].
    OutOfOrder = error_code::OUT_OF_ORDER,
    /// See [`error_code::PAYLOAD_LENGTH`].
    PayloadLength = error_code::PAYLOAD_LENGTH,
    /// See [`error_code::DIMS_MISMATCH`].
    DimsMismatch = error_code::DIMS_MISMATCH,
    /// See [`error_code::NON_FINITE`].
    NonFinite = error_code::NON_FINITE,
    /// See [`error_code::LIMIT_EXCEEDED`].
    LimitExceeded = error_code::LIMIT_EXCEEDED,
    /// See [`error_code::BAD_REQUEST`].
    BadRequest = error_code::BAD_REQUEST,
    /// See [`error_code::CAPACITY`].
    Capacity = error_code::CAPACITY,
    /// See [`error_code::SHUTTING_DOWN`].
    ShuttingDown = error_code::SHUTTING_DOWN,
    /// See [`error_code::INTERNAL`].
    Internal = error_code::INTERNAL,
    /// See [`error_code::NOT_OWNER`].
    NotOwner = error_code::NOT_OWNER,
}

/// A wire error code this version does not know.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("unknown error code {0}")]
pub struct UnknownErrorCode(pub u32);

impl ErrorCode {
    /// Every code, in wire order.
    pub const ALL: [ErrorCode; 13] = [
        ErrorCode::ProtocolVersion,
        ErrorCode::UnknownEpisode,
        ErrorCode::EpisodeEnded,
        ErrorCode::OutOfOrder,
        ErrorCode::PayloadLength,
        ErrorCode::DimsMismatch,
        ErrorCode::NonFinite,
        ErrorCode::LimitExceeded,
        ErrorCode::BadRequest,
        ErrorCode::Capacity,
        ErrorCode::ShuttingDown,
        ErrorCode::Internal,
        ErrorCode::NotOwner,
    ];

    /// The wire value.
    pub fn code(self) -> u32 {
        self as u32
    }

    /// `Ok(None)` for [`error_code::OK`], the code otherwise.
    pub fn from_code(code: u32) -> Result<Option<ErrorCode>, UnknownErrorCode> {
        if code == error_code::OK {
            return Ok(None);
        }
        Self::ALL.iter().copied().find(|c| c.code() == code).map(Some).ok_or(UnknownErrorCode(code))
    }

    /// The stable snake-case name used in docs and logs.
    pub fn name(self) -> &'static str {
        match self {
            ErrorCode::ProtocolVersion => "protocol_version",
            ErrorCode::UnknownEpisode => "unknown_episode",
            ErrorCode::EpisodeEnded => "episode_ended",
            ErrorCode::OutOfOrder => "out_of_order",
            ErrorCode::PayloadLength => "payload_length",
            ErrorCode::DimsMismatch => "dims_mismatch",
            ErrorCode::NonFinite => "non_finite",
            ErrorCode::LimitExceeded => "limit_exceeded",
            ErrorCode::BadRequest => "bad_request",
            ErrorCode::Capacity => "capacity",
            ErrorCode::ShuttingDown => "shutting_down",
            ErrorCode::Internal => "internal",
            ErrorCode::NotOwner => "not_owner",
        }
    }
}

impl core::fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{} ({})", self.name(), self.code())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip_and_are_distinct() {
        assert_eq!(ErrorCode::from_code(0), Ok(None));
        for (i, c) in ErrorCode::ALL.iter().enumerate() {
            assert_eq!(c.code(), i as u32 + 1, "codes are dense and in wire order");
            assert_eq!(ErrorCode::from_code(c.code()), Ok(Some(*c)));
        }
        assert_eq!(ErrorCode::from_code(999), Err(UnknownErrorCode(999)));
        let names: std::collections::BTreeSet<_> = ErrorCode::ALL.iter().map(|c| c.name()).collect();
        assert_eq!(names.len(), ErrorCode::ALL.len());
    }
}
