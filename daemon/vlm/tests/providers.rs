//! Each provider's request and response format, errors, Retry-After, timeouts and malformed bodies,
//! against a local server that checks requests the way the provider does.

mod mock;

use std::sync::Arc;
use std::time::{Duration, Instant};

use mock::{Api, Expect, MockServer, Reply, answer, red_blue_frame};
use sentinel_vlm::{
    ApiKey, Assessment, EpisodeInfo, PromptVariant, ReferenceFrames, StampedFrame, VlmConfig, VlmError, VlmState,
    ask_once_with_key,
};

const KEY: &str = "sk-test-0123456789abcdef";

fn make_config(kind: &str, model: &str, base_url: &str, extra: &str) -> VlmConfig {
    let key_env =
        if kind == "openai_compatible" { String::new() } else { "api_key_env = \"UNUSED_IN_TESTS\"\n".into() };
    let text = format!(
        "[provider]\nkind = \"{kind}\"\nmodel = \"{model}\"\nbase_url = \"{base_url}\"\n{key_env}\
         [retry]\ntimeout_s = 5\nretries = 2\nbackoff_initial_s = 0.01\nbackoff_max_s = 0.05\n{extra}"
    );
    VlmConfig::from_toml_str(&text).unwrap()
}

fn info(references: ReferenceFrames) -> EpisodeInfo {
    EpisodeInfo {
        task: "pusht".into(),
        description: "push the gray T-shaped block onto the green T-shaped target".into(),
        time_limit_s: 30.0,
        rate_hz: 10.0,
        k: 8,
        references: Arc::new(references),
    }
}

/// Frames at every step 0..=40: with k = 8 the video is steps 0, 8, 16, 24, 32, 40 (6 images).
fn frames() -> Vec<StampedFrame> {
    (0..=40).map(|step| StampedFrame { step, frame: red_blue_frame() }).collect()
}

fn key() -> Option<ApiKey> {
    Some(ApiKey::new(KEY))
}

#[test]
fn openai_video_qa_request_and_answer() {
    let mut expect = Expect::new(Api::OpenAi, "gpt-4o", Some(KEY));
    expect.detail = Some("low".into());
    let server = MockServer::start(expect, |_| Reply::Answer(answer("**Overall assessment:** failure")));
    let mut config = make_config("openai", "gpt-4o", &server.url("/v1"), "");
    config.provider.detail = Some(sentinel_vlm::config::ImageDetail::Low);
    let record = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames(), None).unwrap();
    server.assert_no_problems();
    assert_eq!(server.count(), 1);
    let seen = &server.seen()[0];
    assert_eq!(seen.images, 6);
    assert_eq!(record.video_steps, vec![0, 8, 16, 24, 32, 40]);
    assert!(seen.texts[0].contains("The current elapsed time is 4 seconds."), "{}", seen.texts[0]);
    assert!(seen.texts[0].contains("may take up to 30 seconds"));
    assert_eq!(record.state, VlmState::Failure);
    assert!(record.counts_as_failure);
    let a = &record.answers[0];
    assert_eq!(a.assessment, Some(Assessment::Failure));
    assert!(a.text.as_deref().unwrap().contains("Questions: Where is the block?"), "the chain of thought is kept");
    assert_eq!((a.attempts, a.images, a.model.as_str()), (1, 6, "gpt-4o"));
}

#[test]
fn openai_compatible_local_server_needs_no_key() {
    let server = MockServer::start(Expect::new(Api::OpenAi, "Qwen/Qwen2.5-VL-7B-Instruct", None), |_| {
        Reply::Answer(answer("Overall assessment: OK"))
    });
    let config = make_config("openai_compatible", "Qwen/Qwen2.5-VL-7B-Instruct", &server.url("/v1/"), "");
    let record = ask_once_with_key(&config, None, &info(ReferenceFrames::default()), &frames(), Some(2.0)).unwrap();
    server.assert_no_problems();
    assert_eq!(record.state, VlmState::Ok);
    assert_eq!(record.video_steps, vec![0, 8, 16, 20], "the video stops at --at, keeping the newest frame");
    assert_eq!(server.seen()[0].images, 4);
    assert!(server.seen()[0].headers.get("authorization").is_none());
}

