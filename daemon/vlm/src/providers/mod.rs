//! The providers' HTTP APIs: building the request body of a [`Prompt`] and reading the answer text
//! (or the error message) out of the response, each in its own API's format.

mod anthropic;
mod gemini;
mod openai;

use serde_json::Value;

use crate::config::{ProviderConfig, ProviderKind};
use crate::error::RequestError;
use crate::request::Prompt;

/// How the key is attached (the transport applies it; requests never hold it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Auth {
    /// `Authorization: Bearer KEY`.
    Bearer,
    /// A header of its own (`x-api-key`, `x-goog-api-key`).
    Header(&'static str),
    /// A query parameter (`key`).
    Query(&'static str),
}

/// One HTTP call, ready to send.
#[derive(Debug, Clone)]
pub struct HttpCall {
    /// The full URL.
    pub url: String,
    /// How the key goes with it.
    pub auth: Auth,
    /// Further headers (besides `content-type: application/json`).
    pub headers: Vec<(&'static str, String)>,
    /// The JSON body.
    pub body: Vec<u8>,
}

/// The call asking `provider`'s model `prompt`.
pub fn build_call(provider: &ProviderConfig, prompt: &Prompt) -> HttpCall {
    match provider.kind {
        ProviderKind::Openai | ProviderKind::OpenaiCompatible => openai::build_call(provider, prompt),
        ProviderKind::Anthropic => anthropic::build_call(provider, prompt),
        ProviderKind::Gemini => gemini::build_call(provider, prompt),
    }
}

/// The answer text of a 2xx response body.
pub fn answer_text(kind: ProviderKind, body: &[u8]) -> Result<String, RequestError> {
    let value: Value = serde_json::from_slice(body)
        .map_err(|e| RequestError::Malformed(format!("not JSON ({e}): {}", body_start(body))))?;
    match kind {
        ProviderKind::Openai | ProviderKind::OpenaiCompatible => openai::answer_text(&value),
        ProviderKind::Anthropic => anthropic::answer_text(&value),
        ProviderKind::Gemini => gemini::answer_text(&value),
    }
}

/// The error message of a non-2xx response body: all three APIs put it at `error.message`
/// (Anthropic adds `error.type`, Gemini `error.status`); otherwise the body's start.
pub fn error_message(body: &[u8]) -> String {
    if let Ok(value) = serde_json::from_slice::<Value>(body) {
        let error = &value["error"];
        if let Some(message) = error["message"].as_str() {
            let kind = error["type"].as_str().or(error["status"].as_str());
            return match kind {
                Some(kind) => format!("{kind}: {message}"),
                None => message.to_owned(),
            };
        }
        if let Some(message) = error.as_str().or(value["message"].as_str()) {
            return message.to_owned();
        }
    }
    body_start(body)
}

/// The first 200 characters of a body, for messages.
fn body_start(body: &[u8]) -> String {
    let text = String::from_utf8_lossy(body);
    let mut out: String = text.chars().take(200).collect();
    if text.chars().count() > 200 {
        out.push_str("...");
    }
    if out.is_empty() { "<empty body>".to_owned() } else { out }
}

fn serialize(value: &Value) -> Vec<u8> {
    // A Value of strings and numbers always serializes.
    serde_json::to_vec(value).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_messages_of_each_api() {
        let openai = br#"{"error":{"message":"Rate limit reached","type":"requests","code":"rate_limit_exceeded"}}"#;
        assert_eq!(error_message(openai), "requests: Rate limit reached");
        let anthropic = br#"{"type":"error","error":{"type":"overloaded_error","message":"Overloaded"}}"#;
        assert_eq!(error_message(anthropic), "overloaded_error: Overloaded");
        let gemini = br#"{"error":{"code":400,"message":"API key not valid.","status":"INVALID_ARGUMENT"}}"#;
        assert_eq!(error_message(gemini), "INVALID_ARGUMENT: API key not valid.");
        assert_eq!(error_message(b"<html>Bad Gateway</html>"), "<html>Bad Gateway</html>");
        assert_eq!(error_message(b""), "<empty body>");
    }

    #[test]
    fn malformed_bodies_are_typed() {
        for kind in [ProviderKind::Openai, ProviderKind::Anthropic, ProviderKind::Gemini] {
            assert!(matches!(answer_text(kind, b"{not json"), Err(RequestError::Malformed(_))));
            assert!(matches!(answer_text(kind, b"{\"unexpected\": 1}"), Err(RequestError::Malformed(_))));
        }
    }
}
