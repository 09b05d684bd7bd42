//! The live monitor: schedules, the per-episode and global limits, the budget, and a caller that
//! is never blocked, with requests counted at a local server.

mod mock;

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use mock::{Api, Expect, MockServer, Reply, answer, red_blue_frame, wait_for};
use sentinel_vlm::{
    ApiKey, EpisodeInfo, ReferenceFrames, VlmConfig, VlmEpisodeMonitor, VlmError, VlmMonitor, VlmState,
};

const KEY: &str = "sk-monitor-test-key";
const LONG: Duration = Duration::from_secs(30);

fn start_monitor(server: &MockServer, extra: &str) -> VlmMonitor {
    let text = format!(
        "[provider]\nkind = \"openai\"\nmodel = \"gpt-4o\"\nbase_url = \"{}\"\napi_key_env = \"UNUSED_IN_TESTS\"\n\
         [retry]\ntimeout_s = 10\nretries = 0\n{extra}",
        server.url("/v1")
    );
    let config = VlmConfig::from_toml_str(&text).unwrap();
    VlmMonitor::start_with_key(config, Some(ApiKey::new(KEY))).unwrap()
}

/// An episode of 10 s at 10 Hz with k = 5.
fn begin(monitor: &VlmMonitor) -> VlmEpisodeMonitor {
    monitor
        .begin(EpisodeInfo {
            task: "pusht".into(),
            description: "push the T-shaped block onto the target".into(),
            time_limit_s: 10.0,
            rate_hz: 10.0,
            k: 5,
            references: Arc::new(ReferenceFrames::default()),
        })
        .unwrap()
}

fn ok_server() -> MockServer {
    MockServer::start(Expect::new(Api::OpenAi, "gpt-4o", Some(KEY)), |_| {
        Reply::Answer(answer("Overall assessment: ok"))
    })
}

/// Runs steps 0..=last with a frame and a tick each, letting every started query finish before the
/// next step (so the schedule, not the one-in-flight rule, decides the count).
fn run_episode(episode: &VlmEpisodeMonitor, last: i64) -> Vec<i64> {
    let mut fired = Vec::new();
    for step in 0..=last {
        episode.frame(step, red_blue_frame()).unwrap();
        if episode.tick(step) {
            fired.push(step);
            wait_for("the query to finish", LONG, || !episode.status().in_flight);
        }
    }
    fired
}

#[test]
fn fractions_schedule_asks_at_half_and_end_of_the_time_limit() {
    let server = ok_server();
    let monitor = start_monitor(&server, "");
    let episode = begin(&monitor);
    assert_eq!(episode.status().state, VlmState::None);
    assert_eq!(run_episode(&episode, 120), vec![50, 100]);
    server.assert_no_problems();
    assert_eq!(server.count(), 2);
    let answers = episode.answers();
    assert_eq!(answers.iter().map(|r| r.time_s).collect::<Vec<_>>(), vec![5.0, 10.0]);
    assert_eq!(answers[0].video_steps, vec![0, 5, 10, 15, 20, 25, 30, 35, 40, 45, 50]);
    let seen = server.seen();
    assert!(seen[0].texts[0].contains("The current elapsed time is 5 seconds"));
    assert!(seen[1].texts[0].contains("The current elapsed time is 10 seconds"));
    let status = episode.status();
    assert_eq!((status.state, status.queries, status.calls, status.answered_at_s), (VlmState::Ok, 2, 2, Some(10.0)));
    assert!(!status.alarm);
}

#[test]
fn every_seconds_schedule() {
    let server = ok_server();
    let monitor = start_monitor(&server, "[task]\nschedule = { every_seconds = 2.0 }\n");
    let episode = begin(&monitor);
    assert_eq!(run_episode(&episode, 100), vec![20, 40, 60, 80, 100]);
    assert_eq!(server.count(), 5);
}

#[test]
fn nu_thins_the_video_to_every_other_chunk() {
    let server = ok_server();
    let monitor = start_monitor(&server, "[task]\nnu = 2\nschedule = { fractions = [0.47] }\n");
    let episode = begin(&monitor);
    run_episode(&episode, 60);
    assert_eq!(episode.answers()[0].video_steps, vec![0, 10, 20, 30, 40, 47]);
    assert_eq!(server.seen()[0].images, 6);
}