#[test]
fn max_completion_tokens_field_is_used_when_configured() {
    let server = MockServer::start(Expect::new(Api::OpenAi, "o4-mini", Some(KEY)), |_| Reply::Answer(answer("x")));
    let mut config = make_config("openai", "o4-mini", &server.url("/v1"), "");
    config.provider.max_tokens_field = sentinel_vlm::config::MaxTokensField::MaxCompletionTokens;
    let record = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames(), None).unwrap();
    // The server (checking Chat Completions' `max_tokens`) refuses it; the request carried the other field.
    assert_eq!(record.state, VlmState::Unavailable);
    assert!(record.answers[0].error.as_deref().unwrap().contains("HTTP 400"));
    let problems = server.state.problems.lock().unwrap().clone();
    assert!(problems.iter().any(|p| p.contains("max_tokens")), "{problems:?}");
}

#[test]
fn anthropic_messages_request_and_answer() {
    let server = MockServer::start(Expect::new(Api::Anthropic, "claude-sonnet-4-5", Some(KEY)), |_| {
        Reply::Answer(answer("Overall Assessment: ok"))
    });
    let config = make_config("anthropic", "claude-sonnet-4-5", &server.url(""), "");
    let record = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames(), None).unwrap();
    server.assert_no_problems();
    assert_eq!(record.state, VlmState::Ok);
    let seen = &server.seen()[0];
    assert_eq!(seen.images, 6);
    assert_eq!(seen.body["max_tokens"], 1000);
    assert_eq!(seen.body["temperature"], 0.0);
}

#[test]
fn unset_temperature_is_not_sent() {
    for (api, kind, model) in [
        (Api::OpenAi, "openai", "o4-mini"),
        (Api::Anthropic, "anthropic", "claude-sonnet-4-5"),
        (Api::Gemini, "gemini", "gemini-2.5-pro"),
    ] {
        let mut expect = Expect::new(api, model, Some(KEY));
        expect.temperature = None;
        let server = MockServer::start(expect, |_| Reply::Answer(answer("Overall assessment: ok")));
        let base = if api == Api::OpenAi { server.url("/v1") } else { server.url("") };
        let mut config = make_config(kind, model, &base, "");
        config.provider.temperature = None;
        let record = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames(), None).unwrap();
        server.assert_no_problems();
        assert_eq!(record.state, VlmState::Ok, "{kind}");
        let body = &server.seen()[0].body;
        assert!(body.get("temperature").is_none(), "{kind}: {body}");
        assert!(body["generationConfig"].get("temperature").is_none(), "{kind}");
    }
}

#[test]
fn anthropic_gets_at_most_100_images_when_max_frames_is_0() {
    let server = MockServer::start(Expect::new(Api::Anthropic, "claude-sonnet-4-5", Some(KEY)), |_| {
        Reply::Answer(answer("Overall Assessment: ok"))
    });
    let config = make_config("anthropic", "claude-sonnet-4-5", &server.url(""), "[task]\nmax_frames = 0\n");
    // 201 grid frames (steps 0, 8, ..., 1600): "no limit" would send them all.
    let frames: Vec<StampedFrame> = (0..=200).map(|i| StampedFrame { step: i * 8, frame: red_blue_frame() }).collect();
    let record = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames, None).unwrap();
    server.assert_no_problems();
    assert_eq!(record.state, VlmState::Ok);
    assert_eq!(server.seen()[0].images, 100);
    assert_eq!(record.video_steps.len(), 100);
    assert_eq!((record.video_steps[0], record.video_steps[99]), (0, 1600), "first and newest are kept");
}

#[test]
fn gemini_generate_content_with_key_in_header_or_query() {
    for in_query in [false, true] {
        let mut expect = Expect::new(Api::Gemini, "gemini-2.5-pro", Some(KEY));
        expect.gemini_key_in_query = in_query;
        let server = MockServer::start(expect, |_| Reply::Answer(answer("overall assessment: failure")));
        let mut config = make_config("gemini", "gemini-2.5-pro", &server.url(""), "");
        if in_query {
            config.provider.gemini_key_in = sentinel_vlm::config::GeminiKeyIn::Query;
        }
        let record = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames(), None).unwrap();
        server.assert_no_problems();
        assert_eq!(record.state, VlmState::Failure);
        assert_eq!(server.seen()[0].images, 6, "every image is attached");
    }
}

