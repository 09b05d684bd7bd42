//! `sentinel vlm EPISODE --at SECONDS` against a local server speaking (and checking) the
//! OpenAI Chat Completions format.

// The VLM crate's local provider server (its tests' one allowed double: a paid cloud API).
#[path = "../../daemon/vlm/tests/mock/mod.rs"]
mod mock;

use std::process::Command;

use mock::{Api, Expect, MockServer, Reply, answer, red_blue_frame};
use sentinel_core::episode::{Episode, EpisodeMeta, Frames};
use sentinel_vlm::{VlmQueryRecord, VlmState};

/// `sentinel vlm`, ready for its arguments.
fn sentinel_vlm() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_sentinel"));
    cmd.arg("vlm");
    cmd
}

const MODEL: &str = "llava-test";

/// A recorded episode of 20 steps at 10 Hz (k = 2) with a frame per step.
fn recorded_episode(dir: &std::path::Path) {
    let mut meta = EpisodeMeta::new("pusht", 4, 2, 1, 10.0);
    meta.description = Some("push the T-shaped block onto the target".into());
    meta.time_limit_s = Some(20.0);
    meta.success = Some(false);
    let frame = red_blue_frame();
    let steps: Vec<i64> = (0..20).collect();
    let pixels: Vec<u8> = steps.iter().flat_map(|_| frame.pixels().iter().copied()).collect();
    let frames = Frames { height: frame.height(), width: frame.width(), pixels, steps };
    let episode = Episode {
        meta,
        batch: 2,
        queries: 10,
        actions: vec![0.0; 10 * 2 * 4],
        executed: None,
        scalars: None,
        frames: Some(frames),
    };
    episode.save_atomic(dir).unwrap();
}

fn config(server: &MockServer, dir: &std::path::Path) -> std::path::PathBuf {
    let path = dir.join("vlm.toml");
    std::fs::write(
        &path,
        format!(
            "[provider]\nkind = \"openai_compatible\"\nbase_url = \"{}\"\nmodel = \"{MODEL}\"\n[retry]\ntimeout_s = 30\nretries = 0\n",
            server.url("/v1")
        ),
    )
    .unwrap();
    path
}

#[test]
fn asks_about_a_recorded_episode_and_prints_answer_and_verdict() {
    let server = MockServer::start(Expect::new(Api::OpenAi, MODEL, None), |_| {
        Reply::Answer(answer("Overall Assessment: **FAILURE**"))
    });
    let tmp = tempfile::tempdir().unwrap();
    let episode = tmp.path().join("ep");
    recorded_episode(&episode);
    let config = config(&server, tmp.path());
    let run = |extra: &[&str]| {
        let out = sentinel_vlm().arg(&episode).arg("--config").arg(&config).args(extra).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8(out.stdout).unwrap()
    };
    let text = run(&["--at", "1.0"]);
    assert!(text.contains("Analysis: 12 out of 30 seconds have passed."), "{text}");
    assert!(text.contains("verdict: failure (counts as failure"), "{text}");
    assert!(text.contains("t = 1.00 s (step 10)"), "{text}");
    let record: VlmQueryRecord = serde_json::from_str(&run(&["--at", "0.5", "--json"])).unwrap();
    assert_eq!((record.step, record.state), (5, VlmState::Failure));
    assert_eq!(record.video_steps, vec![0, 2, 4, 5], "I_0, I_k, I_2k and the newest frame");
    let seen = server.seen();
    assert_eq!(seen.len(), 2);
    let prompt = seen[0].texts.join("\n");
    assert!(prompt.contains("push the T-shaped block onto the target") && prompt.contains("up to 20 seconds"));
    assert!(prompt.contains("elapsed time is 1 seconds"), "{prompt}");
    server.assert_no_problems();
}

#[test]
fn refuses_an_episode_without_frames_naming_it() {
    let server = MockServer::start(Expect::new(Api::OpenAi, MODEL, None), |_| Reply::Hang);
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("no-frames");
    let mut meta = EpisodeMeta::new("pusht", 4, 2, 1, 10.0);
    meta.time_limit_s = Some(20.0);
    Episode { meta, batch: 2, queries: 1, actions: vec![0.0; 8], executed: None, scalars: None, frames: None }
        .save_atomic(&dir)
        .unwrap();
    let out = sentinel_vlm().arg(&dir).arg("--config").arg(config(&server, tmp.path())).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no frames") && err.contains("no-frames"), "{err}");
    assert_eq!(server.count(), 0);
}

#[test]
fn a_missing_default_config_is_named_with_the_way_out() {
    let tmp = tempfile::tempdir().unwrap();
    let episode = tmp.path().join("ep");
    recorded_episode(&episode);
    // No --config, run where there is no config/vlm.toml.
    let out = sentinel_vlm().arg(&episode).current_dir(tmp.path()).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("config/vlm.toml") && err.contains("--config FILE"), "{err}");
}