#[test]
fn the_budget_caps_calls_per_episode() {
    let server = ok_server();
    let monitor = start_monitor(&server, "[task]\nschedule = \"every_query\"\ncalls_per_episode = 3\n");
    let episode = begin(&monitor);
    assert_eq!(run_episode(&episode, 50).len(), 3);
    assert_eq!(server.count(), 3);
    assert_eq!(episode.status().calls, 3);

    // An ensemble of two prompts costs two calls a query: a budget of 5 allows two queries.
    let server = ok_server();
    let monitor = start_monitor(
        &server,
        "[task]\nschedule = \"every_query\"\ncalls_per_episode = 5\nvariants = [\"video_qa\", \"image_qa\"]\n",
    );
    let episode = begin(&monitor);
    assert_eq!(run_episode(&episode, 50).len(), 2);
    assert_eq!(server.count(), 4);
}

#[test]
fn one_request_in_flight_per_episode() {
    let server = MockServer::start(Expect::new(Api::OpenAi, "gpt-4o", Some(KEY)), |_| {
        Reply::Delayed(Duration::from_millis(150), Box::new(Reply::Answer(answer("Overall assessment: ok"))))
    });
    let monitor = start_monitor(&server, "[task]\nschedule = \"every_query\"\ncalls_per_episode = 1000\n");
    let episode = begin(&monitor);
    for step in 0..100 {
        episode.frame(step, red_blue_frame()).unwrap();
        episode.tick(step);
        std::thread::sleep(Duration::from_millis(5));
    }
    wait_for("the last query", LONG, || !episode.status().in_flight);
    assert!(server.count() >= 1);
    assert!(server.count() < 100, "ticks while a request is in flight start nothing");
    assert_eq!(server.state.max_in_flight.load(Ordering::SeqCst), 1);
    assert_eq!(episode.status().queries as usize, server.count());
}

#[test]
fn global_concurrency_limit_over_episodes() {
    let server = MockServer::start(Expect::new(Api::OpenAi, "gpt-4o", Some(KEY)), |_| {
        Reply::Delayed(Duration::from_millis(100), Box::new(Reply::Answer(answer("Overall assessment: ok"))))
    });
    let monitor = start_monitor(&server, "[limits]\nmax_concurrent = 2\n[task]\nschedule = \"every_query\"\n");
    let episodes: Vec<VlmEpisodeMonitor> = (0..5).map(|_| begin(&monitor)).collect();
    for episode in &episodes {
        episode.frame(0, red_blue_frame()).unwrap();
        assert!(episode.tick(0));
    }
    wait_for("every episode's answer", LONG, || episodes.iter().all(|e| e.status().state == VlmState::Ok));
    assert_eq!(server.count(), 5);
    assert!(server.state.max_in_flight.load(Ordering::SeqCst) <= 2);
}

#[test]
fn requests_per_minute_limit_over_episodes() {
    let server = ok_server();
    let monitor = start_monitor(&server, "[limits]\nrequests_per_minute = 2\n[task]\nschedule = \"every_query\"\n");
    let episodes: Vec<VlmEpisodeMonitor> = (0..3).map(|_| begin(&monitor)).collect();
    for episode in &episodes {
        episode.frame(0, red_blue_frame()).unwrap();
        assert!(episode.tick(0));
    }
    wait_for("two answers", LONG, || episodes.iter().filter(|e| e.status().state == VlmState::Ok).count() == 2);
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(server.count(), 2, "the third request waits for the next minute");
    let waiting: Vec<_> = episodes.iter().map(|e| e.status()).filter(|s| s.state != VlmState::Ok).collect();
    assert_eq!(waiting.len(), 1);
    assert!(waiting[0].in_flight && waiting[0].state == VlmState::Pending);
}

#[test]
fn a_failure_latches_the_alarm_with_its_time() {
    let server = MockServer::start(Expect::new(Api::OpenAi, "gpt-4o", Some(KEY)), |seen| {
        Reply::Answer(answer(if seen.index == 0 {
            "Overall assessment: ok"
        } else {
            "Overall assessment: **failure**"
        }))
    });
    let monitor = start_monitor(&server, "[task]\nschedule = { fractions = [0.3, 0.6, 0.9] }\n");
    let episode = begin(&monitor);
    run_episode(&episode, 100);
    let status = episode.status();
    assert_eq!((status.state, status.alarm, status.alarm_at_s), (VlmState::Failure, true, Some(6.0)));
    assert_eq!(
        episode.answers().iter().map(|r| r.state).collect::<Vec<_>>(),
        vec![VlmState::Ok, VlmState::Failure, VlmState::Failure]
    );
}

