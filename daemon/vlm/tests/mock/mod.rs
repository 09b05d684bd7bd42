//! A local HTTP server that speaks and checks each provider's API, for tests only (the paid cloud
//! APIs are the one thing tests may stand in for). It checks each request the way the provider
//! does (path, auth, required fields, model, sampling settings, every image decodes as a JPEG of
//! the expected size with red left and blue right) and answers in the provider's response format.

// Each test binary uses a different part of this module.
#![allow(dead_code)]

use std::convert::Infallible;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use base64::Engine as _;
use http_body_util::{BodyExt, Full};
use hyper::body::{Bytes, Incoming};
use hyper::server::conn::http1;
use hyper::service::service_fn;
use hyper::{HeaderMap, Request, Response};
use hyper_util::rt::TokioIo;
use sentinel_vlm::Frame;
use serde_json::{Value, json};

/// Which API the server speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Api {
    OpenAi,
    Anthropic,
    Gemini,
}

/// What a request must look like.
#[derive(Debug, Clone)]
pub struct Expect {
    pub api: Api,
    pub model: String,
    /// The key the server accepts; `None`: no auth header may be sent (a keyless local server).
    pub key: Option<String>,
    /// `None`: the request must carry no temperature field.
    pub temperature: Option<f64>,
    pub max_tokens: u64,
    /// (height, width) of every image.
    pub image_size: (usize, usize),
    /// OpenAI `detail` required on every image.
    pub detail: Option<String>,
    /// Gemini: key in the `key` query parameter rather than the header.
    pub gemini_key_in_query: bool,
}

impl Expect {
    pub fn new(api: Api, model: &str, key: Option<&str>) -> Expect {
        Expect {
            api,
            model: model.to_owned(),
            key: key.map(str::to_owned),
            temperature: Some(0.0),
            max_tokens: 1000,
            image_size: (FRAME_H, FRAME_W),
            detail: None,
            gemini_key_in_query: false,
        }
    }
}

/// One request as the server saw it, after its checks passed.
#[derive(Debug, Clone)]
pub struct Seen {
    pub index: usize,
    pub path: String,
    pub headers: HeaderMap,
    pub body: Value,
    /// The prompt texts of the message, in order.
    pub texts: Vec<String>,
    /// The number of images attached.
    pub images: usize,
    pub at: Instant,
}

/// How to answer.
#[derive(Debug, Clone)]
pub enum Reply {
    /// The provider's success format with this answer text.
    Answer(String),
    /// The provider's error format, with a status and optional Retry-After.
    Error { status: u16, message: String, retry_after: Option<String> },
    /// A raw body with a status.
    Raw(u16, String),
    /// Never answer.
    Hang,
    /// Wait, then answer.
    Delayed(Duration, Box<Reply>),
}

type Behavior = dyn Fn(&Seen) -> Reply + Send + Sync;

pub struct State {
    expect: Expect,
    behavior: Box<Behavior>,
    count: AtomicUsize,
    in_flight: AtomicUsize,
    pub max_in_flight: AtomicUsize,
    pub seen: Mutex<Vec<Seen>>,
    pub problems: Mutex<Vec<String>>,
}

pub struct MockServer {
    pub addr: SocketAddr,
    pub state: Arc<State>,
    runtime: Option<tokio::runtime::Runtime>,
}

impl Drop for MockServer {
    fn drop(&mut self) {
        if let Some(runtime) = self.runtime.take() {
            runtime.shutdown_background();
        }
    }
}

impl MockServer {
    /// Starts a server on 127.0.0.1 (a free port) on its own runtime thread.
    pub fn start(expect: Expect, behavior: impl Fn(&Seen) -> Reply + Send + Sync + 'static) -> MockServer {
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
        let listener = runtime.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).unwrap();
        let addr = listener.local_addr().unwrap();
        let state = Arc::new(State {
            expect,
            behavior: Box::new(behavior),
            count: AtomicUsize::new(0),
            in_flight: AtomicUsize::new(0),
            max_in_flight: AtomicUsize::new(0),
            seen: Mutex::new(Vec::new()),
            problems: Mutex::new(Vec::new()),
        });
        let accept_state = state.clone();
        runtime.spawn(async move {
            loop {
                let Ok((stream, _)) = listener.accept().await else { continue };
                let state = accept_state.clone();
                tokio::spawn(async move {
                    let service = service_fn(move |req| handle(state.clone(), req));
                    let _ = http1::Builder::new().serve_connection(TokioIo::new(stream), service).await;
                });
            }
        });
        MockServer { addr, state, runtime: Some(runtime) }
    }

    /// `http://127.0.0.1:PORT` plus `suffix`.
    pub fn url(&self, suffix: &str) -> String {
        format!("http://{}{suffix}", self.addr)
    }

    /// Requests received (checked or not).
    pub fn count(&self) -> usize {
        self.state.count.load(Ordering::SeqCst)
    }

    pub fn seen(&self) -> Vec<Seen> {
        self.state.seen.lock().unwrap().clone()
    }

    /// Panics with every check that failed.
    pub fn assert_no_problems(&self) {
        let problems = self.state.problems.lock().unwrap();
        assert!(problems.is_empty(), "requests the provider would refuse: {problems:#?}");
    }
}

