//! API keys: read from the environment variable the config names, and never shown.

use std::fmt;

/// An API key. `Debug` and `Display` print `<redacted>`; it has no `Serialize`, so it cannot
/// end up in a recording; [`ApiKey::redact`] scrubs it out of text that came back from a server.
#[derive(Clone, PartialEq, Eq)]
pub struct ApiKey(String);

impl ApiKey {
    /// Wraps a key (leading and trailing whitespace, e.g. a newline from a secrets file, is dropped).
    pub fn new(key: impl Into<String>) -> ApiKey {
        ApiKey(key.into().trim().to_owned())
    }

    /// Reads the key from environment variable `var`; `None` when unset or empty.
    pub fn from_env(var: &str) -> Option<ApiKey> {
        std::env::var(var).ok().map(ApiKey::new).filter(|key| !key.0.is_empty())
    }

    /// The key itself, for the one place that needs it: the request header or query.
    pub(crate) fn expose(&self) -> &str {
        &self.0
    }

    /// `text` with every occurrence of the key replaced by `<redacted>` (servers echo keys back in errors).
    pub fn redact(&self, text: &str) -> String {
        if self.0.is_empty() { text.to_owned() } else { text.replace(&self.0, "<redacted>") }
    }
}

impl fmt::Debug for ApiKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("ApiKey(<redacted>)")
    }
}

impl fmt::Display for ApiKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("<redacted>")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_is_never_printed() {
        let key = ApiKey::new("sk-very-secret\n");
        assert_eq!(format!("{key:?}"), "ApiKey(<redacted>)");
        assert_eq!(format!("{key}"), "<redacted>");
        assert_eq!(key.expose(), "sk-very-secret");
        assert_eq!(
            key.redact("Incorrect API key provided: sk-very-secret."),
            "Incorrect API key provided: <redacted>."
        );
    }
}