#[test]
fn unparsable_answers_are_flagged() {
    let server =
        MockServer::start(Expect::new(Api::OpenAi, "gpt-4o", Some(KEY)), |_| Reply::Answer("I cannot tell.".into()));
    let monitor = start_monitor(&server, "[task]\nschedule = { fractions = [0.5] }\n");
    let episode = begin(&monitor);
    run_episode(&episode, 60);
    let status = episode.status();
    assert_eq!((status.state, status.alarm, status.unparsable_answers), (VlmState::Unparsable, true, 1));
    assert_eq!(u32::from(status.state), 5);
}

#[test]
fn the_caller_is_never_blocked_by_a_hanging_server() {
    let server = MockServer::start(Expect::new(Api::OpenAi, "gpt-4o", Some(KEY)), |_| Reply::Hang);
    // timeout_s = 10 s of the base config keeps the request hanging through the loop.
    let monitor = start_monitor(&server, "");
    let episode = begin(&monitor);
    let frame = red_blue_frame();
    for step in 0..=2000 {
        episode.frame(step, frame.clone()).unwrap();
        episode.tick(step);
        let status = episode.status();
        if step >= 50 {
            assert!(status.in_flight);
            assert_eq!(status.state, VlmState::Pending);
        }
        let _ = episode.answers();
    }
    wait_for("the request to reach the server", LONG, || server.count() == 1);
    assert_eq!(server.count(), 1);
    episode.end();
    assert!(!episode.tick(3000));
    // Dropping the monitor with a request in flight returns at once too.
    drop(monitor);
}

#[test]
fn ended_episodes_ask_nothing() {
    let server = ok_server();
    let monitor = start_monitor(&server, "[task]\nschedule = \"every_query\"\n");
    let episode = begin(&monitor);
    episode.frame(0, red_blue_frame()).unwrap();
    episode.end();
    assert!(!episode.tick(0));
    episode.frame(1, red_blue_frame()).unwrap();
    assert!(!episode.tick(1));
    assert_eq!(server.count(), 0);
}

#[test]
fn a_tick_without_frames_waits_for_one() {
    let server = ok_server();
    let monitor = start_monitor(&server, "[task]\nschedule = \"every_query\"\n");
    let episode = begin(&monitor);
    assert!(!episode.tick(0));
    episode.frame(1, red_blue_frame()).unwrap();
    assert!(episode.tick(1));
    wait_for("the answer", LONG, || episode.status().state == VlmState::Ok);
}

#[test]
fn bad_episodes_and_frames_are_typed_errors() {
    let server = ok_server();
    let monitor = start_monitor(&server, "[tasks.cover]\nvariants = [\"video_qa\", \"video_qa_success_video\"]\n");
    let info = |task: &str, description: &str, time_limit_s: f64| EpisodeInfo {
        task: task.into(),
        description: description.into(),
        time_limit_s,
        rate_hz: 10.0,
        k: 4,
        references: Arc::new(ReferenceFrames::default()),
    };
    assert!(matches!(monitor.begin(info("cover", "cover the box", 10.0)), Err(VlmError::MissingReference { .. })));
    assert!(matches!(monitor.begin(info("pusht", "  ", 10.0)), Err(VlmError::Episode { field: "description", .. })));
    assert!(matches!(
        monitor.begin(info("pusht", "push", f64::NAN)),
        Err(VlmError::Episode { field: "time_limit_s", .. })
    ));
    let episode = monitor.begin(info("pusht", "push", 10.0)).unwrap();
    episode.frame(5, red_blue_frame()).unwrap();
    assert!(episode.frame(5, red_blue_frame()).is_err());
}

#[test]
fn start_reads_the_key_from_the_named_variable() {
    let text = "[provider]\nkind = \"anthropic\"\nmodel = \"claude\"\napi_key_env = \"SENTINEL_VLM_TEST_NEVER_SET\"\n";
    let error = VlmMonitor::start(VlmConfig::from_toml_str(text).unwrap()).unwrap_err();
    assert!(matches!(&error, VlmError::MissingApiKey { env } if env == "SENTINEL_VLM_TEST_NEVER_SET"), "{error}");
    let server = ok_server();
    let monitor = start_monitor(&server, "");
    assert!(!format!("{monitor:?}").contains(KEY));
}
