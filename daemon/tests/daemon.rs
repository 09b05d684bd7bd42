//! Integration tests: the real `sentineld` binary with real client processes.

mod common;

use std::time::{Duration, Instant};

use common::*;
use sentinel_client::{ClientError, ConnectOptions, EpisodeSpec, Monitor, query_status};
use sentinel_core::episode::Episode;
use sentinel_core::score::{Detector, EpisodeScorer, ScoreOptions};
use sentinel_core::stac::StacSettings;
use sentinel_core::wire::{
    CheckHeader, ControlRequest, ErrorCode, MAX_DETECTORS, PROTOCOL_VERSION, check_flags, detector, encode_text,
    error_code, op,
};

fn connect(prefix: &str) -> Monitor {
    Monitor::connect(ConnectOptions { timeout: Duration::from_secs(10), ..ConnectOptions::with_prefix(prefix) })
        .expect("connects to the test daemon")
}

fn verdict_json(v: &sentinel_core::wire::Verdict) -> serde_json::Value {
    serde_json::json!({
        "episode_id": v.episode_id, "query": v.query_index,
        "values": v.values.to_vec(), "scores": v.scores.to_vec(),
        "mask": v.detector_mask, "alarm": v.alarm(), "uncalibrated": v.uncalibrated(),
    })
}

/// Client mode of this binary (run by `spawn_client`, ignored otherwise).
#[test]
#[ignore = "run as a client process by the other tests"]
fn client_process() {
    let Ok(plan) = std::env::var("SENTINEL_TEST_CLIENT") else { return };
    let plan: ClientPlan = serde_json::from_str(&plan).unwrap();
    let monitor = connect(&plan.prefix);
    let mut episode = monitor
        .begin(EpisodeSpec::new(&plan.task, plan.horizon, plan.exec, plan.batch, plan.action_dim))
        .expect("begin");
    let mut out = String::new();
    for q in 0..plan.queries {
        if plan.hang_after == Some(q) {
            std::fs::write(&plan.out, &out).unwrap();
            println!("READY");
            std::thread::sleep(Duration::from_secs(120));
        }
        let data = test_batch(plan.seed, q, plan.batch, plan.horizon, plan.action_dim, None);
        let mut buffer = episode.loan(false).unwrap();
        buffer.batch_mut().copy_from_slice(&data);
        let v = episode.check(buffer).expect("check");
        out.push_str(&verdict_json(&v).to_string());
        out.push('\n');
    }
    episode.end(Some(true)).expect("end");
    std::fs::write(&plan.out, out).unwrap();
}

/// The body of a calibration file; [`calibration`] seals it (`[end]` table with its CRC-32).
const CALIBRATION: &str = r#"format = "sentinel.calibration.v2"
task = "itest"
delta = 0.05
quantile = "conformal"
episodes = 50
[stac]
mmd_gamma = "median"
kde_bandwidth = "max_eig"
mask = [0, 2]
alarm = ["stac_mmd"]
[thresholds]
stac_mmd = 0.3
temporal_min = 0.001
"#;

fn calibration() -> String {
    sentinel_core::calibration::seal(CALIBRATION)
}

#[test]
fn full_episode_verdicts_equal_offline_rescore_of_the_recording() {
    verdicts_equal_offline_rescore("full", "");
}

#[test]
fn without_the_precompute_verdicts_equal_offline_rescore_too() {
    // Every check then takes the full path (the default prepares in idle loop time).
    verdicts_equal_offline_rescore("full-noprep", "[compute]\nprecompute = false\n");
}