struct InFlight<'a>(&'a AtomicUsize);
impl Drop for InFlight<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

async fn handle(state: Arc<State>, req: Request<Incoming>) -> Result<Response<Full<Bytes>>, Infallible> {
    let index = state.count.fetch_add(1, Ordering::SeqCst);
    let now = state.in_flight.fetch_add(1, Ordering::SeqCst) + 1;
    state.max_in_flight.fetch_max(now, Ordering::SeqCst);
    let _guard = InFlight(&state.in_flight);
    let (parts, body) = req.into_parts();
    let body = body.collect().await.map(|c| c.to_bytes()).unwrap_or_default();
    let path = parts.uri.path().to_owned();
    let query = parts.uri.query().unwrap_or("").to_owned();
    let checked = check(&state.expect, parts.method.as_str(), &path, &query, &parts.headers, &body);
    let (texts, images, value) = match checked {
        Ok(ok) => ok,
        Err((status, problem)) => {
            state.problems.lock().unwrap().push(format!("request {index}: {problem}"));
            return Ok(error_response(state.expect.api, status, &problem, None));
        }
    };
    let seen = Seen { index, path, headers: parts.headers, body: value, texts, images, at: Instant::now() };
    state.seen.lock().unwrap().push(seen.clone());
    let mut reply = (state.behavior)(&seen);
    loop {
        match reply {
            Reply::Delayed(wait, then) => {
                tokio::time::sleep(wait).await;
                reply = *then;
            }
            Reply::Hang => std::future::pending::<()>().await,
            Reply::Answer(text) => return Ok(answer_response(&state.expect, &text)),
            Reply::Error { status, message, retry_after } => {
                return Ok(error_response(state.expect.api, status, &message, retry_after.as_deref()));
            }
            Reply::Raw(status, body) => {
                return Ok(Response::builder().status(status).body(Full::new(Bytes::from(body))).unwrap());
            }
        }
    }
}

fn json_response(status: u16, body: Value, retry_after: Option<&str>) -> Response<Full<Bytes>> {
    let mut builder = Response::builder().status(status).header("content-type", "application/json");
    if let Some(after) = retry_after {
        builder = builder.header("retry-after", after);
    }
    builder.body(Full::new(Bytes::from(body.to_string()))).unwrap()
}

fn answer_response(expect: &Expect, text: &str) -> Response<Full<Bytes>> {
    let body = match expect.api {
        Api::OpenAi => json!({
            "id": "chatcmpl-test", "object": "chat.completion", "created": 1_700_000_000, "model": expect.model,
            "choices": [{ "index": 0, "message": { "role": "assistant", "content": text, "refusal": null },
                          "logprobs": null, "finish_reason": "stop" }],
            "usage": { "prompt_tokens": 1000, "completion_tokens": 200, "total_tokens": 1200 },
        }),
        Api::Anthropic => json!({
            "id": "msg_test", "type": "message", "role": "assistant", "model": expect.model,
            "content": [{ "type": "text", "text": text }],
            "stop_reason": "end_turn", "stop_sequence": null,
            "usage": { "input_tokens": 1000, "output_tokens": 200 },
        }),
        Api::Gemini => json!({
            "candidates": [{ "content": { "role": "model", "parts": [{ "text": text }] },
                             "finishReason": "STOP", "index": 0 }],
            "usageMetadata": { "promptTokenCount": 1000, "candidatesTokenCount": 200, "totalTokenCount": 1200 },
            "modelVersion": expect.model,
        }),
    };
    json_response(200, body, None)
}

fn error_response(api: Api, status: u16, message: &str, retry_after: Option<&str>) -> Response<Full<Bytes>> {
    let body = match api {
        Api::OpenAi => {
            json!({ "error": { "message": message, "type": "invalid_request_error", "param": null, "code": null } })
        }
        Api::Anthropic => {
            let kind = match status {
                401 => "authentication_error",
                429 => "rate_limit_error",
                529 => "overloaded_error",
                s if s >= 500 => "api_error",
                _ => "invalid_request_error",
            };
            json!({ "type": "error", "error": { "type": kind, "message": message } })
        }
        Api::Gemini => {
            let kind = match status {
                400 => "INVALID_ARGUMENT",
                401 | 403 => "PERMISSION_DENIED",
                429 => "RESOURCE_EXHAUSTED",
                503 => "UNAVAILABLE",
                _ => "INTERNAL",
            };
            json!({ "error": { "code": status, "message": message, "status": kind } })
        }
    };
    json_response(status, body, retry_after)
}