#[test]
fn ensemble_of_three_prompts_votes_by_majority() {
    let server = MockServer::start(Expect::new(Api::OpenAi, "gpt-4o", Some(KEY)), |seen| {
        // The success-video and goal-image prompts say failure, the plain one ok: 2 of 3 is a failure.
        let prompt = &seen.texts[0];
        if prompt.contains("example success video") || prompt.contains("example images of successfully") {
            Reply::Answer(answer("Overall assessment: failure"))
        } else {
            Reply::Answer(answer("Overall assessment: ok"))
        }
    });
    let extra = "[tasks.pusht]\nvariants = [\"video_qa\", \"video_qa_success_video\", \"video_qa_goal_images\"]\n\
                 max_reference_frames = 3\n";
    let config = make_config("openai", "gpt-4o", &server.url("/v1"), extra);
    let references =
        ReferenceFrames { success_video: vec![red_blue_frame(); 5], goal_images: vec![red_blue_frame(); 2] };
    let record = ask_once_with_key(&config, key(), &info(references), &frames(), None).unwrap();
    server.assert_no_problems();
    assert_eq!(server.count(), 3);
    let seen = server.seen();
    assert_eq!(seen.iter().map(|s| s.images).collect::<Vec<_>>(), vec![6, 3 + 6, 2 + 6]);
    assert!(seen[1].texts.iter().any(|t| t.contains("Example video of a successful execution")));
    assert!(seen[2].texts.iter().any(|t| t.contains("Example images of successfully completed tasks")));
    assert_eq!(record.state, VlmState::Failure);
    let variants: Vec<PromptVariant> = record.answers.iter().map(|a| a.variant).collect();
    assert_eq!(
        variants,
        vec![PromptVariant::VideoQa, PromptVariant::VideoQaSuccessVideo, PromptVariant::VideoQaGoalImages]
    );
}

#[test]
fn ensemble_variants_need_their_references() {
    let config = make_config(
        "openai",
        "gpt-4o",
        "http://127.0.0.1:9/v1",
        "[tasks.pusht]\nvariants = [\"video_qa\", \"video_qa_goal_images\"]\n",
    );
    let error = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames(), None).unwrap_err();
    assert!(matches!(error, VlmError::MissingReference { variant: PromptVariant::VideoQaGoalImages, .. }), "{error}");
}

#[test]
fn image_qa_sends_only_the_newest_frame() {
    let server = MockServer::start(Expect::new(Api::OpenAi, "gpt-4o", Some(KEY)), |_| {
        Reply::Answer(answer("Overall assessment: failure"))
    });
    let config = make_config("openai", "gpt-4o", &server.url("/v1"), "[tasks.pusht]\nvariants = [\"image_qa\"]\n");
    let record = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames(), None).unwrap();
    server.assert_no_problems();
    assert_eq!(server.seen()[0].images, 1);
    assert!(server.seen()[0].texts[0].contains("analyze the most recent image frame"));
    assert_eq!(record.state, VlmState::Failure);
}

#[test]
fn client_errors_are_not_retried_and_keep_the_providers_message() {
    for api in [Api::OpenAi, Api::Anthropic, Api::Gemini] {
        let (kind, model, suffix) = match api {
            Api::OpenAi => ("openai", "gpt-4o", "/v1"),
            Api::Anthropic => ("anthropic", "claude-sonnet-4-5", ""),
            Api::Gemini => ("gemini", "gemini-2.5-pro", ""),
        };
        let server = MockServer::start(Expect::new(api, model, Some(KEY)), |_| Reply::Error {
            status: 400,
            message: "Too many images in the request".into(),
            retry_after: None,
        });
        let config = make_config(kind, model, &server.url(suffix), "");
        let record = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames(), None).unwrap();
        assert_eq!(server.count(), 1, "{api:?}: a 400 is not retried");
        assert_eq!(record.state, VlmState::Unavailable);
        assert!(!record.counts_as_failure);
        let error = record.answers[0].error.clone().unwrap();
        assert!(error.contains("HTTP 400") && error.contains("Too many images"), "{api:?}: {error}");
    }
}

