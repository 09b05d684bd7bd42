//! The VLM monitor inside a real `sentineld`: frames and checks from a real client, a local
//! server speaking (and checking) the OpenAI Chat Completions format in place of the paid API.

mod common;
#[path = "../vlm/tests/mock/mod.rs"]
mod mock;

use std::time::Duration;

use common::{DaemonProcess, recorded_episodes, test_batch, wait_until};
use mock::{Api, Expect, MockServer, Reply, answer, red_blue_frame};
use sentinel_client::{ClientError, ConnectOptions, Episode, EpisodeSpec, Monitor, Verdict};
use sentinel_core::vlm::{VlmRecord, VlmState};
use sentinel_core::wire::vlm_status;

const LONG: Duration = Duration::from_secs(60);
const MODEL: &str = "qwen2.5-vl-test";
const DESCRIPTION: &str = "push the gray T-shaped block onto the green T-shaped target";

/// A daemon whose VLM monitor asks `server` (a keyless OpenAI-compatible server) with `task_toml`
/// as the `[task]` table, and `daemon_vlm` added to its `[vlm]` section.
fn daemon_with_vlm(
    name: &str,
    server: &MockServer,
    task_toml: &str,
    retry_toml: &str,
    daemon_vlm: &str,
) -> DaemonProcess {
    let vlm = common::openai_vlm_toml(&server.url("/v1"), MODEL, "", retry_toml, task_toml);
    DaemonProcess::start_with_vlm(name, &vlm, &format!("[vlm]\n{daemon_vlm}\n"))
}

fn connect(daemon: &DaemonProcess) -> Monitor {
    Monitor::connect(ConnectOptions { timeout: Duration::from_secs(10), ..ConnectOptions::with_prefix(&daemon.prefix) })
        .expect("connects")
}

fn spec(task: &str) -> EpisodeSpec {
    EpisodeSpec {
        description: DESCRIPTION.into(),
        time_limit_s: Some(30.0),
        rate_hz: Some(10.0),
        ..EpisodeSpec::new(task, 16, 8, 8, 2)
    }
}

/// One query: a frame at its step (q * k), then the check.
fn frame_and_check(episode: &mut Episode, q: usize) -> Result<Verdict, ClientError> {
    let frame = red_blue_frame();
    episode.frame(q as u64 * 8, frame.height(), frame.width(), 3, frame.pixels())?;
    episode.check_slice(&test_batch(7, q, 8, 16, 2, None), None, &[])
}

/// Checks until the VLM's failure shows in a verdict (the answer arrives on the monitor's threads).
fn run_until_vlm_failure(episode: &mut Episode) -> (usize, Verdict) {
    let mut q = episode.next_query() as usize;
    let mut last = None;
    wait_until(LONG, "a verdict carrying the VLM's failure", || {
        let v = frame_and_check(episode, q).expect("checks keep being answered");
        q += 1;
        let done = v.vlm_status == vlm_status::FAILURE;
        last = Some(v);
        if !done {
            std::thread::sleep(Duration::from_millis(30));
        }
        done
    });
    (q, last.unwrap())
}