/// One 12-query episode with a drift at query 6 through a daemon run with `extra` config: the
/// verdicts equal the offline re-score of its recording (1e-9), alarms included.
fn verdicts_equal_offline_rescore(tag: &str, extra: &str) {
    let daemon = DaemonProcess::start(tag, extra);
    std::fs::write(daemon.calibrations().join("itest.toml"), calibration()).unwrap();
    // The daemon polls the folder every 0.2 s; begin only once it is calibrated.
    let monitor = connect(&daemon.prefix);
    let (b, h, k, a) = (24, 8, 4, 3);
    let mut spec = EpisodeSpec::new("itest", h, k, b, a);
    spec.description = "push the block".into();
    spec.time_limit_s = Some(30.0);
    spec.rate_hz = Some(10.0);
    spec.scalars = vec!["entropy".into()];
    let mut episode = None;
    wait_until(Duration::from_secs(10), "the calibration to load", || {
        let e = monitor.begin(spec.clone()).unwrap();
        if e.uncalibrated() {
            drop(e);
            false
        } else {
            episode = Some(e);
            true
        }
    });
    let mut episode = episode.unwrap();
    let queries = 12;
    let mut verdicts = Vec::new();
    for q in 0..queries {
        let data = test_batch(1, q, b, h, a, Some(6));
        let executed: Vec<f32> = data[..h * a].to_vec();
        let v = episode.check_slice(&data, Some(&executed), &[0.25 * q as f32 - 1.0]).unwrap();
        assert_eq!((v.query_index, v.error), (q as u64, 0));
        episode.frame(q as u64 * 4, 4, 5, 3, &[q as u8; 60]).unwrap();
        verdicts.push(v);
    }
    // Raw compute figures of this (debug) build, for the record.
    let mut compute: Vec<f64> = verdicts.iter().map(|v| v.compute_us).collect();
    compute.sort_by(f64::total_cmp);
    eprintln!(
        "compute us (debug build, B={b}): median {:.0}, max {:.0}",
        compute[compute.len() / 2],
        compute[compute.len() - 1]
    );
    episode.end(Some(true)).unwrap();

    // Earlier uncalibrated probe episodes are recorded too (aborted = false, 0 queries), maybe
    // first: wait for ours.
    let mut recorded: Vec<Episode> = Vec::new();
    wait_until(Duration::from_secs(10), "the recording", || {
        let dirs = recorded_episodes(&daemon.recordings(), "itest");
        recorded = dirs.iter().map(|d| Episode::load(d).unwrap()).collect();
        recorded.iter().any(|e| e.queries == queries)
    });
    let rec = recorded.iter().find(|e| e.queries == queries).expect("the 12-query episode");
    assert_eq!(rec.meta.success, Some(true));
    assert!(!rec.meta.aborted);
    assert_eq!((rec.batch, rec.meta.h, rec.meta.k, rec.meta.action_dim), (b, h, k, a));
    assert_eq!(rec.meta.description.as_deref(), Some("push the block"));
    assert_eq!(rec.meta.scalars, vec!["entropy".to_string()]);
    let frames = rec.frames.as_ref().expect("frames recorded");
    assert_eq!((frames.len(), frames.height, frames.width), (queries, 4, 5), "steps {:?}", frames.steps);
    assert_eq!(frames.steps, (0..queries as i64).map(|q| 4 * q).collect::<Vec<_>>());
    assert_eq!(frames.frame(frames.len() - 1), &[11u8; 60][..]);

    let options = ScoreOptions { settings: StacSettings::default(), mask: Some(vec![0, 2]), samples: None, seed: 0 };
    let scores = EpisodeScorer::new().score(rec, &options).unwrap();
    let slots = [
        (Detector::StacMmd, detector::STAC_MMD),
        (Detector::StacKlForward, detector::STAC_KL_FORWARD),
        (Detector::StacKlReverse, detector::STAC_KL_REVERSE),
        (Detector::TemporalMin, detector::TEMPORAL_MIN),
        (Detector::OutputVariance, detector::OUTPUT_VARIANCE),
        (Detector::Scalar("entropy".into()), detector::SCALAR_BASE),
    ];
    let close = |x: f64, y: f64| (x - y).abs() <= 1e-9 * x.abs().max(y.abs()).max(1.0);
    for (det, slot) in &slots {
        for (q, verdict) in verdicts.iter().enumerate() {
            let (online_v, offline_v) = (verdict.values[*slot], scores.values[det][q]);
            let (online_s, offline_s) = (verdict.scores[*slot], scores.scores[det][q]);
            assert!(close(online_v, offline_v), "{det} q{q}: daemon {online_v} vs offline {offline_v}");
            assert!(close(online_s, offline_s), "{det} q{q}: daemon score {online_s} vs offline {offline_s}");
        }
    }
    for (q, v) in verdicts.iter().enumerate().skip(1) {
        assert!(close(v.mmd_gamma, scores.gamma[q]) && close(v.kde_bandwidth, scores.bandwidth[q]));
    }
    // Alarms: conformal (>) on the calibrated detectors, combined alarm from stac_mmd only.
    let mut alarmed = 0;
    for v in &verdicts {
        assert!(!v.uncalibrated());
        assert_eq!(v.thresholds[detector::STAC_MMD], 0.3);
        assert!(v.thresholds[detector::STAC_KL_FORWARD].is_infinite());
        assert_eq!(v.alarm(), v.scores[detector::STAC_MMD] > 0.3);
        assert_eq!(v.detector_alarm(detector::TEMPORAL_MIN), v.scores[detector::TEMPORAL_MIN] > 0.001);
        assert_eq!(v.alarm_detectors, 1 << detector::STAC_MMD);
        alarmed += v.alarm() as usize;
    }
    assert!(alarmed > 0 && alarmed < queries, "the drift at query 6 raises the alarm ({alarmed} alarms)");
    let mmd: Vec<f64> = verdicts.iter().map(|v| v.scores[detector::STAC_MMD]).collect();
    assert!(!verdicts[5].alarm() && verdicts[6].alarm(), "cumulative MMD {mmd:?}");
}