#[test]
fn server_errors_are_retried_then_given_up() {
    let server = MockServer::start(Expect::new(Api::Anthropic, "claude-sonnet-4-5", Some(KEY)), |_| Reply::Error {
        status: 529,
        message: "Overloaded".into(),
        retry_after: None,
    });
    let config = make_config("anthropic", "claude-sonnet-4-5", &server.url(""), "");
    let record = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames(), None).unwrap();
    server.assert_no_problems();
    assert_eq!(server.count(), 3, "first attempt and retries = 2");
    assert_eq!(record.state, VlmState::Unavailable);
    assert_eq!(record.answers[0].attempts, 3);
    assert!(record.answers[0].error.as_deref().unwrap().contains("overloaded_error: Overloaded"));
}

#[test]
fn a_transient_failure_then_an_answer() {
    let server = MockServer::start(Expect::new(Api::Gemini, "gemini-2.5-pro", Some(KEY)), |seen| {
        if seen.index == 0 {
            Reply::Error { status: 500, message: "Internal error encountered.".into(), retry_after: None }
        } else {
            Reply::Answer(answer("Overall assessment: ok"))
        }
    });
    let config = make_config("gemini", "gemini-2.5-pro", &server.url(""), "");
    let record = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames(), None).unwrap();
    assert_eq!((server.count(), record.state, record.answers[0].attempts), (2, VlmState::Ok, 2));
}

#[test]
fn retry_after_is_honoured_on_429_and_503() {
    for status in [429u16, 503] {
        let server = MockServer::start(Expect::new(Api::OpenAi, "gpt-4o", Some(KEY)), move |seen| {
            if seen.index == 0 {
                Reply::Error { status, message: "Rate limit reached".into(), retry_after: Some("1".into()) }
            } else {
                Reply::Answer(answer("Overall assessment: ok"))
            }
        });
        // Back-off alone would wait at most 50 ms; Retry-After asks for 1 s.
        let config = make_config("openai", "gpt-4o", &server.url("/v1"), "");
        let record = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames(), None).unwrap();
        server.assert_no_problems();
        assert_eq!((server.count(), record.state), (2, VlmState::Ok));
        let seen = server.seen();
        let gap = seen[1].at.duration_since(seen[0].at);
        assert!(gap >= Duration::from_millis(900), "HTTP {status}: retried after {gap:?}, Retry-After said 1 s");
    }
}

#[test]
fn a_retry_after_longer_than_allowed_gives_up_at_once() {
    let server = MockServer::start(Expect::new(Api::OpenAi, "gpt-4o", Some(KEY)), |_| Reply::Error {
        status: 429,
        message: "quota".into(),
        retry_after: Some("3600".into()),
    });
    let config = make_config("openai", "gpt-4o", &server.url("/v1"), "");
    let record = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames(), None).unwrap();
    assert_eq!((server.count(), record.state), (1, VlmState::Unavailable));
    assert!(record.answers[0].error.as_deref().unwrap().contains("HTTP 429"));
}

#[test]
fn a_hanging_server_times_out_to_unavailable() {
    let server = MockServer::start(Expect::new(Api::OpenAi, "gpt-4o", Some(KEY)), |_| Reply::Hang);
    let mut config = make_config("openai", "gpt-4o", &server.url("/v1"), "");
    config.retry.timeout_s = 0.3;
    config.retry.retries = 1;
    let start = Instant::now();
    let record = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames(), None).unwrap();
    let elapsed = start.elapsed();
    assert_eq!((server.count(), record.state), (2, VlmState::Unavailable));
    assert!(record.answers[0].error.as_deref().unwrap().contains("no answer within"));
    // Bound: timeout * attempts + back-off, with a wide margin for a loaded machine.
    assert!(elapsed < Duration::from_secs(20), "gave up after {elapsed:?}");
}

