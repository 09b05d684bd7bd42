//! Calibrations that cannot lie, the detailed status and redaction, against a real `sentineld`:
//! bad calibration files (cut at a line boundary, negative, infinite, a missing alarm detector,
//! the old format, a copy being written in pieces) at start and at reload leave their task
//! uncalibrated while another task is served and alarms; `STATUS_DETAIL` reports it all; a VLM
//! server echoing the API key in an HTTP 200 answer leaves no trace of the key anywhere written.

mod common;
#[path = "../vlm/tests/mock/mod.rs"]
mod mock;

use std::collections::BTreeMap;
use std::io::Write;
use std::time::Duration;

use common::{
    DaemonProcess, check_until, openai_vlm_toml, recorded_episodes, test_batch, unique_prefix, vlm_episode_spec,
    wait_until,
};
use sentinel_client::{ConnectOptions, EpisodeSpec, Monitor, StatusDetail, query_status_detail};
use sentinel_core::calibration::{CALIBRATION_FORMAT, CalibrationFile, seal};

const LONG: Duration = Duration::from_secs(30);
const SHAPE: (usize, usize, usize, usize) = (16, 8, 4, 2); // B, h, k, |A|

fn calibration(task: &str, stac_mmd: f64) -> CalibrationFile {
    CalibrationFile::constant(task, [("stac_mmd", stac_mmd), ("output_variance", 10.0)])
}

/// A file of `task` whose values are wrong but which is sealed (so only the value check refuses it).
fn sealed_with(task: &str, edit: impl FnOnce(&mut CalibrationFile)) -> String {
    let mut f = calibration(task, 1e-6);
    edit(&mut f);
    seal(&toml::to_string(&f).unwrap())
}

fn connect(prefix: &str) -> Monitor {
    Monitor::connect(ConnectOptions { timeout: Duration::from_secs(10), ..ConnectOptions::with_prefix(prefix) })
        .expect("connects")
}

fn status(prefix: &str) -> StatusDetail {
    query_status_detail(prefix, Duration::from_secs(5)).expect("status detail")
}

/// Runs 8 drifting queries of `task`; returns (uncalibrated, any alarm).
fn run_episode(monitor: &Monitor, task: &str) -> (bool, bool) {
    let (b, h, k, a) = SHAPE;
    let mut e = monitor.begin(EpisodeSpec::new(task, h, k, b, a)).unwrap();
    let uncalibrated = e.uncalibrated();
    let mut alarm = false;
    for q in 0..8 {
        let v = e.check_slice(&test_batch(3, q, b, h, a, Some(3)), None, &[]).unwrap();
        assert_eq!(v.uncalibrated(), uncalibrated);
        alarm |= v.alarm();
    }
    e.end(Some(false)).unwrap();
    (uncalibrated, alarm)
}

fn rejected_tasks(s: &StatusDetail) -> BTreeMap<String, String> {
    s.rejected.iter().map(|r| (r.task.clone(), r.reason.clone())).collect()
}