type Checked = (Vec<String>, usize, Value);

/// The provider's view of a request: `Err((status, why))` when it would refuse it.
fn check(
    expect: &Expect,
    method: &str,
    path: &str,
    query: &str,
    headers: &HeaderMap,
    body: &[u8],
) -> Result<Checked, (u16, String)> {
    let bad = |why: String| (400u16, why);
    if method != "POST" {
        return Err((405, format!("method {method}")));
    }
    let want_path = match expect.api {
        Api::OpenAi => "/v1/chat/completions".to_owned(),
        Api::Anthropic => "/v1/messages".to_owned(),
        Api::Gemini => format!("/v1beta/models/{}:generateContent", expect.model),
    };
    if path != want_path {
        return Err((404, format!("path {path}, want {want_path}")));
    }
    let header = |name: &str| headers.get(name).and_then(|v| v.to_str().ok()).map(str::to_owned);
    if !header("content-type").is_some_and(|c| c.starts_with("application/json")) {
        return Err(bad(format!("content-type {:?}", header("content-type"))));
    }
    // Authentication, exactly where each API takes it.
    let presented = match expect.api {
        Api::OpenAi => header("authorization").map(|a| a.strip_prefix("Bearer ").map(str::to_owned).unwrap_or(a)),
        Api::Anthropic => header("x-api-key"),
        Api::Gemini if expect.gemini_key_in_query => {
            query.split('&').find_map(|kv| kv.strip_prefix("key=")).map(str::to_owned)
        }
        Api::Gemini => header("x-goog-api-key"),
    };
    if presented != expect.key {
        return Err((401, format!("auth {:?}", presented.map(|_| "<wrong key>"))));
    }
    if expect.api == Api::Anthropic && header("anthropic-version").as_deref() != Some("2023-06-01") {
        return Err(bad(format!("anthropic-version {:?}", header("anthropic-version"))));
    }
    let value: Value = serde_json::from_slice(body).map_err(|e| bad(format!("body is not JSON: {e}")))?;
    let number = |v: &Value, what: &str| v.as_f64().ok_or_else(|| bad(format!("`{what}` missing or not a number")));
    let optional = |v: &Value, what: &str| match v {
        Value::Null => Ok(None),
        v => number(v, what).map(Some),
    };
    let (content, temperature, max_tokens) = match expect.api {
        Api::OpenAi => {
            if value["model"] != expect.model.as_str() {
                return Err(bad(format!("model {}", value["model"])));
            }
            (
                user_content(&value["messages"])?,
                optional(&value["temperature"], "temperature")?,
                number(&value["max_tokens"], "max_tokens")?,
            )
        }
        Api::Anthropic => {
            if value["model"] != expect.model.as_str() {
                return Err(bad(format!("model {}", value["model"])));
            }
            if !value["max_tokens"].is_u64() {
                return Err(bad("max_tokens: Field required".into()));
            }
            (
                user_content(&value["messages"])?,
                optional(&value["temperature"], "temperature")?,
                number(&value["max_tokens"], "max_tokens")?,
            )
        }
        Api::Gemini => {
            let contents = value["contents"].as_array().ok_or_else(|| bad("`contents` missing".into()))?;
            if contents.len() != 1 || contents[0]["role"] != "user" {
                return Err(bad("want one user turn".into()));
            }
            let parts = contents[0]["parts"].as_array().ok_or_else(|| bad("`parts` missing".into()))?.clone();
            let config = &value["generationConfig"];
            (
                parts,
                optional(&config["temperature"], "temperature")?,
                number(&config["maxOutputTokens"], "maxOutputTokens")?,
            )
        }
    };
    if temperature != expect.temperature {
        return Err(bad(format!("temperature {temperature:?}")));
    }
    if max_tokens != expect.max_tokens as f64 {
        return Err(bad(format!("max tokens {max_tokens}")));
    }
    let mut texts = Vec::new();
    let mut images = 0;
    for part in &content {
        let jpeg_base64 = match expect.api {
            Api::OpenAi => match part["type"].as_str() {
                Some("text") => {
                    texts.push(part["text"].as_str().ok_or_else(|| bad("text part without text".into()))?.to_owned());
                    continue;
                }
                Some("image_url") => {
                    let url = part["image_url"]["url"].as_str().ok_or_else(|| bad("image_url without url".into()))?;
                    if let Some(detail) = &expect.detail
                        && part["image_url"]["detail"] != detail.as_str()
                    {
                        return Err(bad(format!("detail {}", part["image_url"]["detail"])));
                    }
                    url.strip_prefix("data:image/jpeg;base64,")
                        .ok_or_else(|| bad("image url is not a base64 JPEG data URL".into()))?
                        .to_owned()
                }
                other => return Err(bad(format!("content part type {other:?}"))),
            },
            Api::Anthropic => match part["type"].as_str() {
                Some("text") => {
                    texts.push(part["text"].as_str().ok_or_else(|| bad("text block without text".into()))?.to_owned());
                    continue;
                }
                Some("image") => {
                    let source = &part["source"];
                    if source["type"] != "base64" || source["media_type"] != "image/jpeg" {
                        return Err(bad(format!("image source {source}")));
                    }
                    source["data"].as_str().ok_or_else(|| bad("image without data".into()))?.to_owned()
                }
                other => return Err(bad(format!("content block type {other:?}"))),
            },
            Api::Gemini => {
                if let Some(text) = part["text"].as_str() {
                    texts.push(text.to_owned());
                    continue;
                }
                let inline = &part["inline_data"];
                if inline["mime_type"] != "image/jpeg" {
                    return Err(bad(format!("part {part}")));
                }
                inline["data"].as_str().ok_or_else(|| bad("inline_data without data".into()))?.to_owned()
            }
        };
        check_image(&jpeg_base64, expect.image_size).map_err(|why| bad(format!("image {images}: {why}")))?;
        images += 1;
    }
    // Anthropic Messages: "a maximum of 100 images per request".
    if expect.api == Api::Anthropic && images > 100 {
        return Err(bad(format!("{images} images: at most 100 images per request")));
    }
    if texts.is_empty() || !texts[0].contains("Overall assessment: {CHOICE: [ok, failure]}") {
        return Err(bad("the first part is not the prompt".into()));
    }
    Ok((texts, images, value))
}