#[test]
fn uncalibrated_tasks_get_scores_and_never_alarm() {
    let daemon = DaemonProcess::start("uncal", "");
    let monitor = connect(&daemon.prefix);
    let mut episode = monitor.begin(EpisodeSpec::new("nobody_calibrated_this", 8, 4, 16, 2)).unwrap();
    assert!(episode.uncalibrated());
    for q in 0..8 {
        let v = episode.check_slice(&test_batch(2, q, 16, 8, 2, Some(3)), None, &[]).unwrap();
        assert!(v.uncalibrated() && !v.alarm() && v.alarm_mask == 0);
        assert!(v.thresholds.iter().all(|t| t.is_infinite()));
        if q > 3 {
            assert!(v.scores[detector::STAC_MMD] > 0.0);
        }
        assert_eq!(v.detector_mask & (1 << detector::TEMPORAL_MIN), 0, "no executed chunk sent");
    }
}

#[test]
fn sixteen_client_processes_and_sixty_four_episodes_in_flight() {
    let daemon = DaemonProcess::start("many", "max_clients = 64\n");
    let out = tempfile::tempdir().unwrap();
    let plans: Vec<ClientPlan> = (0..16)
        .map(|i| ClientPlan {
            prefix: daemon.prefix.clone(),
            task: "many".into(),
            queries: 15,
            batch: 8,
            horizon: 6,
            exec: 3,
            action_dim: 2,
            seed: i % 4,
            hang_after: None,
            out: out.path().join(format!("client{i}.jsonl")),
        })
        .collect();
    let mut children: Vec<_> = plans.iter().map(spawn_client).collect();
    for (i, c) in children.iter_mut().enumerate() {
        let status = c.wait().unwrap();
        assert!(status.success(), "client {i} failed");
    }
    // Same data gives the same verdicts, whatever the interleaving.
    let read = |i: usize| -> Vec<serde_json::Value> {
        std::fs::read_to_string(&plans[i].out).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
    };
    for i in 0..16 {
        let (mine, twin) = (read(i), read(i % 4));
        assert_eq!(mine.len(), 15);
        for q in 0..15 {
            assert_eq!(mine[q]["values"], twin[q]["values"], "client {i} query {q}");
        }
    }

    // 64 episodes open at once on one connection: more than the 8 previous requests the
    // daemon keeps borrowed per client, so the rest take the copy path; results must agree.
    let monitor = connect(&daemon.prefix);
    let mut episodes: Vec<_> = (0..64).map(|_| monitor.begin(EpisodeSpec::new("many", 6, 3, 8, 2)).unwrap()).collect();
    let status = query_status(&daemon.prefix, Duration::from_secs(5)).unwrap();
    assert_eq!(status.open_episodes, 64);
    let mut first = Vec::new();
    for q in 0..4 {
        let data = test_batch(9, q, 8, 6, 2, None);
        for (i, e) in episodes.iter_mut().enumerate() {
            let v = e.check_slice(&data, None, &[]).unwrap();
            if i == 0 {
                first.push(v.values);
            } else {
                assert_eq!(v.values, first[q], "episode {i} query {q}");
            }
        }
    }
    for e in episodes.iter_mut() {
        e.end(None).unwrap();
    }
    let status = query_status(&daemon.prefix, Duration::from_secs(5)).unwrap();
    assert_eq!(status.open_episodes, 0);
    assert_eq!(status.checks_served, 16 * 15 + 64 * 4);
    assert_eq!(status.episodes_begun, 16 + 64);
    assert!(status.compute_us[0] > 0.0 && status.compute_us[1] >= status.compute_us[0]);
    assert_eq!(status.clients, 1, "the client processes said bye");
}

