//! The VLM monitor's configuration: serde + TOML data, validated once with messages that name the
//! file and the bad key ([`ConfigFileError`]).
//!
//! Defaults are written the project's one way: a section whose every key has a default
//! (`[retry]`, `[limits]`, `[task]`, `[tasks.NAME]`) is `#[serde(default)]` with an
//! `impl Default` holding the values, so it may be left out whole or in part; `[provider]`, which
//! has required keys (`kind`, `model`), gives each optional key its own `default = "fn"`.
//!
//! ```toml
//! [provider]
//! kind = "openai"               # openai | openai_compatible | anthropic | gemini
//! model = "gpt-4o"
//! api_key_env = "OPENAI_API_KEY"
//! detail = "low"
//!
//! [task]                        # defaults for every task
//! schedule = { fractions = [0.5, 1.0] }
//! variants = ["video_qa"]
//!
//! [tasks.close_box]             # a task of its own (a complete table; unset keys take the defaults)
//! variants = ["video_qa", "video_qa_success_video", "video_qa_goal_images"]
//! ```

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use sentinel_core::config_file::ConfigFileError;
use sentinel_core::vlm::PromptVariant;
use serde::{Deserialize, Serialize};

use crate::error::VlmError;
use crate::secret::ApiKey;

/// What the errors of [`VlmConfig::validate`] name as their source: a configuration built or
/// changed in code, read from no file.
pub const IN_MEMORY: &str = "in-memory value";

/// The VLM config file (`vlm.toml`, named by `sentineld.toml`'s `vlm.config`): where to send
/// queries, how hard to try, how much to spend, and per task what to ask and when. Only
/// `[provider]` is required; a section left out takes its `impl Default`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VlmConfig {
    /// The model and the API that serves it.
    pub provider: ProviderConfig,
    /// Timeouts and retries of one request.
    #[serde(default)]
    pub retry: RetryConfig,
    /// Limits shared by all episodes.
    #[serde(default)]
    pub limits: Limits,
    /// Settings for tasks without a `[tasks.NAME]` table of their own.
    #[serde(default)]
    pub task: TaskVlmConfig,
    /// Per-task settings, by task name.
    #[serde(default)]
    pub tasks: BTreeMap<String, TaskVlmConfig>,
}

/// Which API speaks to the model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProviderKind {
    /// OpenAI Chat Completions at api.openai.com.
    Openai,
    /// Any server speaking the Chat Completions API (vLLM, SGLang, Ollama, llama.cpp, gateways); needs `base_url`.
    OpenaiCompatible,
    /// Anthropic Messages.
    Anthropic,
    /// Google Gemini `generateContent`.
    Gemini,
}

impl ProviderKind {
    /// The most images the API documents per request, if it documents a limit that a video
    /// can reach: Anthropic Messages takes at most 100.
    pub fn max_images_per_request(self) -> Option<usize> {
        match self {
            ProviderKind::Anthropic => Some(100),
            ProviderKind::Openai | ProviderKind::OpenaiCompatible | ProviderKind::Gemini => None,
        }
    }

    /// The API root used when `base_url` is not set.
    pub fn default_base_url(self) -> Option<&'static str> {
        match self {
            ProviderKind::Openai => Some("https://api.openai.com/v1"),
            ProviderKind::OpenaiCompatible => None,
            ProviderKind::Anthropic => Some("https://api.anthropic.com"),
            ProviderKind::Gemini => Some("https://generativelanguage.googleapis.com"),
        }
    }
}

/// OpenAI's image `detail` setting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageDetail {
    /// 512 x 512, fixed token cost (what the paper's reference used).
    Low,
    /// Full resolution tiles.
    High,
    /// The server decides.
    Auto,
}

/// The name of the Chat Completions field that limits the answer's length.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MaxTokensField {
    /// `max_tokens` (older models and most compatible servers).
    MaxTokens,
    /// `max_completion_tokens` (OpenAI's reasoning models require it).
    MaxCompletionTokens,
}

/// Where Gemini's key goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GeminiKeyIn {
    /// The `x-goog-api-key` header (kept out of URLs and so out of proxy logs).
    Header,
    /// The `key` query parameter.
    Query,
}