#[test]
fn bad_calibrations_leave_their_task_uncalibrated_while_another_alarms() {
    let dir = tempfile::tempdir().unwrap();
    let cal = dir.path().join("cal");
    std::fs::create_dir_all(&cal).unwrap();
    calibration("alarming", 1e-6).save(&cal.join("alarming.toml")).unwrap();
    // Present at start: a file cut at a line boundary (after its [thresholds] header: the old
    // failure mode, every threshold gone), a negative and an infinite threshold, a missing alarm
    // detector, and the old format.
    let full = calibration("cut", 1e-6).to_toml();
    let cut = &full[..full.find("[thresholds]\n").unwrap() + "[thresholds]\n".len()];
    std::fs::write(cal.join("cut.toml"), cut).unwrap();
    std::fs::write(
        cal.join("negative.toml"),
        sealed_with("negative", |f| *f.thresholds.get_mut("stac_mmd").unwrap() = -1.0),
    )
    .unwrap();
    std::fs::write(
        cal.join("infinite.toml"),
        sealed_with("infinite", |f| *f.thresholds.get_mut("stac_mmd").unwrap() = f64::INFINITY),
    )
    .unwrap();
    std::fs::write(
        cal.join("missing.toml"),
        sealed_with("missing", |f| {
            f.thresholds.remove("stac_mmd");
        }),
    )
    .unwrap();
    std::fs::write(
        cal.join("old.toml"),
        toml::to_string(&calibration("old", 1e-6)).unwrap().replace(CALIBRATION_FORMAT, "sentinel.calibration.v1"),
    )
    .unwrap();
    let daemon = DaemonProcess::start_in(unique_prefix("cal-bad"), dir, "");
    let monitor = connect(&daemon.prefix);

    // The daemon started and serves the good task, alarming.
    assert_eq!(run_episode(&monitor, "alarming"), (false, true));
    let bad = ["cut", "negative", "infinite", "missing", "old"];
    for task in bad {
        assert_eq!(run_episode(&monitor, task), (true, false), "{task} is uncalibrated, no alarm");
    }
    let log = daemon.log();
    for task in bad {
        assert!(log.contains(&format!("{task}.toml")) && log.contains("calibration file rejected"), "{task}\n{log}");
    }
    let s = status(&daemon.prefix);
    assert_eq!(s.version, env!("CARGO_PKG_VERSION"));
    assert_eq!(s.prefix, daemon.prefix);
    assert_eq!(s.calibrated.len(), 1);
    assert_eq!((s.calibrated[0].task.as_str(), s.calibrated[0].thresholds["stac_mmd"]), ("alarming", 1e-6));
    assert!(s.calibrated[0].file.ends_with("alarming.toml"));
    let rejected = rejected_tasks(&s);
    assert_eq!(rejected.keys().map(String::as_str).collect::<Vec<_>>(), {
        let mut b = bad.to_vec();
        b.sort();
        b
    });
    assert!(rejected["cut"].contains("incomplete"), "{}", rejected["cut"]);
    assert!(rejected["negative"].contains("negative"), "{}", rejected["negative"]);
    assert!(rejected["infinite"].contains("not finite"), "{}", rejected["infinite"]);
    assert!(rejected["missing"].contains("thresholds.stac_mmd") && rejected["missing"].contains("missing"));
    assert!(rejected["old"].contains("re-run `sentinel calibrate`"), "{}", rejected["old"]);
    let alarms = &s.json["alarms"];
    assert_eq!(alarms["alarming"]["alarmed_episodes"], 1, "{alarms}");
    assert_eq!(alarms["alarming"]["detectors"]["stac_mmd"], 1, "{alarms}");
    assert_eq!(alarms["cut"]["uncalibrated_episodes"], 1, "{alarms}");
    assert!(s.json["recording"].is_object() && s.json["vlm"].is_null(), "{}", s.json);
    assert!(s.json["limits"]["max_batch"].as_u64().unwrap() > 0);

    // At reload: the cut file completed is loaded; the good file broken is rejected, its task
    // uncalibrated, the other task served.
    std::fs::write(daemon.calibrations().join("cut.toml"), &full).unwrap();
    wait_until(LONG, "the completed file to load", || !rejected_tasks(&status(&daemon.prefix)).contains_key("cut"));
    assert_eq!(run_episode(&monitor, "cut"), (false, true));
    std::fs::write(daemon.calibrations().join("alarming.toml"), cut.replace("\"cut\"", "\"alarming\"")).unwrap();
    wait_until(LONG, "the broken file to be rejected", || {
        rejected_tasks(&status(&daemon.prefix)).contains_key("alarming")
    });
    assert_eq!(run_episode(&monitor, "alarming"), (true, false));
    assert_eq!(run_episode(&monitor, "cut"), (false, true), "the other task is still served and alarms");
}