/// The content of the single user message of Chat Completions / Messages.
fn user_content(messages: &Value) -> Result<Vec<Value>, (u16, String)> {
    let messages = messages.as_array().ok_or((400, "`messages` missing".to_owned()))?;
    if messages.len() != 1 || messages[0]["role"] != "user" {
        return Err((400, "want one user message".into()));
    }
    messages[0]["content"].as_array().cloned().ok_or((400, "content is not a list of parts".into()))
}

/// The base64 decodes to a JPEG of `size` whose left half is red and right half blue.
fn check_image(data: &str, size: (usize, usize)) -> Result<(), String> {
    let bytes = base64::engine::general_purpose::STANDARD.decode(data).map_err(|e| format!("base64: {e}"))?;
    let mut decoder = jpeg_decoder::Decoder::new(&bytes[..]);
    let pixels = decoder.decode().map_err(|e| format!("not a JPEG: {e}"))?;
    let info = decoder.info().ok_or("no JPEG header")?;
    if info.pixel_format != jpeg_decoder::PixelFormat::RGB24 {
        return Err(format!("pixel format {:?}", info.pixel_format));
    }
    let (h, w) = (info.height as usize, info.width as usize);
    if (h, w) != size {
        return Err(format!("{h}x{w}, want {}x{}", size.0, size.1));
    }
    let at = |row: usize, col: usize| {
        let i = (row * w + col) * 3;
        (pixels[i], pixels[i + 1], pixels[i + 2])
    };
    let (r, g, b) = at(h / 2, w / 4);
    if !(r > 200 && g < 60 && b < 60) {
        return Err(format!("left half is ({r}, {g}, {b}), want red (red and blue swapped?)"));
    }
    let (r, g, b) = at(h / 2, 3 * w / 4);
    if !(b > 200 && r < 60 && g < 60) {
        return Err(format!("right half is ({r}, {g}, {b}), want blue"));
    }
    Ok(())
}

pub const FRAME_H: usize = 48;
pub const FRAME_W: usize = 64;

/// A FRAME_H x FRAME_W RGB frame: pure red on the left half, pure blue on the right.
pub fn red_blue_frame() -> Frame {
    let mut pixels = vec![0u8; FRAME_H * FRAME_W * 3];
    for row in 0..FRAME_H {
        for col in 0..FRAME_W {
            let i = (row * FRAME_W + col) * 3;
            if col < FRAME_W / 2 {
                pixels[i] = 255;
            } else {
                pixels[i + 2] = 255;
            }
        }
    }
    Frame::new(FRAME_H, FRAME_W, pixels).unwrap()
}

/// A Video QA style answer ending in the given assessment line.
pub fn answer(assessment_line: &str) -> String {
    format!(
        "[start of output]\nQuestions: Where is the block?\nAnswers: Near the target.\n\
         Analysis: 12 out of 30 seconds have passed.\n{assessment_line}\n[end of output]"
    )
}

/// Polls `done` every 10 ms until it holds; panics after `limit` (a generous bound, not a timing check).
pub fn wait_for(what: &str, limit: Duration, mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        assert!(start.elapsed() < limit, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}