#[test]
fn sigkilled_client_is_detected_and_its_episode_recorded_as_aborted() {
    let daemon = DaemonProcess::start("killclient", "");
    let out = tempfile::tempdir().unwrap();
    let plan = ClientPlan {
        prefix: daemon.prefix.clone(),
        task: "victim".into(),
        queries: 10,
        batch: 8,
        horizon: 6,
        exec: 3,
        action_dim: 2,
        seed: 3,
        hang_after: Some(3),
        out: out.path().join("victim.jsonl"),
    };
    let mut victim = spawn_client(&plan);
    wait_ready(&mut victim);
    // A bystander keeps being served while the victim dies.
    let monitor = connect(&daemon.prefix);
    let mut bystander = monitor.begin(EpisodeSpec::new("bystander", 6, 3, 8, 2)).unwrap();
    bystander.check_slice(&test_batch(4, 0, 8, 6, 2, None), None, &[]).unwrap();
    assert_eq!(query_status(&daemon.prefix, Duration::from_secs(5)).unwrap().open_episodes, 2);
    victim.kill().unwrap(); // SIGKILL
    victim.wait().unwrap();
    wait_until(Duration::from_secs(10), "the dead client's episode to be finalised", || {
        query_status(&daemon.prefix, Duration::from_secs(5)).unwrap().open_episodes == 1
    });
    bystander.check_slice(&test_batch(4, 1, 8, 6, 2, None), None, &[]).unwrap();
    let mut dirs = Vec::new();
    wait_until(Duration::from_secs(10), "the aborted recording", || {
        dirs = recorded_episodes(&daemon.recordings(), "victim");
        !dirs.is_empty()
    });
    let rec = Episode::load(&dirs[0]).unwrap();
    assert!(rec.meta.aborted);
    assert_eq!(rec.meta.success, None);
    assert_eq!(rec.queries, 3);
    let json = std::fs::read_to_string(dirs[0].join("episode.json")).unwrap();
    assert!(json.contains("\"success\": null") || json.contains("\"success\":null"), "{json}");
    assert!(daemon.log().contains("client died"));
}

#[test]
fn sigkilled_daemon_gives_unavailable_within_the_timeout_and_clients_start_over() {
    let mut daemon = DaemonProcess::start("killdaemon", "");
    let timeout = Duration::from_millis(1500);
    let monitor =
        Monitor::connect(ConnectOptions { timeout, ..ConnectOptions::with_prefix(daemon.prefix.clone()) }).unwrap();
    let mut episode = monitor.begin(EpisodeSpec::new("restart", 6, 3, 8, 2)).unwrap();
    for q in 0..2 {
        episode.check_slice(&test_batch(5, q, 8, 6, 2, None), None, &[]).unwrap();
    }
    daemon.child.kill().unwrap(); // SIGKILL
    daemon.child.wait().unwrap();
    let start = Instant::now();
    let err = episode.check_slice(&test_batch(5, 2, 8, 6, 2, None), None, &[]).unwrap_err();
    let waited = start.elapsed();
    assert!(matches!(err, ClientError::Unavailable(_)), "{err}");
    // Bounded by the timeout (plus slack for a loaded machine), never a hang.
    assert!(waited < timeout + Duration::from_secs(3), "waited {waited:?}");
    let err = episode.end(None).unwrap_err();
    assert!(matches!(err, ClientError::Unavailable(_)), "{err}");

    let (prefix, dir) = daemon.into_dir();
    let _restarted = DaemonProcess::start_in(prefix, dir, "");
    let monitor = monitor.reconnect().unwrap_or_else(|_| {
        // The restarted daemon may still be starting: reconnect waits up to the timeout.
        std::thread::sleep(Duration::from_millis(500));
        monitor.reconnect().unwrap()
    });
    let mut again = monitor.begin(EpisodeSpec::new("restart", 6, 3, 8, 2)).unwrap();
    let v = again.check_slice(&test_batch(5, 0, 8, 6, 2, None), None, &[]).unwrap();
    assert_eq!(v.query_index, 0);
    again.end(Some(false)).unwrap();
}