#[test]
fn vlm_failure_reaches_verdicts_the_combined_alarm_the_client_and_the_recording() {
    let server = MockServer::start(Expect::new(Api::OpenAi, MODEL, None), |_| {
        Reply::Answer(answer("**Overall assessment:** failure"))
    });
    let daemon = daemon_with_vlm(
        "vlm-failure",
        &server,
        "schedule = { every_seconds = 1.0 }\ncalls_per_episode = 2",
        "timeout_s = 30\nretries = 0",
        "combine = \"or\"\n[vlm.tasks.pusht_and]\ncombine = \"and\"",
    );
    let monitor = connect(&daemon);

    // "or": the VLM's failure alone raises the combined alarm (the task is uncalibrated, so STAC never does).
    let mut episode = monitor.begin(spec("pusht_or")).unwrap();
    let first = frame_and_check(&mut episode, 0).unwrap();
    assert!(first.vlm_monitored() && first.vlm_status == vlm_status::NONE && !first.alarm(), "{first:?}");
    assert!(first.uncalibrated());
    let (queries, verdict) = run_until_vlm_failure(&mut episode);
    // The schedule fires at t = 1.0 s, the first query at or after it: q = 2 (t = 1.6 s).
    assert!(queries > 2, "asked at query 2 or later, got the answer at {queries}");
    assert!(verdict.vlm_alarm() && verdict.alarm(), "VLM failure OR nothing = alarm: {verdict:?}");
    assert!(verdict.vlm_answer_unix_ns > 0);
    let next = frame_and_check(&mut episode, queries).unwrap();
    assert!(next.vlm_alarm() && next.alarm(), "the VLM alarm is latched");

    let answers = episode.vlm_answers().expect("the client fetches the answers");
    assert!(answers.open);
    assert_eq!(answers.record.status.state, VlmState::Failure);
    let text = answers.latest_text().expect("an answer text");
    assert!(text.contains("**Overall assessment:** failure") && text.contains("Questions:"), "{text}");
    let asked = &answers.record.queries[0];
    assert!((asked.time_s - 1.6).abs() < 1e-9 && asked.step == 16 && asked.counts_as_failure, "{asked:?}");
    episode.end(Some(false)).unwrap();
    let after = episode.vlm_answers().expect("answers of a recently ended episode");
    assert!(!after.open && after.record.queries.len() >= answers.record.queries.len());

    // "and": the same failure does not raise the alarm without STAC's.
    let mut episode = monitor.begin(spec("pusht_and")).unwrap();
    let (_, verdict) = run_until_vlm_failure(&mut episode);
    assert!(verdict.vlm_alarm() && !verdict.alarm(), "VLM failure AND no STAC alarm = no alarm: {verdict:?}");
    episode.end(Some(false)).unwrap();

    // The recording holds vlm.json with the full answer.
    let rec = daemon.recordings();
    wait_until(LONG, "the recording with vlm.json", || {
        recorded_episodes(&rec, "pusht_or").first().is_some_and(|d| d.join("vlm.json").is_file())
    });
    let dir = recorded_episodes(&rec, "pusht_or").remove(0);
    let record = VlmRecord::load(&dir).unwrap().expect("vlm.json");
    assert_eq!(record.task, "pusht_or");
    assert_eq!(record.first_failure_s(), Some(1.6));
    let first = &record.queries[0];
    assert_eq!(first.state, VlmState::Failure);
    assert_eq!(first.answers[0].model, MODEL);
    assert!(first.answers[0].text.as_deref().unwrap().contains("Analysis: 12 out of 30 seconds"));
    // The video: I_0, I_8 and the newest frame by then (step 16, unless its frame was drained
    // after the check).
    assert!(
        first.video_steps.first() == Some(&0) && first.video_steps.last() >= Some(&8),
        "{first:?}\n{}",
        daemon.log()
    );

    // The prompt carried the episode's description, time limit and time.
    let seen = server.seen();
    assert!(!seen.is_empty());
    let prompt = seen[0].texts.join("\n");
    assert!(
        prompt.contains(DESCRIPTION) && prompt.contains("30 seconds") && prompt.contains("1.6 seconds"),
        "{prompt}"
    );
    assert_eq!(seen[0].images, first.video_steps.len(), "one image per video frame");
    server.assert_no_problems();
}

#[test]
fn checks_keep_coming_while_the_vlm_server_hangs() {
    let server = MockServer::start(Expect::new(Api::OpenAi, MODEL, None), |_| Reply::Hang);
    let daemon = daemon_with_vlm("vlm-hang", &server, "schedule = \"every_query\"", "timeout_s = 600\nretries = 0", "");
    let monitor = Monitor::connect(ConnectOptions::with_prefix(&daemon.prefix)).expect("connects");
    let mut episode = monitor.begin(spec("pusht")).unwrap();
    for q in 0..60 {
        // Every check is answered within the client's (default, 2 s) timeout, or this fails.
        let v = frame_and_check(&mut episode, q).unwrap_or_else(|e| panic!("check {q}: {e}"));
        assert!(v.vlm_monitored());
        assert!(
            v.vlm_status == vlm_status::PENDING || (q <= 1 && v.vlm_status == vlm_status::NONE),
            "query {q}: {}",
            v.vlm_status
        );
    }
    wait_until(LONG, "the hanging request to reach the server", || server.count() >= 1);
    assert_eq!(server.count(), 1, "one request in flight per episode, never more");
    episode.end(None).unwrap();
    // A VLM-less begin (no description) is served with STAC alone.
    let mut plain = monitor.begin(EpisodeSpec::new("pusht", 16, 8, 8, 2)).unwrap();
    let v = plain.check_slice(&test_batch(1, 0, 8, 16, 2, None), None, &[]).unwrap();
    assert!(!v.vlm_monitored() && v.vlm_status == vlm_status::DISABLED);
    assert!(plain.vlm_answers().is_err(), "no VLM answers for an episode the VLM does not watch");
}
