//! A local stand-in for a hosted VLM (the one test double the project allows: a paid cloud
//! API), for benchmarks and end-to-end tests of the programs that embed the monitor (feature
//! `local-provider`). It speaks the OpenAI chat-completions format the `openai_compatible`
//! provider sends, checks each request (path, JSON body, base64 JPEG images), waits like a real
//! model would, and answers with a fixed chain-of-thought text, so the whole VLM path (frame
//! store, JPEG + base64, HTTP, parsing) runs for real.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

/// What the server saw.
#[derive(Debug, Default)]
pub struct ProviderCounters {
    /// Well-formed chat-completion requests received.
    pub received: AtomicU64,
    /// Of them, answered (an answer is sent `latency` after its request).
    pub answered: AtomicU64,
    /// Images in the requests received.
    pub images: AtomicU64,
    /// Requests that were not what the provider format says (answered with HTTP 400).
    pub rejected: AtomicU64,
}

/// The running server; stops accepting when dropped.
pub struct LocalVlmProvider {
    port: u16,
    stop: Arc<AtomicBool>,
    /// Its counters.
    pub counters: Arc<ProviderCounters>,
}

/// The model name the server expects in requests.
pub const LOCAL_MODEL: &str = "local-test-model";

/// An answer in the paper's chain-of-thought format that assesses the robot as progressing.
pub const ANSWER_OK: &str = "The pusher is behind the object and moving it towards the goal.\nOverall assessment: OK";
/// An answer that assesses the robot as failing.
pub const ANSWER_FAILURE: &str = "The object has not moved towards the goal.\nOverall assessment: FAILURE";

impl LocalVlmProvider {
    /// Listens on a free localhost port; each request is answered with `answer` after `latency`.
    pub fn start(latency: Duration, answer: &'static str) -> std::io::Result<Self> {
        let listener = TcpListener::bind("127.0.0.1:0")?;
        let port = listener.local_addr()?.port();
        let stop = Arc::new(AtomicBool::new(false));
        let counters = Arc::new(ProviderCounters::default());
        let (stop_flag, seen) = (stop.clone(), counters.clone());
        std::thread::Builder::new().name("local-vlm".into()).spawn(move || {
            for stream in listener.incoming() {
                if stop_flag.load(Ordering::Relaxed) {
                    break;
                }
                let Ok(stream) = stream else { continue };
                let seen = seen.clone();
                // One thread per connection: the daemon keeps a few open at once.
                let _ = std::thread::Builder::new().spawn(move || serve(stream, latency, answer, &seen));
            }
        })?;
        Ok(Self { port, stop, counters })
    }

    /// The `base_url` of the provider config.
    pub fn base_url(&self) -> String {
        format!("http://127.0.0.1:{}/v1", self.port)
    }

    /// The `[provider]` table of a VLM config that points at this server.
    pub fn provider_toml(&self) -> String {
        format!(
            "[provider]\nkind = \"openai_compatible\"\nbase_url = \"{}\"\nmodel = \"{LOCAL_MODEL}\"\n",
            self.base_url()
        )
    }
}

impl Drop for LocalVlmProvider {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Wake the accept loop so it sees the flag.
        let _ = TcpStream::connect(("127.0.0.1", self.port));
    }
}

/// Serves the requests of one keep-alive connection.
fn serve(stream: TcpStream, latency: Duration, answer: &str, seen: &ProviderCounters) {
    let Ok(write_half) = stream.try_clone() else { return };
    let mut reader = BufReader::new(stream);
    let mut out = write_half;
    loop {
        let request = match read_request(&mut reader) {
            Ok(Some(r)) => r,
            Ok(None) | Err(_) => return,
        };
        let (status, body) = match check_request(&request) {
            Ok(images) => {
                seen.received.fetch_add(1, Ordering::Relaxed);
                seen.images.fetch_add(images, Ordering::Relaxed);
                std::thread::sleep(latency);
                seen.answered.fetch_add(1, Ordering::Relaxed);
                let body = serde_json::json!({
                    "id": "chatcmpl-local",
                    "object": "chat.completion",
                    "model": LOCAL_MODEL,
                    "choices": [{"index": 0, "message": {"role": "assistant", "content": answer}, "finish_reason": "stop"}],
                });
                ("200 OK", body)
            }
            Err(problem) => {
                seen.rejected.fetch_add(1, Ordering::Relaxed);
                ("400 Bad Request", serde_json::json!({"error": {"message": problem, "type": "invalid_request_error"}}))
            }
        };
        let body = body.to_string();
        let head =
            format!("HTTP/1.1 {status}\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n", body.len());
        if out.write_all(head.as_bytes()).and_then(|()| out.write_all(body.as_bytes())).is_err() {
            return;
        }
    }
}