/// The model and the API that serves it. `kind` and `model` are required; every other key has a
/// default (its `default = "fn"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProviderConfig {
    /// Which API.
    pub kind: ProviderKind,
    /// The model name as the API knows it (`gpt-4o`, `claude-sonnet-4-5`, `gemini-2.5-pro`, `Qwen/Qwen2.5-VL-7B-Instruct`).
    pub model: String,
    /// The API root (`https://api.openai.com/v1`, `http://localhost:8000/v1`); defaults per kind.
    #[serde(default)]
    pub base_url: Option<String>,
    /// The environment variable holding the key; required except for `openai_compatible`.
    #[serde(default)]
    pub api_key_env: Option<String>,
    /// OpenAI image detail; unset leaves the server's default.
    #[serde(default)]
    pub detail: Option<ImageDetail>,
    /// Sampling temperature (0: as deterministic as the API allows; the default). `None`
    /// (`temperature = "unset"` in TOML) sends no temperature field, for models that refuse
    /// one (OpenAI's reasoning models).
    #[serde(default = "default_temperature", with = "temperature_field")]
    pub temperature: Option<f64>,
    /// The most tokens an answer may have.
    #[serde(default = "default_max_tokens")]
    pub max_tokens: u32,
    /// The field name for `max_tokens` (Chat Completions only).
    #[serde(default = "default_max_tokens_field")]
    pub max_tokens_field: MaxTokensField,
    /// The `anthropic-version` header.
    #[serde(default = "default_anthropic_version")]
    pub anthropic_version: String,
    /// Where Gemini's key goes.
    #[serde(default = "default_gemini_key_in")]
    pub gemini_key_in: GeminiKeyIn,
}

fn default_temperature() -> Option<f64> {
    Some(0.0)
}

/// `temperature`: a number, or the string `"unset"` for none.
mod temperature_field {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    /// The word that leaves the temperature out of requests.
    pub(super) const UNSET: &str = "unset";

    #[derive(Serialize, Deserialize)]
    #[serde(untagged)]
    enum Field {
        Number(f64),
        Word(String),
    }

    pub(super) fn serialize<S: Serializer>(value: &Option<f64>, serializer: S) -> Result<S::Ok, S::Error> {
        match value {
            Some(t) => Field::Number(*t),
            None => Field::Word(UNSET.to_owned()),
        }
        .serialize(serializer)
    }

    pub(super) fn deserialize<'de, D: Deserializer<'de>>(deserializer: D) -> Result<Option<f64>, D::Error> {
        match Field::deserialize(deserializer) {
            Ok(Field::Number(t)) => Ok(Some(t)),
            Ok(Field::Word(w)) if w == UNSET => Ok(None),
            _ => Err(serde::de::Error::custom(format!(
                "temperature must be a number in [0, 2] or \"{UNSET}\" (sends none)"
            ))),
        }
    }
}

fn default_max_tokens() -> u32 {
    1000
}
fn default_max_tokens_field() -> MaxTokensField {
    MaxTokensField::MaxTokens
}
fn default_anthropic_version() -> String {
    "2023-06-01".to_owned()
}
fn default_gemini_key_in() -> GeminiKeyIn {
    GeminiKeyIn::Header
}

impl ProviderConfig {
    /// The API root, without a trailing slash.
    pub fn base_url(&self) -> &str {
        self.base_url.as_deref().or(self.kind.default_base_url()).unwrap_or("").trim_end_matches('/')
    }

    /// Reads the key from the environment variable named by `api_key_env`.
    pub fn api_key(&self) -> Result<Option<ApiKey>, VlmError> {
        match &self.api_key_env {
            None => Ok(None),
            Some(var) => match ApiKey::from_env(var) {
                Some(key) => Ok(Some(key)),
                None => Err(VlmError::MissingApiKey { env: var.clone() }),
            },
        }
    }
}