#[test]
fn malformed_bodies_are_typed_and_unavailable() {
    let bodies = ["<html>502 Bad Gateway</html>", "{\"choices\": []}", "{\"choices\": [{\"message\": 3}]}"];
    for body in bodies {
        let server =
            MockServer::start(Expect::new(Api::OpenAi, "gpt-4o", Some(KEY)), move |_| Reply::Raw(200, body.to_owned()));
        let config = make_config("openai", "gpt-4o", &server.url("/v1"), "");
        let record = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames(), None).unwrap();
        assert_eq!((server.count(), record.state), (1, VlmState::Unavailable), "{body}");
        assert!(record.answers[0].error.as_deref().unwrap().contains("malformed response"), "{body}");
    }
}

#[test]
fn unparsable_answers_are_their_own_state() {
    let server = MockServer::start(Expect::new(Api::OpenAi, "gpt-4o", Some(KEY)), |_| {
        Reply::Answer("The robot is pushing the block. It looks fine to me.".into())
    });
    let config = make_config("openai", "gpt-4o", &server.url("/v1"), "");
    let record = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames(), None).unwrap();
    assert_eq!((record.state, record.counts_as_failure), (VlmState::Unparsable, true), "default: counts as failure");
    let config = config_with_ignore(&server);
    let record = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames(), None).unwrap();
    assert_eq!((record.state, record.counts_as_failure), (VlmState::Unparsable, false));
    assert!(record.answers[0].text.is_some());
}

fn config_with_ignore(server: &MockServer) -> VlmConfig {
    make_config("openai", "gpt-4o", &server.url("/v1"), "[task]\nunparsable = \"ignore\"\n")
}

#[test]
fn the_key_never_shows_in_errors_debug_or_records() {
    // A server that echoes the key back in its error, as real APIs do with partial keys.
    let server =
        MockServer::start(Expect::new(Api::OpenAi, "gpt-4o", Some("another-key")), |_| Reply::Answer("x".into()));
    let config = make_config("openai", "gpt-4o", &server.url("/v1"), "");
    let record = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames(), None).unwrap();
    assert_eq!(record.state, VlmState::Unavailable);
    let echoing = MockServer::start(Expect::new(Api::OpenAi, "gpt-4o", Some(KEY)), |_| Reply::Error {
        status: 401,
        message: format!("Incorrect API key provided: {KEY}."),
        retry_after: None,
    });
    let config = make_config("openai", "gpt-4o", &echoing.url("/v1"), "");
    let record = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames(), None).unwrap();
    let json = serde_json::to_string(&record).unwrap();
    assert!(json.contains("Incorrect API key provided: <redacted>"), "{json}");
    assert!(!json.contains(KEY) && !format!("{record:?}").contains(KEY) && !format!("{config:?}").contains(KEY));
    // Gemini's query-parameter key stays out of connection errors (the URL is dropped from them).
    let mut config = make_config("gemini", "gemini-2.5-pro", "http://127.0.0.1:9", "");
    config.provider.gemini_key_in = sentinel_vlm::config::GeminiKeyIn::Query;
    config.retry.retries = 0;
    let record = ask_once_with_key(&config, key(), &info(ReferenceFrames::default()), &frames(), None).unwrap();
    let error = record.answers[0].error.clone().unwrap();
    assert!(error.contains("connection failed") && !error.contains(KEY), "{error}");
}

#[test]
fn every_config_example_in_the_docs_is_valid() {
    let doc = include_str!("../../../docs/vlm.md");
    let examples: Vec<&str> = doc.split("```toml\n").skip(1).map(|rest| rest.split("```").next().unwrap()).collect();
    assert!(examples.len() >= 6, "found {} examples", examples.len());
    for example in examples {
        if let Err(error) = VlmConfig::from_toml_str(example) {
            panic!("docs/vlm.md example does not load: {error}\n{example}");
        }
    }
}

#[test]
fn the_shipped_config_is_a_valid_keyless_local_server() {
    let config = VlmConfig::from_toml_str(include_str!("../../../config/vlm.toml")).unwrap();
    assert_eq!(config.provider.kind, sentinel_vlm::config::ProviderKind::OpenaiCompatible);
    assert_eq!(config.provider.base_url(), "http://localhost:8000/v1");
    assert_eq!(config.provider.api_key_env, None);
    assert_eq!(config.provider.api_key().unwrap(), None);
}
