//! A short end-to-end run: `sentinel-sim demo` with a real `sentineld` (a private prefix) and
//! its VLM monitor asking a local OpenAI-compatible server (the one allowed double: a paid
//! cloud API), a few policy rollouts, calibration, evaluation, the table and the JSON.

use std::process::Command;
use std::sync::atomic::Ordering;
use std::time::Duration;

use sentinel_vlm::local_provider::{ANSWER_FAILURE, LocalVlmProvider};

#[test]
fn a_short_demo_goes_through_a_real_daemon_and_produces_a_table() {
    let out = tempfile::tempdir().unwrap();
    let json_path = out.path().join("summary.json");
    // The model calls every episode still running at 5 s a failure.
    let provider = LocalVlmProvider::start(Duration::from_millis(50), ANSWER_FAILURE).unwrap();
    let vlm_config = out.path().join("vlm.toml");
    let config = format!("{}[task]\nschedule = {{ fractions = [0.25] }}\nmax_frames = 8\n", provider.provider_toml());
    std::fs::write(&vlm_config, config).unwrap();
    // The demo writes one .rrd per split with the repository's .venv (rerun-sdk and the
    // package: scripts/test-python.sh), when it has them; test-all.sh requires it.
    let venv_python = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
    let with_viewer =
        Command::new(&venv_python).args(["-c", "import rerun, sentinel.view"]).status().is_ok_and(|s| s.success());
    if !with_viewer {
        assert!(
            std::env::var_os("SENTINEL_REQUIRE_PYTHON").is_none(),
            "{} cannot import rerun and sentinel.view (scripts/test-python.sh --install-only)",
            venv_python.display()
        );
        println!("skipped: the .rrd files ({} lacks rerun-sdk or the package)", venv_python.display());
    }
    let mut demo = Command::new(env!("CARGO_BIN_EXE_sentinel-sim"));
    if with_viewer {
        demo.env("SENTINEL_PYTHON", &venv_python);
    }
    let output = demo
        .args(["demo", "--calibration", "2", "--delta", "0.5", "--test", "1", "--batch", "16", "--out"])
        .arg(out.path())
        .arg("--json")
        .arg(&json_path)
        .arg("--vlm")
        .arg(&vlm_config)
        .output()
        .expect("sentinel-sim runs");
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "demo failed:\n{stdout}\n{stderr}");
    let started = stdout.lines().find(|l| l.starts_with("sentineld: started ")).unwrap_or_else(|| panic!("{stdout}"));
    // `sentineld: started BINARY pid PID on prefix ...`, said once.
    let (binary, rest) = started["sentineld: started ".len()..].split_once(" pid ").expect("names the pid");
    assert!(binary.ends_with("sentineld") && !binary.contains("pid"), "{started}");
    assert!(rest.split(' ').next().is_some_and(|p| p.parse::<u32>().is_ok()), "{started}");
    assert!(stdout.contains("VLM: the daemon's monitor uses"), "{stdout}");
    for row in [
        "stac_mmd *",
        "stac_kl_forward",
        "stac_kl_reverse",
        "temporal_min",
        "output_variance",
        "vlm",
        "sentinel",
        "combined",
    ] {
        assert!(stdout.contains(row), "table lacks {row}:\n{stdout}");
    }
    assert_eq!(provider.counters.rejected.load(Ordering::Relaxed), 0, "every VLM request was well formed");
    // stderr is not a terminal here: progress is plain lines with counts and rate, no `\r`.
    assert!(!stderr.contains('\r'), "a carriage return in the progress log:\n{stderr}");
    for phase in
        ["calibration: ", "in_distribution: 1/1 rollouts", "large_object: 1/1", "stuck_object: 1/1", "moved_goal: 1/1"]
    {
        assert!(stderr.contains(phase) && stderr.contains("rollouts/s"), "no progress line {phase:?}:\n{stderr}");
    }
    // The detector table's columns line up: its header, rules and rows are one width (the
    // last column is right-aligned), and every row starts its TP column at the same offset.
    let table: Vec<&str> = stdout
        .lines()
        .skip_while(|l| !l.starts_with("split") || !l.contains("detector"))
        .take_while(|l| !l.is_empty())
        .collect();
    assert!(table.len() > 20, "no detector table:\n{stdout}");
    assert!(table.iter().all(|l| l.len() == table[0].len()), "ragged table:\n{}", table.join("\n"));
    let tp = table[0].find(" TP").unwrap();
    assert!(table[2..].iter().all(|l| l.as_bytes()[tp] == b' ' || l.starts_with('-')), "{}", table.join("\n"));

    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json_path).unwrap()).unwrap();
    for split in ["in_distribution", "large_object", "stuck_object", "moved_goal"] {
        assert_eq!(json["splits"][split]["episodes"], 1, "{json}");
        let rate = json["splits"][split]["success_rate"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&rate));
    }
    for det in ["stac_mmd", "stac_kl_forward", "stac_kl_reverse", "temporal_min", "output_variance", "vlm", "sentinel"]
    {
        let d = &json["detectors"][det];
        for key in ["tpr", "tnr", "accuracy", "balanced_accuracy", "detection_time_s"] {
            assert!(d.get(key).is_some(), "{det} lacks {key}: {json}");
        }
        let counted = ["tp", "fp", "tn", "fn"].iter().map(|k| d[k].as_u64().unwrap()).sum::<u64>();
        assert_eq!(counted, 4, "every test episode is counted once for {det}");
    }
    // The band threshold from the same calibration episodes, beside the constant one; AUROC
    // per detector (null where one outcome is missing).
    assert!(stdout.contains("constant vs band threshold"), "{stdout}");
    assert!(out.path().join("calibration-band.toml").is_file());
    let band = sentinel_core::calibration::CalibrationFile::load(&out.path().join("calibration-band.toml")).unwrap();
    assert_eq!(band.threshold, sentinel_core::calibration::ThresholdKind::Band);
    for det in ["stac_mmd", "stac_kl_forward", "stac_kl_reverse"] {
        let counted =
            ["tp", "fp", "tn", "fn"].iter().map(|k| json["band"]["combined"][det][k].as_u64().unwrap()).sum::<u64>();
        assert_eq!(counted, 4, "{det} under the band: {json}");
        assert!(json["detectors"][det].get("auroc").is_some(), "{json}");
    }
    // The daemon recorded every episode; the live alarms agree with the offline re-score.
    assert_eq!(json["live_vs_offline"]["alarms_agree"], json["live_vs_offline"]["episodes"], "{json}");
    assert!(json["live_vs_offline"]["max_terminal_mmd_difference"].as_f64().unwrap() < 1e-6, "{json}");
    for split in ["calibration", "in_distribution", "large_object", "stuck_object", "moved_goal"] {
        let dir = out.path().join("episodes").join(split);
        let n = std::fs::read_dir(&dir).map(|d| d.count()).unwrap_or(0);
        assert!(n >= 1, "no recorded episode in {}", dir.display());
    }
    let ep = std::fs::read_dir(out.path().join("episodes/in_distribution")).unwrap().next().unwrap().unwrap().path();
    let episode = sentinel_core::episode::Episode::load(&ep).unwrap();
    assert_eq!((episode.meta.h, episode.meta.k, episode.meta.action_dim, episode.batch), (16, 8, 2, 16));
    assert!(episode.executed.is_some(), "executed chunks are recorded");
    assert!(out.path().join("calibration.toml").exists());
    assert!(out.path().join("plots/stac_mmd.png").exists());
    if with_viewer {
        for split in ["in_distribution", "large_object", "stuck_object", "moved_goal"] {
            let rrd = out.path().join(format!("plots/{split}.rrd"));
            let size = std::fs::metadata(&rrd).map(|m| m.len()).unwrap_or(0);
            assert!(size > 0, "no {} (stdout:\n{stdout})", rrd.display());
        }
    }
    // The stuck object and the moved goal are never reached: those episodes ran past 5 s, the
    // model was asked, its answer is recorded and the vlm row counts them as caught.
    let answered = provider.counters.answered.load(Ordering::Relaxed);
    assert!(answered >= 1, "the VLM was asked at least about the stuck-object episode");
    assert_eq!(provider.counters.received.load(Ordering::Relaxed), answered);
    assert_eq!(json["vlm"]["episodes"], 4, "{json}");
    assert_eq!(json["per_split"]["stuck_object"]["vlm"]["tp"], 1, "{json}");
    assert_eq!(json["per_split"]["moved_goal"]["vlm"]["tp"], 1, "{json}");

    // The sample-budget study on the same recordings: at the recorded B it re-derives the
    // demo's own stac_mmd metrics; a smaller B is scored on the first samples of each query.
    let budget = Command::new(env!("CARGO_BIN_EXE_sentinel-sim"))
        .args(["budget", "--batches", "16,8", "--timed-queries", "2", "--from"])
        .arg(out.path())
        .output()
        .expect("sentinel-sim runs");
    let stdout = String::from_utf8_lossy(&budget.stdout);
    assert!(budget.status.success(), "budget failed:\n{stdout}\n{}", String::from_utf8_lossy(&budget.stderr));
    assert!(stdout.contains("sampling ms/query") && stdout.contains("AUROC"), "{stdout}");
    let study: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("budget.json")).unwrap()).unwrap();
    assert_eq!(study["recorded_batch"], 16, "{study}");
    let rows = study["rows"].as_array().unwrap();
    assert_eq!(rows.iter().map(|r| r["batch"].as_u64().unwrap()).collect::<Vec<_>>(), [8, 16]);
    let full = &rows[1]["detectors"]["stac_mmd"]["combined"];
    for key in ["tp", "fp", "tn", "fn"] {
        assert_eq!(full[key], json["detectors"]["stac_mmd"][key], "{key}: {study}");
    }
    assert!(rows.iter().all(|r| r["sampling_ms_per_query"].as_f64().unwrap() > 0.0), "{study}");
}