/// Timeouts and retries of one request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RetryConfig {
    /// The longest one attempt may take, connect to last byte, in seconds.
    pub timeout_s: f64,
    /// Attempts after the first one, on timeouts, connection errors, 408, 429 and 5xx.
    pub retries: u32,
    /// The first back-off wait, in seconds; it doubles per retry, with jitter in [50%, 100%].
    pub backoff_initial_s: f64,
    /// The longest back-off wait, in seconds.
    pub backoff_max_s: f64,
    /// The longest `Retry-After` honoured, in seconds; a server asking for more is given up on.
    pub retry_after_max_s: f64,
}

impl Default for RetryConfig {
    fn default() -> Self {
        RetryConfig {
            timeout_s: 60.0,
            retries: 2,
            backoff_initial_s: 1.0,
            backoff_max_s: 30.0,
            retry_after_max_s: 120.0,
        }
    }
}

impl RetryConfig {
    /// The per-attempt timeout.
    pub fn timeout(&self) -> Duration {
        Duration::from_secs_f64(self.timeout_s)
    }
}

/// Limits shared by all episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Requests in flight at once, over all episodes.
    pub max_concurrent: usize,
    /// Requests started in any 60 s window, over all episodes (retries count).
    pub requests_per_minute: u32,
    /// Threads of the monitor's own runtime.
    pub worker_threads: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits { max_concurrent: 4, requests_per_minute: 60, worker_threads: 2 }
    }
}

/// When an episode asks the model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Schedule {
    /// At these fractions of the episode's time limit (the paper: `[0.5, 1.0]`).
    Fractions(Vec<f64>),
    /// Every this many seconds of episode time (first at that time, not at 0).
    EverySeconds(f64),
    /// At every policy query (every tick) while no request of the episode is in flight.
    EveryQuery,
}

/// What an unparsable answer counts as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UnparsablePolicy {
    /// A failure (as the paper's reference did), flagged as unparsable in the status.
    Failure,
    /// No vote: it raises no alarm.
    Ignore,
}

/// `[tasks.NAME]` of the VLM config file (`vlm.toml`): what one task asks, when, and how much it
/// may spend.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TaskVlmConfig {
    /// When to ask.
    pub schedule: Schedule,
    /// The prompts of one query; more than one is an ensemble decided by majority vote (votes > n/2).
    pub variants: Vec<PromptVariant>,
    /// nu: the video keeps a frame every `nu * k` environment steps (and always the newest).
    pub nu: u32,
    /// The most frames of the current video sent (0: no limit); longer videos are thinned evenly,
    /// keeping the first and the newest frame.
    pub max_frames: usize,
    /// The most reference frames (success video or goal images) sent (0: no limit).
    pub max_reference_frames: usize,
    /// JPEG quality, 1 to 100.
    pub jpeg_quality: u8,
    /// What an unparsable answer counts as.
    pub unparsable: UnparsablePolicy,
    /// The most model requests one episode may start (each prompt variant of a query is one; retries are not).
    pub calls_per_episode: u32,
}

impl Default for TaskVlmConfig {
    fn default() -> Self {
        TaskVlmConfig {
            schedule: Schedule::Fractions(vec![0.5, 1.0]),
            variants: vec![PromptVariant::VideoQa],
            nu: 1,
            max_frames: 64,
            max_reference_frames: 16,
            jpeg_quality: 85,
            unparsable: UnparsablePolicy::Failure,
            calls_per_episode: 16,
        }
    }
}

impl VlmConfig {
    /// Parses and validates a TOML document; errors name it `inline text`.
    pub fn from_toml_str(text: &str) -> Result<VlmConfig, VlmError> {
        VlmConfig::parse(text, "inline text")
    }

    /// Reads, parses and validates a TOML file.
    pub fn load(path: &Path) -> Result<VlmConfig, VlmError> {
        let text = std::fs::read_to_string(path).map_err(|cause| ConfigFileError::read(path, cause))?;
        VlmConfig::parse(&text, &path.display().to_string())
    }

    /// Parses and validates `text`; `source_name` names it in the errors.
    fn parse(text: &str, source_name: &str) -> Result<VlmConfig, VlmError> {
        let config: VlmConfig = toml::from_str(text).map_err(|e| ConfigFileError::toml(source_name, e))?;
        config.validate_as(source_name)?;
        Ok(config)
    }

    /// The settings of task `name`: its own table, else `[task]`.
    pub fn task_settings(&self, name: &str) -> &TaskVlmConfig {
        self.tasks.get(name).unwrap_or(&self.task)
    }

