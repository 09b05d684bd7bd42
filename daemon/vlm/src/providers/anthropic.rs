//! Anthropic Messages (`POST {base_url}/v1/messages`, `x-api-key`, `anthropic-version`).
//! Images go as base64 `image` blocks; `max_tokens` is required by the API.

use serde_json::{Value, json};

use super::{Auth, HttpCall, serialize};
use crate::config::ProviderConfig;
use crate::error::RequestError;
use crate::frames::EncodedImage;
use crate::request::{Part, Prompt};

pub(super) fn build_call(provider: &ProviderConfig, prompt: &Prompt) -> HttpCall {
    let content: Vec<Value> = prompt
        .parts
        .iter()
        .map(|part| match part {
            Part::Text(text) => json!({ "type": "text", "text": text }),
            Part::Image(image) => json!({
                "type": "image",
                "source": { "type": "base64", "media_type": EncodedImage::MEDIA_TYPE, "data": image.base64 },
            }),
        })
        .collect();
    let mut body = json!({
        "model": provider.model,
        "max_tokens": provider.max_tokens,
        "messages": [{ "role": "user", "content": content }],
    });
    if let Some(t) = provider.temperature {
        body["temperature"] = json!(t);
    }
    HttpCall {
        url: format!("{}/v1/messages", provider.base_url()),
        auth: Auth::Header("x-api-key"),
        headers: vec![("anthropic-version", provider.anthropic_version.clone())],
        body: serialize(&body),
    }
}

pub(super) fn answer_text(value: &Value) -> Result<String, RequestError> {
    let blocks = value["content"]
        .as_array()
        .ok_or_else(|| RequestError::Malformed("Messages response without a `content` array".into()))?;
    let text: Vec<&str> = blocks.iter().filter(|b| b["type"] == "text").filter_map(|b| b["text"].as_str()).collect();
    let text = text.join("");
    if text.trim().is_empty() {
        Err(RequestError::NoText(format!("stop_reason {}", value["stop_reason"])))
    } else {
        Ok(text)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn joins_text_blocks() {
        let v = json!({"id":"msg_1","type":"message","role":"assistant","content":[{"type":"text","text":"a "},{"type":"text","text":"b"}],"stop_reason":"end_turn"});
        assert_eq!(answer_text(&v).unwrap(), "a b");
        let empty = json!({"type":"message","content":[],"stop_reason":"refusal"});
        assert!(matches!(answer_text(&empty), Err(RequestError::NoText(m)) if m.contains("refusal")));
    }
}
