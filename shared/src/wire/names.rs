//! iceoryx2 service names, all under one prefix so test runs and deployments never collide.

/// Why a service-name prefix was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ServiceNameError {
    /// Empty, too long, or containing whitespace or control characters.
    #[error("service prefix {prefix:?} must be 1..=128 printable characters without whitespace")]
    BadPrefix {
        /// The refused prefix.
        prefix: String,
    },
}

/// The names of the daemon's services under a prefix (default `"sentinel"`).
///
/// | name | pattern | types |
/// |---|---|---|
/// | `<prefix>/control` | request-response | [`super::ControlRequest`] -> [`super::ControlResponse`] |
/// | `<prefix>/check` | request-response | `[f32]` + [`super::CheckHeader`] -> [`super::Verdict`] |
/// | `<prefix>/frames` | publish-subscribe | `[u8]` + [`super::FrameHeader`] |
/// | `<prefix>/vlm` | request-response | [`super::ControlRequest`] -> `[u8]` (JSON) |
/// | `<prefix>/daemon` | event | clients notify after each request or frame |
/// | `<prefix>/client/<node id hex>` | event | created by a client; the daemon notifies it after each response |
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    prefix: String,
}

/// The default prefix of a deployment.
pub const DEFAULT_PREFIX: &str = "sentinel";

impl Default for ServiceNames {
    fn default() -> Self {
        Self { prefix: DEFAULT_PREFIX.to_owned() }
    }
}

impl ServiceNames {
    /// Names under `prefix`.
    pub fn new(prefix: &str) -> Result<Self, ServiceNameError> {
        let ok = !prefix.is_empty()
            && prefix.len() <= 128
            && prefix.chars().all(|c| !c.is_whitespace() && !c.is_control())
            && !prefix.ends_with('/');
        if !ok {
            return Err(ServiceNameError::BadPrefix { prefix: prefix.to_owned() });
        }
        Ok(Self { prefix: prefix.to_owned() })
    }

    /// The prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// Request-response service for hello, begin, end and status.
    pub fn control(&self) -> String {
        format!("{}/control", self.prefix)
    }

    /// Request-response service for the per-query checks.
    pub fn check(&self) -> String {
        format!("{}/check", self.prefix)
    }

    /// Publish-subscribe service for camera frames.
    pub fn frames(&self) -> String {
        format!("{}/frames", self.prefix)
    }

    /// Event service the daemon listens on; clients notify it after sending.
    pub fn daemon_wake(&self) -> String {
        format!("{}/daemon", self.prefix)
    }

    /// Request-response service for the VLM monitor's answers of an episode
    /// ([`super::ControlRequest`] with [`super::op::VLM_ANSWERS`] -> `[u8]` of JSON, a
    /// [`crate::vlm::VlmReply`]).
    pub fn vlm(&self) -> String {
        format!("{}/vlm", self.prefix)
    }

    /// Event service a client creates and listens on; the daemon notifies it after responding.
    pub fn client_wake(&self, node_id: u128) -> String {
        format!("{}/client/{node_id:032x}", self.prefix)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_live_under_the_prefix() {
        let n = ServiceNames::new("t/123").unwrap();
        assert_eq!(n.control(), "t/123/control");
        assert_eq!(n.check(), "t/123/check");
        assert_eq!(n.frames(), "t/123/frames");
        assert_eq!(n.vlm(), "t/123/vlm");
        assert_eq!(n.daemon_wake(), "t/123/daemon");
        assert_eq!(n.client_wake(0xab), format!("t/123/client/{}ab", "0".repeat(30)));
        assert_eq!(ServiceNames::default().prefix(), "sentinel");
        for bad in ["", "a b", "x/", "tab\t"] {
            assert!(ServiceNames::new(bad).is_err(), "{bad:?}");
        }
    }
}