    /// The settings task `name` runs with: [`task_settings`](Self::task_settings) with
    /// `max_frames` and `max_reference_frames` bounded so that no request holds more images
    /// than the provider takes ([`ProviderKind::max_images_per_request`]). Within a limit `L`,
    /// 0 ("no limit") means `L`; when the task's prompts also send reference frames and the
    /// two limits add up to more than `L`, the video keeps at least `L / 2` (Anthropic: 50)
    /// and the references get the rest.
    pub fn task_for(&self, name: &str) -> TaskVlmConfig {
        let mut task = self.task_settings(name).clone();
        let Some(limit) = self.provider.kind.max_images_per_request() else { return task };
        let bound = |n: usize| if n == 0 { limit } else { n.min(limit) };
        let (mut video, mut references) = (bound(task.max_frames), bound(task.max_reference_frames));
        let sends_references = task.variants.iter().any(|v| v.needs_success_video() || v.needs_goal_images());
        if sends_references && video + references > limit {
            let half = limit / 2;
            if references <= half {
                video = limit - references;
            } else if video <= limit - half {
                references = limit - video;
            } else {
                (video, references) = (limit - half, half);
            }
        }
        task.max_frames = video;
        task.max_reference_frames = references;
        task
    }

    /// Checks every value of a configuration built or changed in code (a loaded one was checked
    /// as it was read); the error ([`ConfigFileError::Invalid`]) names the key, and
    /// [`IN_MEMORY`] as its source.
    pub fn validate(&self) -> Result<(), ConfigFileError> {
        self.validate_as(IN_MEMORY)
    }

    /// Checks every value; the error names `source_name` (the file) and the key.
    fn validate_as(&self, source_name: &str) -> Result<(), ConfigFileError> {
        let invalid = |key: &str, problem: String| Err(ConfigFileError::invalid(source_name, key, problem));
        let p = &self.provider;
        if p.model.trim().is_empty() {
            return invalid("provider.model", "must name the model".into());
        }
        match &p.base_url {
            Some(url) if !(url.starts_with("http://") || url.starts_with("https://")) => {
                return invalid("provider.base_url", format!("`{url}` must start with http:// or https://"));
            }
            None if p.kind == ProviderKind::OpenaiCompatible => {
                return invalid(
                    "provider.base_url",
                    "is required for kind = \"openai_compatible\" (e.g. \"http://localhost:8000/v1\")".into(),
                );
            }
            _ => {}
        }
        match &p.api_key_env {
            None if p.kind != ProviderKind::OpenaiCompatible => {
                return invalid(
                    "provider.api_key_env",
                    "must name the environment variable holding the key (e.g. \"OPENAI_API_KEY\")".into(),
                );
            }
            Some(var) if var.is_empty() || var.contains('=') || var.contains('\0') => {
                return invalid("provider.api_key_env", "must be an environment variable name".into());
            }
            _ => {}
        }
        if p.detail.is_some() && !matches!(p.kind, ProviderKind::Openai | ProviderKind::OpenaiCompatible) {
            return invalid("provider.detail", "applies to the Chat Completions API only".into());
        }
        if let Some(t) = p.temperature
            && !(t.is_finite() && (0.0..=2.0).contains(&t))
        {
            return invalid("provider.temperature", "must be in [0, 2] (or \"unset\": none sent)".into());
        }
        if p.max_tokens == 0 {
            return invalid("provider.max_tokens", "must be at least 1".into());
        }
        if p.anthropic_version.trim().is_empty() {
            return invalid("provider.anthropic_version", "must not be empty".into());
        }
        let r = &self.retry;
        positive_seconds(source_name, "retry.timeout_s", r.timeout_s)?;
        non_negative_seconds(source_name, "retry.backoff_initial_s", r.backoff_initial_s)?;
        non_negative_seconds(source_name, "retry.backoff_max_s", r.backoff_max_s)?;
        non_negative_seconds(source_name, "retry.retry_after_max_s", r.retry_after_max_s)?;
        if r.retries > 20 {
            return invalid("retry.retries", "must be at most 20".into());
        }
        let l = &self.limits;
        if l.max_concurrent == 0 {
            return invalid("limits.max_concurrent", "must be at least 1".into());
        }
        if l.requests_per_minute == 0 {
            return invalid("limits.requests_per_minute", "must be at least 1".into());
        }
        if l.worker_threads == 0 || l.worker_threads > 64 {
            return invalid("limits.worker_threads", "must be in 1..=64".into());
        }
        self.task.validate_as(source_name, "task")?;
        for (name, task) in &self.tasks {
            task.validate_as(source_name, &format!("tasks.{name}"))?;
        }
        Ok(())
    }
}