#[test]
fn sigterm_finalises_open_episodes_as_aborted_and_flushes_recordings() {
    let mut daemon = DaemonProcess::start("sigterm", "");
    let monitor = connect(&daemon.prefix);
    let mut episode = monitor.begin(EpisodeSpec::new("interrupted", 6, 3, 8, 2)).unwrap();
    for q in 0..3 {
        episode.check_slice(&test_batch(6, q, 8, 6, 2, None), None, &[]).unwrap();
    }
    let status = daemon.stop().expect("daemon exits on SIGTERM");
    assert!(status.success(), "{status:?}");
    let dirs = recorded_episodes(&daemon.recordings(), "interrupted");
    assert_eq!(dirs.len(), 1, "recorded before exit");
    let rec = Episode::load(&dirs[0]).unwrap();
    assert!(rec.meta.aborted && rec.meta.success.is_none());
    assert_eq!(rec.queries, 3);
    assert!(matches!(
        episode.check_slice(&test_batch(6, 3, 8, 6, 2, None), None, &[]),
        Err(ClientError::Unavailable(_))
    ));
}

#[test]
fn calibrations_reload_on_sighup_and_on_change() {
    let daemon = DaemonProcess::start("reload", "");
    let monitor = connect(&daemon.prefix);
    let e = monitor.begin(EpisodeSpec::new("itest", 8, 4, 16, 3)).unwrap();
    assert!(e.uncalibrated());
    drop(e);
    std::fs::write(daemon.calibrations().join("itest.toml"), calibration()).unwrap();
    daemon.signal(libc::SIGHUP);
    wait_until(Duration::from_secs(5), "the reloaded calibration", || {
        !monitor.begin(EpisodeSpec::new("itest", 8, 4, 16, 3)).unwrap().uncalibrated()
    });
    // A broken file keeps the previous calibrations in force (and is logged).
    std::fs::write(daemon.calibrations().join("broken.toml"), "format = 1").unwrap();
    daemon.signal(libc::SIGHUP);
    wait_until(Duration::from_secs(5), "the reload error in the log", || daemon.log().contains("broken.toml"));
    assert!(!monitor.begin(EpisodeSpec::new("itest", 8, 4, 16, 3)).unwrap().uncalibrated());
    std::fs::remove_file(daemon.calibrations().join("broken.toml")).unwrap();
    std::fs::remove_file(daemon.calibrations().join("itest.toml")).unwrap();
    wait_until(Duration::from_secs(5), "the removal to be noticed", || {
        monitor.begin(EpisodeSpec::new("itest", 8, 4, 16, 3)).unwrap().uncalibrated()
    });
}

fn refused(v: &sentinel_core::wire::Verdict, code: u32) {
    assert_eq!(
        v.error,
        code,
        "expected code {code}, got {} ({})",
        v.error,
        sentinel_core::wire::decode_text(&v.message).unwrap()
    );
    assert!(!sentinel_core::wire::decode_text(&v.message).unwrap().is_empty());
}