struct Request {
    line: String,
    body: Vec<u8>,
}

/// One HTTP/1.1 request with a `content-length` body; `None` at the end of the connection.
fn read_request(reader: &mut BufReader<TcpStream>) -> Result<Option<Request>, String> {
    let io = |e: std::io::Error| e.to_string();
    let mut line = String::new();
    if reader.read_line(&mut line).map_err(io)? == 0 {
        return Ok(None);
    }
    let mut length = 0usize;
    loop {
        let mut header = String::new();
        if reader.read_line(&mut header).map_err(io)? == 0 {
            return Err("connection closed inside the headers".into());
        }
        let header = header.trim_end();
        if header.is_empty() {
            break;
        }
        if let Some((name, value)) = header.split_once(':')
            && name.eq_ignore_ascii_case("content-length")
        {
            length = value.trim().parse().map_err(|_| format!("content-length {value:?}"))?;
        }
    }
    let mut body = vec![0; length];
    reader.read_exact(&mut body).map_err(io)?;
    Ok(Some(Request { line: line.trim_end().to_owned(), body }))
}

/// Checks a chat-completions request as the API would; returns the number of images.
fn check_request(request: &Request) -> Result<u64, String> {
    if request.line != "POST /v1/chat/completions HTTP/1.1" {
        return Err(format!("unexpected request line {:?}", request.line));
    }
    let body: serde_json::Value =
        serde_json::from_slice(&request.body).map_err(|e| format!("body is not JSON: {e}"))?;
    if body["model"] != LOCAL_MODEL {
        return Err(format!("model {}", body["model"]));
    }
    let messages = body["messages"].as_array().ok_or("no messages array")?;
    let mut images = 0;
    for message in messages {
        let Some(parts) = message["content"].as_array() else { continue };
        for part in parts {
            if part["type"] == "image_url" {
                let url = part["image_url"]["url"].as_str().ok_or("image_url without url")?;
                if !url.starts_with("data:image/jpeg;base64,") {
                    return Err("image is not a base64 JPEG data URL".into());
                }
                images += 1;
            }
        }
    }
    if images == 0 {
        return Err("no image in the request".into());
    }
    Ok(images)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn post(provider: &LocalVlmProvider, path: &str, body: &str) -> String {
        let mut s = TcpStream::connect(("127.0.0.1", provider.port)).unwrap();
        let head = format!("POST {path} HTTP/1.1\r\nhost: x\r\ncontent-length: {}\r\n\r\n", body.len());
        s.write_all(head.as_bytes()).unwrap();
        s.write_all(body.as_bytes()).unwrap();
        let mut reader = BufReader::new(s);
        let mut status = String::new();
        reader.read_line(&mut status).unwrap();
        let mut length = 0;
        loop {
            let mut h = String::new();
            reader.read_line(&mut h).unwrap();
            if h.trim().is_empty() {
                break;
            }
            if let Some(v) = h.to_ascii_lowercase().strip_prefix("content-length:") {
                length = v.trim().parse().unwrap();
            }
        }
        let mut body = vec![0; length];
        reader.read_exact(&mut body).unwrap();
        format!("{}{}", status.trim_end(), String::from_utf8(body).unwrap())
    }

    #[test]
    fn answers_well_formed_requests_and_rejects_the_rest() {
        let provider = LocalVlmProvider::start(Duration::ZERO, ANSWER_FAILURE).unwrap();
        let good = serde_json::json!({"model": LOCAL_MODEL, "messages": [{"role": "user", "content": [
            {"type": "text", "text": "is it progressing?"},
            {"type": "image_url", "image_url": {"url": "data:image/jpeg;base64,/9j/"}}]}]});
        let answer = post(&provider, "/v1/chat/completions", &good.to_string());
        assert!(answer.starts_with("HTTP/1.1 200 OK"), "{answer}");
        assert!(answer.contains("Overall assessment: FAILURE"), "{answer}");

        let no_image = serde_json::json!({"model": LOCAL_MODEL, "messages": [{"role": "user", "content": "hi"}]});
        assert!(post(&provider, "/v1/chat/completions", &no_image.to_string()).contains("no image"));
        assert!(post(&provider, "/v1/messages", &good.to_string()).starts_with("HTTP/1.1 400"));
        assert!(post(&provider, "/v1/chat/completions", "not json").contains("not JSON"));
        assert_eq!(provider.counters.received.load(Ordering::Relaxed), 1);
        assert_eq!(provider.counters.answered.load(Ordering::Relaxed), 1);
        assert_eq!(provider.counters.images.load(Ordering::Relaxed), 1);
        assert_eq!(provider.counters.rejected.load(Ordering::Relaxed), 3);
    }
}