impl TaskVlmConfig {
    /// Checks every value of task settings built or changed in code; `prefix` is the table's
    /// key (`task`, `tasks.pusht`), the error's source [`IN_MEMORY`].
    pub fn validate(&self, prefix: &str) -> Result<(), ConfigFileError> {
        self.validate_as(IN_MEMORY, prefix)
    }

    /// Checks every value; the error names `source_name` and the key under `prefix`.
    fn validate_as(&self, source_name: &str, prefix: &str) -> Result<(), ConfigFileError> {
        let invalid =
            |k: &str, problem: String| Err(ConfigFileError::invalid(source_name, format!("{prefix}.{k}"), problem));
        match &self.schedule {
            Schedule::Fractions(fractions) => {
                if fractions.is_empty() {
                    return invalid("schedule.fractions", "must list at least one fraction".into());
                }
                if fractions.iter().any(|f| !(f.is_finite() && *f > 0.0 && *f <= 1.0)) {
                    return invalid("schedule.fractions", "each fraction must be in (0, 1]".into());
                }
                if fractions.windows(2).any(|w| w[0] >= w[1]) {
                    return invalid("schedule.fractions", "must be strictly increasing".into());
                }
            }
            Schedule::EverySeconds(seconds) => {
                positive_seconds(source_name, &format!("{prefix}.schedule.every_seconds"), *seconds)?
            }
            Schedule::EveryQuery => {}
        }
        if self.variants.is_empty() {
            return invalid("variants", "must list at least one prompt variant".into());
        }
        for (i, v) in self.variants.iter().enumerate() {
            if self.variants[..i].contains(v) {
                return invalid("variants", format!("lists `{v}` twice"));
            }
        }
        if self.nu == 0 {
            return invalid("nu", "must be at least 1".into());
        }
        if self.max_frames == 1 {
            return invalid("max_frames", "must be 0 (no limit) or at least 2 (first and newest)".into());
        }
        if !(1..=100).contains(&self.jpeg_quality) {
            return invalid("jpeg_quality", "must be in 1..=100".into());
        }
        if (self.calls_per_episode as usize) < self.variants.len() {
            return invalid(
                "calls_per_episode",
                format!("must allow at least one query of {} prompt variants", self.variants.len()),
            );
        }
        Ok(())
    }
}

fn positive_seconds(source_name: &str, key: &str, value: f64) -> Result<(), ConfigFileError> {
    if value.is_finite() && value > 0.0 && value < 1e7 {
        Ok(())
    } else {
        Err(ConfigFileError::invalid(source_name, key, "must be a positive number of seconds"))
    }
}