#[test]
fn bad_input_gets_error_codes_and_the_daemon_keeps_serving() {
    let daemon = DaemonProcess::start("bad", "[limits]\nmax_batch = 64\nmax_action_dim = 8\n");
    let monitor = connect(&daemon.prefix);
    let (b, h, k, a) = (8, 6, 3, 2);
    let mut good = monitor.begin(EpisodeSpec::new("good", h, k, b, a)).unwrap();
    good.check_slice(&test_batch(7, 0, b, h, a, None), None, &[]).unwrap();

    // Begin-time refusals, through the client API.
    let code = |r: Result<sentinel_client::Episode, ClientError>| r.err().and_then(|e| e.code());
    assert_eq!(code(monitor.begin(EpisodeSpec::new("x", h, k, 65, a))), Some(ErrorCode::LimitExceeded));
    assert_eq!(code(monitor.begin(EpisodeSpec::new("x", h, k, b, 9))), Some(ErrorCode::LimitExceeded));
    assert_eq!(code(monitor.begin(EpisodeSpec::new("pusht", 10, 5, b, 2))), Some(ErrorCode::DimsMismatch));
    assert!(matches!(monitor.begin(EpisodeSpec::new("x", 6, 6, b, a)), Err(ClientError::InvalidInput(_))));
    for bad_name in ["../escape", "a/b", ".hidden", "sp ace"] {
        assert_eq!(
            code(monitor.begin(EpisodeSpec::new(bad_name, h, k, b, a))),
            Some(ErrorCode::BadRequest),
            "{bad_name}"
        );
    }

    // Wire-level refusals, from a raw client.
    let raw = RawClient::open(&daemon.prefix);
    let begin = |h: u32, k: u32, b: u32, a: u32| {
        let mut r = ControlRequest {
            op: op::BEGIN,
            horizon: h,
            exec_horizon: k,
            batch: b,
            action_dim: a,
            ..Default::default()
        };
        encode_text(&mut r.task, "raw");
        raw.control(r)
    };
    let r = begin(6, 6, 8, 2);
    assert_eq!(r.error, error_code::BAD_REQUEST, "k >= h");
    let r = raw.control(ControlRequest { op: 77, ..Default::default() });
    assert_eq!(r.error, error_code::BAD_REQUEST, "unknown op");
    let r =
        raw.control(ControlRequest { op: op::STATUS, protocol_version: PROTOCOL_VERSION + 1, ..Default::default() });
    assert_eq!((r.error, r.protocol_version), (error_code::PROTOCOL_VERSION, PROTOCOL_VERSION));
    let r = begin(h as u32, k as u32, b as u32, a as u32);
    assert_eq!(r.error, 0);
    let id = r.episode_id;
    let header = |q: u64| check_header(id, q, b, h, a);
    let data = test_batch(7, 0, b, h, a, None);
    refused(&raw.check(header(0), &data[..data.len() - 1]), error_code::PAYLOAD_LENGTH);
    refused(
        &raw.check(CheckHeader { flags: check_flags::HAS_EXECUTED, ..header(0) }, &data),
        error_code::PAYLOAD_LENGTH,
    );
    refused(&raw.check(CheckHeader { batch: 4, ..header(0) }, &data[..4 * h * a]), error_code::DIMS_MISMATCH);
    refused(&raw.check(CheckHeader { action_dim: 1, horizon: 12, ..header(0) }, &data), error_code::DIMS_MISMATCH);
    refused(&raw.check(CheckHeader { batch: 100, ..header(0) }, &data), error_code::LIMIT_EXCEEDED);
    refused(&raw.check(CheckHeader { action_dim: 9, ..header(0) }, &data), error_code::LIMIT_EXCEEDED);
    refused(&raw.check(CheckHeader { protocol_version: 2, ..header(0) }, &data), error_code::PROTOCOL_VERSION);
    refused(&raw.check(header(3), &data), error_code::OUT_OF_ORDER);
    refused(&raw.check(CheckHeader { episode_id: 0x1234, ..header(0) }, &data), error_code::UNKNOWN_EPISODE);
    let mut nan = data.clone();
    nan[17] = f32::NAN;
    let v = raw.check(header(0), &nan);
    refused(&v, error_code::NON_FINITE);
    let msg = sentinel_core::wire::decode_text(&v.message).unwrap().to_owned();
    assert!(msg.contains("sample 1") && msg.contains("step 2") && msg.contains("dim 1"), "{msg}");
    let mut inf = data.clone();
    inf[0] = f32::INFINITY;
    refused(&raw.check(header(0), &inf), error_code::NON_FINITE);
    // After all that the episode is intact: query 0 is still next.
    let v = raw.check(header(0), &data);
    assert_eq!((v.error, v.query_index), (0, 0));
    let v = raw.check(header(1), &test_batch(7, 1, b, h, a, None));
    assert_eq!(v.error, 0);
    let mut end = ControlRequest { op: op::END, episode_id: id, ..Default::default() };
    assert_eq!(raw.control(end).error, 0);
    refused(&raw.check(header(2), &data), error_code::EPISODE_ENDED);
    assert_eq!(raw.control(end).error, error_code::EPISODE_ENDED);
    end.episode_id = 99;
    assert_eq!(raw.control(end).error, error_code::UNKNOWN_EPISODE);

    // NaN through the client API becomes a typed rejection; the episode stays usable.
    let mut bad = test_batch(7, 1, b, h, a, None);
    bad[3] = f32::NEG_INFINITY;
    let err = good.check_slice(&bad, None, &[]).unwrap_err();
    assert_eq!(err.code(), Some(ErrorCode::NonFinite), "{err}");
    assert!(matches!(good.check_slice(&bad[1..], None, &[]), Err(ClientError::InvalidInput(_))));
    let v = good.check_slice(&test_batch(7, 1, b, h, a, None), None, &[]).unwrap();
    assert_eq!(v.query_index, 1);
    assert!(v.values[..MAX_DETECTORS].iter().all(|x| x.is_finite()));
    good.end(None).unwrap();
    assert!(matches!(good.check_slice(&data, None, &[]), Err(ClientError::EpisodeEnded(_))));
}

