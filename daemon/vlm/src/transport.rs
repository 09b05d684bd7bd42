//! Sending a prompt: the global limits (concurrency, requests per minute), per-attempt timeouts,
//! retries with exponential back-off and jitter, and `Retry-After` on 429/503.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::{Mutex, Semaphore, SemaphorePermit};

use crate::config::{Limits, ProviderConfig, RetryConfig};
use crate::error::{RequestError, VlmError};
use crate::providers::{self, Auth};
use crate::request::Prompt;
use crate::secret::ApiKey;

/// The limits shared by every episode of a monitor.
#[derive(Debug)]
pub struct GlobalLimits {
    in_flight: Semaphore,
    per_minute: u32,
    started: Mutex<VecDeque<Instant>>,
}

const RATE_WINDOW: Duration = Duration::from_secs(60);

impl GlobalLimits {
    /// Limits of `limits`.
    pub fn new(limits: &Limits) -> GlobalLimits {
        GlobalLimits {
            in_flight: Semaphore::new(limits.max_concurrent),
            per_minute: limits.requests_per_minute,
            started: Mutex::new(VecDeque::with_capacity(limits.requests_per_minute as usize)),
        }
    }

    /// Waits for a free slot and for the rate window; the permit is held while the request is in flight.
    async fn acquire(&self) -> SemaphorePermit<'_> {
        // The semaphore is never closed.
        let permit = self.in_flight.acquire().await.expect("limits semaphore is never closed");
        loop {
            let wait_until = {
                let mut started = self.started.lock().await;
                let now = Instant::now();
                while started.front().is_some_and(|t| now.duration_since(*t) >= RATE_WINDOW) {
                    started.pop_front();
                }
                if started.len() < self.per_minute as usize {
                    started.push_back(now);
                    return permit;
                }
                started[0] + RATE_WINDOW
            };
            tokio::time::sleep_until(wait_until.into()).await;
        }
    }
}

/// The model's answer to one prompt.
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    /// The answer text (the chain of thought and the assessment).
    pub text: String,
    /// Attempts made (1: no retry).
    pub attempts: u32,
}

/// A prompt that got no answer after every attempt.
#[derive(Debug, Clone, PartialEq)]
pub struct GaveUp {
    /// The last attempt's error.
    pub error: RequestError,
    /// Attempts made.
    pub attempts: u32,
}

/// Sends prompts to one provider.
#[derive(Debug)]
pub struct Transport {
    client: reqwest::Client,
    provider: ProviderConfig,
    retry: RetryConfig,
    key: Option<ApiKey>,
    limits: Arc<GlobalLimits>,
}

impl Transport {
    /// A transport for `provider`; `key` is required unless the provider is `openai_compatible`.
    pub fn new(
        provider: ProviderConfig,
        retry: RetryConfig,
        key: Option<ApiKey>,
        limits: Arc<GlobalLimits>,
    ) -> Result<Transport, VlmError> {
        let client = reqwest::Client::builder()
            .timeout(retry.timeout())
            .connect_timeout(retry.timeout().min(Duration::from_secs(10)))
            .user_agent(concat!("sentinel-vlm/", env!("CARGO_PKG_VERSION")))
            .build()
            .map_err(|e| VlmError::HttpClient(e.without_url().to_string()))?;
        Ok(Transport { client, provider, retry, key, limits })
    }

    /// The provider settings.
    pub fn provider(&self) -> &ProviderConfig {
        &self.provider
    }

    /// Asks `prompt`, retrying as configured; gives up after `retry.retries` retries.
    pub async fn ask(&self, prompt: &Prompt) -> Result<Reply, GaveUp> {
        let call = providers::build_call(&self.provider, prompt);
        let mut attempt = 0u32;
        loop {
            attempt += 1;
            let result = {
                let _permit = self.limits.acquire().await;
                // reqwest's own timeout covers the body too; this one also covers a stalled body stream.
                match tokio::time::timeout(self.retry.timeout(), self.send_once(&call)).await {
                    Ok(result) => result,
                    Err(_) => Err(RequestError::Timeout(self.retry.timeout())),
                }
            };
            let error = match result {
                Ok(text) => return Ok(Reply { text, attempts: attempt }),
                Err(error) => error,
            };
            if !error.is_retryable() || attempt > self.retry.retries {
                return Err(GaveUp { error, attempts: attempt });
            }
            let wait = match retry_after_of(&error) {
                Some(after) if after.as_secs_f64() > self.retry.retry_after_max_s => {
                    return Err(GaveUp { error, attempts: attempt });
                }
                Some(after) => after,
                None => self.backoff(attempt),
            };
            tracing::debug!(attempt, ?wait, %error, "VLM request failed; retrying");
            tokio::time::sleep(wait).await;
        }
    }