fn non_negative_seconds(source_name: &str, key: &str, value: f64) -> Result<(), ConfigFileError> {
    if value.is_finite() && (0.0..1e7).contains(&value) {
        Ok(())
    } else {
        Err(ConfigFileError::invalid(source_name, key, "must be a non-negative number of seconds"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = "[provider]\nkind = \"openai\"\nmodel = \"gpt-4o\"\napi_key_env = \"OPENAI_API_KEY\"\n";

    #[test]
    fn minimal_config_takes_the_papers_defaults() {
        let c = VlmConfig::from_toml_str(MINIMAL).unwrap();
        assert_eq!(c.provider.temperature, Some(0.0));
        assert_eq!(c.provider.max_tokens, 1000);
        assert_eq!(c.provider.base_url(), "https://api.openai.com/v1");
        assert_eq!(c.task.schedule, Schedule::Fractions(vec![0.5, 1.0]));
        assert_eq!(c.task.variants, vec![PromptVariant::VideoQa]);
        assert_eq!(c.task.unparsable, UnparsablePolicy::Failure);
        // Sections left out are their `impl Default`; so are the unset keys of a section.
        assert_eq!((c.retry, c.limits, c.task), (RetryConfig::default(), Limits::default(), TaskVlmConfig::default()));
        let c = VlmConfig::from_toml_str(&format!("{MINIMAL}[retry]\nretries = 5\n[tasks.pusht]\nnu = 3\n")).unwrap();
        assert_eq!(c.retry, RetryConfig { retries: 5, ..RetryConfig::default() });
        assert_eq!(c.tasks["pusht"], TaskVlmConfig { nu: 3, ..TaskVlmConfig::default() });
        let p = &c.provider;
        assert_eq!((p.base_url.as_deref(), p.detail), (None, None));
        assert_eq!((p.max_tokens_field, p.anthropic_version.as_str()), (MaxTokensField::MaxTokens, "2023-06-01"));
        assert_eq!(p.gemini_key_in, GeminiKeyIn::Header);
    }

    #[test]
    fn schedules_and_tasks_parse() {
        let text = format!(
            "{MINIMAL}[task]\nschedule = \"every_query\"\n[tasks.pusht]\nschedule = {{ every_seconds = 2.5 }}\n\
             variants = [\"video_qa\", \"video_qa_goal_images\", \"video_qa_success_video\"]\nnu = 2\n"
        );
        let c = VlmConfig::from_toml_str(&text).unwrap();
        assert_eq!(c.task.schedule, Schedule::EveryQuery);
        let t = c.task_settings("pusht");
        assert_eq!(t.schedule, Schedule::EverySeconds(2.5));
        assert_eq!(t.variants.len(), 3);
        assert_eq!(t.nu, 2);
        assert_eq!(c.task_settings("close_box").nu, 1);
    }

    fn error_of(text: &str) -> String {
        VlmConfig::from_toml_str(text).unwrap_err().to_string()
    }

    #[test]
    fn bad_values_name_the_key() {
        assert!(error_of(&format!("{MINIMAL}[retry]\ntimeout_s = 0\n")).contains("retry.timeout_s"));
        assert!(
            error_of(&format!("{MINIMAL}[tasks.pusht]\nschedule = {{ fractions = [1.0, 0.5] }}\n"))
                .contains("tasks.pusht.schedule.fractions")
        );
        assert!(error_of(&format!("{MINIMAL}[task]\nvariants = []\n")).contains("task.variants"));
        assert!(
            error_of(&format!("{MINIMAL}[limits]\nrequests_per_minute = 0\n")).contains("limits.requests_per_minute")
        );
        assert!(error_of("[provider]\nkind = \"anthropic\"\nmodel = \"claude\"\n").contains("provider.api_key_env"));
        assert!(error_of("[provider]\nkind = \"openai_compatible\"\nmodel = \"qwen\"\n").contains("provider.base_url"));
        assert!(
            error_of(&format!("{MINIMAL}[task]\nvariants = [\"video_qa\"]\ncalls_per_episode = 0\n"))
                .contains("task.calls_per_episode")
        );
    }

    #[test]
    fn a_bad_value_is_one_config_file_error_naming_the_file_and_the_key() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("vlm.toml");
        std::fs::write(&path, format!("{MINIMAL}[tasks.pusht]\njpeg_quality = 0\n")).unwrap();
        let e = VlmConfig::load(&path).unwrap_err();
        let VlmError::File(ConfigFileError::Invalid { source_name, key, problem }) = &e else { panic!("{e:?}") };
        assert_eq!((source_name.as_str(), key.as_str()), (path.to_str().unwrap(), "tasks.pusht.jpeg_quality"));
        assert_eq!(problem, "must be in 1..=100");
        assert_eq!(
            e.to_string(),
            format!("VLM config: {}: key `tasks.pusht.jpeg_quality`: must be in 1..=100", path.display())
        );
        assert!(std::error::Error::source(&e).is_none(), "the cause is in the message only, not printed twice");
        // Text parsed without a file is named `inline text`; a value changed in code, `in-memory value`.
        let e = error_of(&format!("{MINIMAL}[retry]\nretries = 21\n"));
        assert_eq!(e, "VLM config: inline text: key `retry.retries`: must be at most 20");
        let mut c = VlmConfig::from_toml_str(MINIMAL).unwrap();
        c.limits.worker_threads = 0;
        let e = c.validate().unwrap_err();
        assert_eq!(e.to_string(), "in-memory value: key `limits.worker_threads`: must be in 1..=64");
        // Unknown keys and unreadable files are the same error type.
        std::fs::write(&path, format!("{MINIMAL}[retry]\nretrys = 1\n")).unwrap();
        let e = VlmConfig::load(&path).unwrap_err();
        assert!(matches!(&e, VlmError::File(ConfigFileError::Toml { .. })), "{e:?}");
        assert!(e.to_string().contains("retrys") && e.to_string().contains(path.to_str().unwrap()), "{e}");
        let e = VlmConfig::load(&dir.path().join("absent.toml")).unwrap_err();
        assert!(matches!(&e, VlmError::File(ConfigFileError::Io { .. })), "{e:?}");
    }

    #[test]
    fn unknown_keys_are_refused() {
        let e = error_of(&format!("{MINIMAL}temprature = 0.5\n"));
        assert!(e.contains("temprature"), "{e}");
        let e = error_of(&format!("{MINIMAL}[task]\nvariant = [\"video_qa\"]\n"));
        assert!(e.contains("variant"), "{e}");
        let e = error_of(&format!("{MINIMAL}[task]\nvariants = [\"video\"]\n"));
        assert!(e.contains("video"), "{e}");
    }

    #[test]
    fn temperature_can_be_unset() {
        // `temperature` belongs to [provider], which MINIMAL ends with.
        let c = VlmConfig::from_toml_str(&format!("{MINIMAL}temperature = \"unset\"\n")).unwrap();
        assert_eq!(c.provider.temperature, None);
        let c = VlmConfig::from_toml_str(&format!("{MINIMAL}temperature = 0.7\n")).unwrap();
        assert_eq!(c.provider.temperature, Some(0.7));
        let e = error_of(&format!("{MINIMAL}temperature = \"none\"\n"));
        assert!(e.contains("temperature") && e.contains("unset"), "{e}");
        assert!(error_of(&format!("{MINIMAL}temperature = 3.0\n")).contains("provider.temperature"));
    }

    #[test]
    fn anthropic_frames_are_bounded_by_its_image_limit() {
        let anthropic = "[provider]\nkind = \"anthropic\"\nmodel = \"claude\"\napi_key_env = \"K\"\n";
        let c = VlmConfig::from_toml_str(&format!("{anthropic}[task]\nmax_frames = 0\n")).unwrap();
        assert_eq!(c.task_for("pusht").max_frames, 100);
        let text = format!(
            "{anthropic}[task]\nmax_frames = 0\nmax_reference_frames = 0\n\
             variants = [\"video_qa\", \"video_qa_success_video\"]\n"
        );
        let t = VlmConfig::from_toml_str(&text).unwrap().task_for("pusht");
        assert_eq!((t.max_frames, t.max_reference_frames), (50, 50));
        let text = format!("{anthropic}[task]\nmax_frames = 90\nvariants = [\"video_qa_goal_images\"]\n");
        let t = VlmConfig::from_toml_str(&text).unwrap().task_for("pusht");
        assert_eq!((t.max_frames, t.max_reference_frames), (84, 16));
        // Other providers document no limit a video reaches: 0 stays "all".
        let c = VlmConfig::from_toml_str(&format!("{MINIMAL}[task]\nmax_frames = 0\n")).unwrap();
        assert_eq!(c.task_for("pusht").max_frames, 0);
    }

    #[test]
    fn missing_key_variable_is_named() {
        let mut c = VlmConfig::from_toml_str(MINIMAL).unwrap();
        c.provider.api_key_env = Some("SENTINEL_TEST_UNSET_KEY_VARIABLE".into());
        let e = c.provider.api_key().unwrap_err().to_string();
        assert!(e.contains("SENTINEL_TEST_UNSET_KEY_VARIABLE"), "{e}");
    }
}
