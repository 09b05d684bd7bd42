//! Google Gemini `generateContent` (`POST {base_url}/v1beta/models/{model}:generateContent`).
//! Images go as `inline_data` parts (every image is attached: the paper's reference code forgot to).

use serde_json::{Value, json};

use super::{Auth, HttpCall, serialize};
use crate::config::{GeminiKeyIn, ProviderConfig};
use crate::error::RequestError;
use crate::frames::EncodedImage;
use crate::request::{Part, Prompt};

pub(super) fn build_call(provider: &ProviderConfig, prompt: &Prompt) -> HttpCall {
    let parts: Vec<Value> = prompt
        .parts
        .iter()
        .map(|part| match part {
            Part::Text(text) => json!({ "text": text }),
            Part::Image(image) => json!({
                "inline_data": { "mime_type": EncodedImage::MEDIA_TYPE, "data": image.base64 },
            }),
        })
        .collect();
    let mut body = json!({
        "contents": [{ "role": "user", "parts": parts }],
        "generationConfig": { "maxOutputTokens": provider.max_tokens },
    });
    if let Some(t) = provider.temperature {
        body["generationConfig"]["temperature"] = json!(t);
    }
    // Model names may be given as "models/gemini-..." (as the API lists them) or bare.
    let model = provider.model.trim_start_matches("models/");
    HttpCall {
        url: format!("{}/v1beta/models/{model}:generateContent", provider.base_url()),
        auth: match provider.gemini_key_in {
            GeminiKeyIn::Header => Auth::Header("x-goog-api-key"),
            GeminiKeyIn::Query => Auth::Query("key"),
        },
        headers: Vec::new(),
        body: serialize(&body),
    }
}

pub(super) fn answer_text(value: &Value) -> Result<String, RequestError> {
    let Some(candidate) = value["candidates"].get(0) else {
        if let Some(reason) = value["promptFeedback"]["blockReason"].as_str() {
            return Err(RequestError::NoText(format!("prompt blocked: {reason}")));
        }
        return Err(RequestError::Malformed("generateContent response without `candidates[0]`".into()));
    };
    let parts = candidate["content"]["parts"].as_array();
    let text: String = parts
        .map(|parts| parts.iter().filter(|p| p["thought"] != true).filter_map(|p| p["text"].as_str()).collect())
        .unwrap_or_default();
    if text.trim().is_empty() {
        Err(RequestError::NoText(format!("finishReason {}", candidate["finishReason"])))
    } else {
        Ok(text)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_candidate_text_and_blocks() {
        let v = json!({"candidates":[{"content":{"role":"model","parts":[{"text":"Overall "},{"text":"assessment: ok"}]},"finishReason":"STOP"}]});
        assert_eq!(answer_text(&v).unwrap(), "Overall assessment: ok");
        let blocked = json!({"promptFeedback":{"blockReason":"SAFETY"}});
        assert!(matches!(answer_text(&blocked), Err(RequestError::NoText(m)) if m.contains("SAFETY")));
        let safety = json!({"candidates":[{"finishReason":"SAFETY"}]});
        assert!(matches!(answer_text(&safety), Err(RequestError::NoText(_))));
    }
}
