//! OpenAI Chat Completions (`POST {base_url}/chat/completions`), also spoken by vLLM, SGLang,
//! Ollama, llama.cpp and most gateways. Images go as base64 JPEG `data:` URLs in `image_url` parts.

use serde_json::{Value, json};

use super::{Auth, HttpCall, serialize};
use crate::config::{MaxTokensField, ProviderConfig};
use crate::error::RequestError;
use crate::request::{Part, Prompt};

pub(super) fn build_call(provider: &ProviderConfig, prompt: &Prompt) -> HttpCall {
    let content: Vec<Value> = prompt
        .parts
        .iter()
        .map(|part| match part {
            Part::Text(text) => json!({ "type": "text", "text": text }),
            Part::Image(image) => {
                let mut image_url = json!({ "url": image.data_url() });
                if let Some(detail) = provider.detail {
                    image_url["detail"] = json!(detail);
                }
                json!({ "type": "image_url", "image_url": image_url })
            }
        })
        .collect();
    let mut body = json!({
        "model": provider.model,
        "messages": [{ "role": "user", "content": content }],
        "n": 1,
        "stream": false,
    });
    if let Some(t) = provider.temperature {
        body["temperature"] = json!(t);
    }
    let field = match provider.max_tokens_field {
        MaxTokensField::MaxTokens => "max_tokens",
        MaxTokensField::MaxCompletionTokens => "max_completion_tokens",
    };
    body[field] = json!(provider.max_tokens);
    HttpCall {
        url: format!("{}/chat/completions", provider.base_url()),
        auth: Auth::Bearer,
        headers: Vec::new(),
        body: serialize(&body),
    }
}

pub(super) fn answer_text(value: &Value) -> Result<String, RequestError> {
    let choice = value["choices"]
        .get(0)
        .ok_or_else(|| RequestError::Malformed("Chat Completions response without `choices[0]`".into()))?;
    let message = &choice["message"];
    if !message.is_object() {
        return Err(RequestError::Malformed("Chat Completions response without `choices[0].message`".into()));
    }
    match &message["content"] {
        Value::String(text) if !text.trim().is_empty() => Ok(text.clone()),
        // Some servers return content as a list of parts.
        Value::Array(parts) => {
            let text: String = parts.iter().filter_map(|p| p["text"].as_str()).collect::<Vec<_>>().join("");
            if text.trim().is_empty() { Err(RequestError::NoText("empty `content` parts".into())) } else { Ok(text) }
        }
        _ => {
            let why = message["refusal"]
                .as_str()
                .map(|r| format!("refusal: {r}"))
                .unwrap_or_else(|| format!("finish_reason {}", choice["finish_reason"]));
            Err(RequestError::NoText(why))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_content_and_refusals() {
        let ok = json!({"choices":[{"index":0,"message":{"role":"assistant","content":"Overall assessment: ok"},"finish_reason":"stop"}]});
        assert_eq!(answer_text(&ok).unwrap(), "Overall assessment: ok");
        let refusal = json!({"choices":[{"index":0,"message":{"role":"assistant","content":null,"refusal":"I can't"},"finish_reason":"stop"}]});
        assert!(matches!(answer_text(&refusal), Err(RequestError::NoText(m)) if m.contains("I can't")));
        assert!(matches!(answer_text(&json!({"choices":[]})), Err(RequestError::Malformed(_))));
    }
}