    /// The wait after failed attempt `attempt` (1-based): initial * 2^(attempt-1), capped, times a jitter in [0.5, 1].
    fn backoff(&self, attempt: u32) -> Duration {
        let base = self.retry.backoff_initial_s * 2f64.powi(attempt.saturating_sub(1).min(30) as i32);
        let capped = base.min(self.retry.backoff_max_s);
        Duration::from_secs_f64(capped * rand::random_range(0.5..=1.0))
    }

    async fn send_once(&self, call: &providers::HttpCall) -> Result<String, RequestError> {
        let mut request = self.client.post(&call.url).header("content-type", "application/json");
        for (name, value) in &call.headers {
            request = request.header(*name, value);
        }
        if let Some(key) = &self.key {
            request = match call.auth {
                Auth::Bearer => request.bearer_auth(key.expose()),
                Auth::Header(name) => request.header(name, key.expose()),
                Auth::Query(name) => request.query(&[(name, key.expose())]),
            };
        }
        let response = request.body(call.body.clone()).send().await.map_err(|e| self.transport_error(e))?;
        let status = response.status();
        let retry_after = response
            .headers()
            .get(reqwest::header::RETRY_AFTER)
            .and_then(|v| v.to_str().ok())
            .and_then(parse_retry_after);
        let body = response.bytes().await.map_err(|e| self.transport_error(e))?;
        if status.is_success() {
            // A server may echo the key in its answer too: nothing it sends is kept unredacted.
            providers::answer_text(self.provider.kind, &body)
                .map(|text| self.redact_text(&text))
                .map_err(|e| self.redact(e))
        } else {
            let message = self.redact_text(&providers::error_message(&body));
            // Retry-After is only a promise on 429 and 503.
            let retry_after = retry_after.filter(|_| matches!(status.as_u16(), 429 | 503));
            Err(RequestError::Status { status: status.as_u16(), message, retry_after })
        }
    }

    fn transport_error(&self, error: reqwest::Error) -> RequestError {
        if error.is_timeout() {
            return RequestError::Timeout(self.retry.timeout());
        }
        // without_url: the URL may carry the key (Gemini's `key` parameter).
        let error = error.without_url();
        let mut text = error.to_string();
        let mut source = std::error::Error::source(&error);
        while let Some(cause) = source {
            text.push_str(": ");
            text.push_str(&cause.to_string());
            source = cause.source();
        }
        RequestError::Connect(self.redact_text(&text))
    }

    fn redact_text(&self, text: &str) -> String {
        match &self.key {
            Some(key) => key.redact(text),
            None => text.to_owned(),
        }
    }

    fn redact(&self, error: RequestError) -> RequestError {
        match error {
            RequestError::Malformed(m) => RequestError::Malformed(self.redact_text(&m)),
            RequestError::NoText(m) => RequestError::NoText(self.redact_text(&m)),
            other => other,
        }
    }
}

fn retry_after_of(error: &RequestError) -> Option<Duration> {
    match error {
        RequestError::Status { retry_after, .. } => *retry_after,
        _ => None,
    }
}

/// `Retry-After` as delay-seconds (`"2"`, `"1.5"`); HTTP dates are not honoured (back-off applies).
fn parse_retry_after(value: &str) -> Option<Duration> {
    let seconds: f64 = value.trim().parse().ok()?;
    (seconds.is_finite() && seconds >= 0.0).then(|| Duration::from_secs_f64(seconds))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retry_after_seconds() {
        assert_eq!(parse_retry_after("2"), Some(Duration::from_secs(2)));
        assert_eq!(parse_retry_after(" 0.5 "), Some(Duration::from_millis(500)));
        assert_eq!(parse_retry_after("Wed, 21 Oct 2015 07:28:00 GMT"), None);
        assert_eq!(parse_retry_after("-1"), None);
    }

    #[test]
    fn backoff_doubles_with_jitter_and_cap() {
        let provider: ProviderConfig =
            toml::from_str("kind = \"openai_compatible\"\nmodel = \"m\"\nbase_url = \"http://127.0.0.1:9\"").unwrap();
        let retry = RetryConfig { backoff_initial_s: 1.0, backoff_max_s: 5.0, ..RetryConfig::default() };
        let limits = Arc::new(GlobalLimits::new(&Limits::default()));
        let t = Transport::new(provider, retry, None, limits).unwrap();
        for _ in 0..50 {
            let first = t.backoff(1).as_secs_f64();
            assert!((0.5..=1.0).contains(&first), "{first}");
            let third = t.backoff(3).as_secs_f64();
            assert!((2.0..=4.0).contains(&third), "{third}");
            let tenth = t.backoff(10).as_secs_f64();
            assert!((2.5..=5.0).contains(&tenth), "{tenth}");
        }
    }
}