#[test]
fn a_second_daemon_on_the_same_prefix_is_refused() {
    let daemon = DaemonProcess::start("twice", "");
    let _ = connect(&daemon.prefix); // the first one is up
    let second = std::process::Command::new(env!("CARGO_BIN_EXE_sentineld"))
        .arg("--config")
        .arg(&daemon.config_path)
        .output()
        .unwrap();
    assert!(!second.status.success());
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(err.contains("already serves"), "{err}");
}

#[test]
fn bad_config_keys_are_named_at_start() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.toml");
    std::fs::write(&path, "[limits]\nmax_batch = 0\n").unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_sentineld")).arg("--config").arg(&path).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("limits.max_batch"));
}

#[test]
fn busy_poll_mode_serves_checks() {
    let daemon = DaemonProcess::start("busy", "wake = \"busy_poll\"\n");
    let monitor = connect(&daemon.prefix);
    let mut episode = monitor.begin(EpisodeSpec::new("busy", 6, 3, 8, 2)).unwrap();
    for q in 0..5 {
        let v = episode.check_slice(&test_batch(8, q, 8, 6, 2, None), None, &[]).unwrap();
        assert_eq!(v.query_index, q as u64);
    }
    episode.end(Some(true)).unwrap();
}

#[test]
fn idle_episodes_are_finalised_as_aborted() {
    let daemon = DaemonProcess::start("idle", "idle_timeout_s = 0.3\n");
    let monitor = connect(&daemon.prefix);
    let mut episode = monitor.begin(EpisodeSpec::new("idle", 6, 3, 8, 2)).unwrap();
    episode.check_slice(&test_batch(8, 0, 8, 6, 2, None), None, &[]).unwrap();
    let mut dirs = Vec::new();
    wait_until(Duration::from_secs(10), "the idle episode's recording", || {
        dirs = recorded_episodes(&daemon.recordings(), "idle");
        !dirs.is_empty()
    });
    let rec = Episode::load(&dirs[0]).unwrap();
    assert!(rec.meta.aborted && rec.queries == 1);
    let err = episode.check_slice(&test_batch(8, 1, 8, 6, 2, None), None, &[]).unwrap_err();
    assert_eq!(err.code(), Some(ErrorCode::EpisodeEnded), "{err}");
}
