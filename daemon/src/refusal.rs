//! Why the daemon refused a request: the wire error code the client reads
//! ([`sentinel_core::wire::ErrorCode`], `docs/wire.md`, "Error codes") and the message that
//! travels with it. Every refusal of a control request, a check, a frame-less VLM request or a
//! BEGIN is one [`Refusal`]; the refusals written more than once (the protocol version, the
//! per-dimension limits) have their own constructor, so each is written once.

use sentinel_core::wire::{ErrorCode, PROTOCOL_VERSION};

use crate::config::LimitsConfig;

/// A refused request: the code the client reads and the message sent with it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{code}: {message}")]
pub struct Refusal {
    /// The wire error code.
    pub code: ErrorCode,
    /// The message the response carries (cut to the wire's text field when encoded).
    pub message: String,
}

impl Refusal {
    /// A refusal with `code` and `message`.
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Refusal {
        Refusal { code, message: message.into() }
    }

    /// `bad_request` with `message`.
    pub fn bad_request(message: impl Into<String>) -> Refusal {
        Refusal::new(ErrorCode::BadRequest, message)
    }

    /// The client speaks another protocol version than this daemon (control, check and VLM
    /// requests alike).
    pub fn protocol_version(client: u32) -> Refusal {
        Refusal::new(
            ErrorCode::ProtocolVersion,
            format!("client speaks protocol {client}, sentineld {PROTOCOL_VERSION}"),
        )
    }

    /// The request's protocol version, refused unless it is this daemon's.
    pub fn check_protocol(client: u32) -> Result<(), Refusal> {
        if client == PROTOCOL_VERSION { Ok(()) } else { Err(Refusal::protocol_version(client)) }
    }

    /// `B`, `h`, `|A|` and `S` against the `[limits]` maxima (`limit_exceeded` naming the first
    /// one above its maximum), for a BEGIN and for every check alike.
    pub fn check_limits(limits: &LimitsConfig, b: usize, h: usize, a: usize, s: usize) -> Result<(), Refusal> {
        for (name, value, max) in [
            ("B", b, limits.max_batch),
            ("h", h, limits.max_horizon),
            ("|A|", a, limits.max_action_dim),
            ("S", s, limits.max_scalars),
        ] {
            if value > max {
                return Err(Refusal::new(
                    ErrorCode::LimitExceeded,
                    format!("{name} = {value} is above this daemon's maximum {max}"),
                ));
            }
        }
        Ok(())
    }

    /// The wire value of [`Refusal::code`].
    pub fn wire_code(&self) -> u32 {
        self.code.code()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn protocol_and_limit_refusals_say_what_was_wrong() {
        assert_eq!(Refusal::check_protocol(PROTOCOL_VERSION), Ok(()));
        let r = Refusal::check_protocol(PROTOCOL_VERSION + 1).unwrap_err();
        assert_eq!(r.wire_code(), sentinel_core::wire::error_code::PROTOCOL_VERSION);
        assert_eq!(r.message, format!("client speaks protocol {}, sentineld {PROTOCOL_VERSION}", PROTOCOL_VERSION + 1));
        let limits = crate::config::DaemonConfig::default().limits;
        assert_eq!(Refusal::check_limits(&limits, 2, 2, 1, 0), Ok(()));
        let r = Refusal::check_limits(&limits, 2, limits.max_horizon + 1, limits.max_action_dim + 1, 0).unwrap_err();
        assert_eq!(r.code, ErrorCode::LimitExceeded);
        assert_eq!(
            r.message,
            format!("h = {} is above this daemon's maximum {}", limits.max_horizon + 1, limits.max_horizon)
        );
        assert_eq!(r.to_string(), format!("limit_exceeded (8): {}", r.message));
    }
}