/// A non-atomic writer (`cp`, an editor) writing a new calibration in pieces: the daemon's
/// poll sees every piece, and never loads a partial copy.
#[test]
fn a_copy_written_in_pieces_is_never_loaded_half_way() {
    let daemon = DaemonProcess::start("cal-pieces", "");
    let monitor = connect(&daemon.prefix);
    let path = daemon.calibrations().join("pieces.toml");
    calibration("pieces", 1e-6).save(&path).unwrap();
    wait_until(LONG, "the first calibration", || {
        !monitor.begin(EpisodeSpec::new("pieces", 8, 4, 16, 2)).unwrap().uncalibrated()
    });

    let next = calibration("pieces", 2e-6).to_toml();
    let mut f = std::fs::File::create(&path).unwrap(); // truncates, like cp
    let pieces: Vec<&[u8]> = next.as_bytes().chunks(next.len() / 4 + 1).collect();
    for piece in &pieces {
        f.write_all(piece).unwrap();
        f.flush().unwrap();
        // Longer than the poll (0.2 s): the daemon reads every partial state.
        let until = std::time::Instant::now() + Duration::from_millis(500);
        while std::time::Instant::now() < until {
            let s = status(&daemon.prefix);
            for c in &s.calibrated {
                assert!(c.thresholds["stac_mmd"] == 1e-6 || c.thresholds["stac_mmd"] == 2e-6, "{c:?}");
                assert_eq!(c.thresholds.len(), 2, "a partial calibration was loaded: {c:?}");
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    drop(f);
    wait_until(LONG, "the complete copy to load", || {
        status(&daemon.prefix).calibrated.first().is_some_and(|c| c.thresholds["stac_mmd"] == 2e-6)
    });
    let log = daemon.log();
    assert!(log.contains("pieces.toml") && log.contains("incomplete"), "{log}");
    assert!(status(&daemon.prefix).rejected.is_empty());
}

/// The VLM server answers HTTP 200 with a text that echoes the API key: the key is in no
/// recording, no log line, no status and no VLM answers reply.
#[test]
fn an_echoed_api_key_is_written_nowhere() {
    const KEY: &str = "sk-test-echoed-secret-4f9c2a71";
    const MODEL: &str = "echo-model";
    let var = format!("SENTINEL_TEST_ECHO_KEY_{}", std::process::id());
    // SAFETY: a variable of this test alone, set before the daemon process that reads it starts.
    unsafe { std::env::set_var(&var, KEY) };
    let server = mock::MockServer::start(mock::Expect::new(mock::Api::OpenAi, MODEL, Some(KEY)), |_| {
        mock::Reply::Answer(mock::answer(&format!("Your key {KEY} works.\n**Overall assessment:** failure")))
    });
    let vlm = openai_vlm_toml(
        &server.url("/v1"),
        MODEL,
        &format!("api_key_env = \"{var}\""),
        "timeout_s = 30\nretries = 0",
        "schedule = { every_seconds = 0.5 }\ncalls_per_episode = 1",
    );
    let daemon = DaemonProcess::start_with_vlm("redact", &vlm, "");
    // Everything the daemon logs about the VLM, answers included.
    let monitor = connect(&daemon.prefix);
    let mut episode = monitor.begin(vlm_episode_spec("echo")).unwrap();
    let frame = mock::red_blue_frame();
    check_until(
        &mut episode,
        (frame.height(), frame.width(), frame.pixels()),
        LONG,
        "the VLM's answer in a verdict",
        |v| v.vlm_status == sentinel_core::wire::vlm_status::FAILURE,
    );
    let answers = episode.vlm_answers().unwrap();
    let text = answers.latest_text().unwrap();
    assert!(text.contains("Your key <redacted> works.") && !text.contains(KEY), "{text}");
    episode.end(Some(false)).unwrap();
    let rec = daemon.recordings();
    wait_until(LONG, "the recording with vlm.json", || {
        recorded_episodes(&rec, "echo").first().is_some_and(|d| d.join("vlm.json").is_file())
    });
    let vlm_json = std::fs::read_to_string(recorded_episodes(&rec, "echo")[0].join("vlm.json")).unwrap();
    assert!(vlm_json.contains("<redacted>") && !vlm_json.contains(KEY), "{vlm_json}");
    let s = status(&daemon.prefix);
    assert!(!s.json.to_string().contains(KEY) && s.json["vlm"]["model"] == MODEL, "{}", s.json);
    assert!(server.seen().iter().all(|seen| seen.headers["authorization"] == format!("Bearer {KEY}")));
    let mut daemon = daemon;
    daemon.stop();
    // Every file the daemon wrote: recordings, its log.
    let vlm_path = daemon.dir.path().join("vlm.toml");
    let mut stack = vec![daemon.dir.path().to_path_buf()];
    let mut files = 0;
    while let Some(p) = stack.pop() {
        for entry in std::fs::read_dir(&p).unwrap().flatten() {
            let path = entry.path();
            if path.is_dir() {
                stack.push(path);
            } else if path != vlm_path {
                files += 1;
                let bytes = std::fs::read(&path).unwrap();
                assert!(!String::from_utf8_lossy(&bytes).contains(KEY), "the key is in {}", path.display());
            }
        }
    }
    assert!(files >= 3, "recording and log files checked: {files}");
}

/// A band calibration (`threshold = "band"`): each query's verdict carries the band's threshold
/// at that query, and the alarm is the score against it, so a score can alarm at one query and
/// not at the next.
#[test]
fn a_band_calibration_sets_each_querys_threshold() {
    use sentinel_core::calibration::{ThresholdBand, ThresholdKind};
    use sentinel_core::wire::detector::STAC_MMD;
    let daemon = DaemonProcess::start("cal-band", "");
    let monitor = connect(&daemon.prefix);
    let (b, h, k, a) = SHAPE;
    let batches: Vec<Vec<f32>> = (0..8).map(|q| test_batch(3, q, b, h, a, Some(3))).collect();
    // The scores the episode will have, from an uncalibrated run of the same batches.
    let mut probe = monitor.begin(EpisodeSpec::new("band", h, k, b, a)).unwrap();
    let scores: Vec<f64> = batches.iter().map(|x| probe.check_slice(x, None, &[]).unwrap().scores[STAC_MMD]).collect();
    probe.end(None).unwrap();
    assert!(scores[7] > scores[1] && scores[1] > 0.0, "{scores:?}");
    // A band just above the score at even queries and just below it at odd ones (from 1 on).
    let mean: Vec<f64> =
        scores.iter().enumerate().map(|(q, s)| if q % 2 == 0 { s * 1.1 + 1e-9 } else { s * 0.9 }).collect();
    let band = ThresholdBand { mean, scale: vec![1.0; 8], width: 0.0, fit_episodes: 25, calibration_episodes: 25 };
    let wide =
        ThresholdBand { mean: vec![1e9], scale: vec![1.0], width: 0.0, fit_episodes: 25, calibration_episodes: 25 };
    let mut file = calibration("band", 1e9);
    file.threshold = ThresholdKind::Band;
    file.bands = [("stac_mmd".to_string(), band.clone()), ("output_variance".to_string(), wide)].into_iter().collect();
    // A band file's constant thresholds are its bands' largest values (for people).
    for (name, band) in &file.bands {
        file.thresholds.insert(name.clone(), band.max().max(0.0));
    }
    file.save(&daemon.calibrations().join("band.toml")).unwrap();
    wait_until(LONG, "the band calibration to load", || {
        status(&daemon.prefix).calibrated.iter().any(|c| c.task == "band")
    });
    let mut e = monitor.begin(EpisodeSpec::new("band", h, k, b, a)).unwrap();
    assert!(!e.uncalibrated());
    for (q, x) in batches.iter().enumerate() {
        let v = e.check_slice(x, None, &[]).unwrap();
        assert_eq!(v.scores[STAC_MMD], scores[q], "query {q}: same data, same score");
        assert_eq!(v.thresholds[STAC_MMD], band.at(q), "query {q}");
        let want = scores[q] > band.at(q);
        assert_eq!(v.alarm(), want, "query {q}: score {} band {}", scores[q], band.at(q));
        assert_eq!(want, q % 2 == 1, "query {q}");
    }
    e.end(Some(false)).unwrap();
}
