//! End to end: a tiny case with the real sentineld, real client processes and the echo server;
//! checks the report's JSON shape and internal consistency (never timings).

use std::process::Command;

use serde_json::Value;

mod common;
use common::sentineld;

fn percentiles(run: &Value, key: &str) -> Option<[f64; 4]> {
    let p = &run[key];
    if p.is_null() {
        return None;
    }
    let field = |k: &str| p[k].as_f64().unwrap_or_else(|| panic!("{key}.{k} is a number in {run}"));
    Some([field("p50"), field("p99"), field("p999"), field("max")])
}

#[test]
fn tiny_run_writes_the_report() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("latency.json");
    let status = Command::new(env!("CARGO_BIN_EXE_sentinel-bench"))
        .args(["--quick", "--configs", "pusht", "--clients", "1,2", "--queries", "4", "--episodes", "2"])
        .arg("--out")
        .arg(&out)
        .arg("--sentineld")
        .arg(sentineld())
        .status()
        .expect("sentinel-bench runs");
    assert!(status.success(), "sentinel-bench failed");

    let report: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert!(report["machine"].is_object());
    assert!(report["machine"]["logical_cpus"].as_u64().unwrap() >= 1);
    let runs = report["runs"].as_array().expect("runs is an array");
    let keys = [
        "config",
        "client",
        "rate_hz",
        "clients",
        "queries",
        "rtt_us",
        "floor_us",
        "added_us",
        "daemon_compute_us",
        "in_process_us",
        "daemon_cpu_percent",
    ];
    for run in runs {
        for key in keys {
            assert!(run.get(key).is_some(), "run lacks {key}: {run}");
        }
        assert!(matches!(run["client"].as_str(), Some("rust" | "python")), "{run}");
    }

    // The Rust cases: 10 Hz x1 (2 episodes) with 1 and 2 compute threads, sync and async, back
    // to back x1, 10 Hz x2 (one episode each) with the daemon's precompute on and off, and
    // 10 Hz x1 again with the VLM monitor on.
    let rust: Vec<&Value> = runs.iter().filter(|r| r["client"] == "rust").collect();
    let shapes: Vec<(Option<f64>, u64, u64, bool)> = rust
        .iter()
        .map(|r| {
            let vlm = r["vlm"].as_bool().expect("vlm is a bool");
            (r["rate_hz"].as_f64(), r["clients"].as_u64().unwrap(), r["queries"].as_u64().unwrap(), vlm)
        })
        .collect();
    let paced = (Some(10.0), 1, 8, false);
    assert_eq!(
        shapes,
        vec![
            paced,
            paced,
            paced,
            paced,
            (None, 1, 4, false),
            (Some(10.0), 2, 8, false),
            (Some(10.0), 2, 8, false),
            (Some(10.0), 1, 8, true)
        ],
        "{report}"
    );
    let variants: Vec<(u64, bool)> =
        rust[..4].iter().map(|r| (r["threads"].as_u64().unwrap(), r["asynchronous"].as_bool().unwrap())).collect();
    assert_eq!(variants, vec![(1, false), (1, true), (2, false), (2, true)], "{report}");
    let precompute: Vec<bool> = rust.iter().map(|r| r["precompute"].as_bool().unwrap()).collect();
    assert_eq!(precompute, vec![true, true, true, true, true, true, false, true], "{report}");
    for run in &rust {
        // Only asynchronous runs time their submits.
        assert_eq!(percentiles(run, "submit_us").is_some(), run["asynchronous"] == true, "{run}");
    }
    // With the VLM on, the daemon asked the local model server, and every request was well formed.
    let pacing = rust[7]["pacing"].as_str().unwrap();
    assert!(pacing.contains(" 0 rejected") && !pacing.contains(": 0 VLM requests"), "{pacing}");
    assert_eq!(rust[7]["note"], Value::Null, "{}", rust[7]);
    for run in &rust {
        assert_eq!(run["config"], "pusht");
        assert!(run["note"].is_null(), "{run}");
        let rtt = percentiles(run, "rtt_us").expect("rtt measured");
        let floor = percentiles(run, "floor_us").expect("floor measured");
        let added = percentiles(run, "added_us").expect("added computed");
        let compute = percentiles(run, "daemon_compute_us").expect("compute reported");
        percentiles(run, "in_process_us").expect("in-process measured");
        for p in [rtt, floor, compute] {
            assert!(p.windows(2).all(|w| w[0] <= w[1]) && p[0] > 0.0, "{p:?} in {run}");
        }
        for i in 0..4 {
            assert!((added[i] - (rtt[i] - floor[i])).abs() < 1e-6, "added = rtt - floor: {run}");
        }
        // The daemon's compute is part of the round trip it answers.
        assert!(compute[0] < rtt[3], "{run}");
        let cpu = run["daemon_cpu_percent"].as_f64().expect("cpu measured");
        assert!((0.0..=200.0).contains(&cpu), "{run}");
    }
    // Python runs appear when .venv exists; without the Python client they carry a note.
    let python: Vec<&Value> = runs.iter().filter(|r| r["client"] == "python").collect();
    for run in &python {
        if run["rtt_us"].is_null() {
            assert!(run["note"].as_str().is_some_and(|n| !n.is_empty()), "{run}");
        }
    }
    // scripts/test-all.sh installs the package first and sets SENTINEL_REQUIRE_PYTHON=1: there
    // a skipped Python row is a failure, so that path cannot go untested silently.
    if std::env::var("SENTINEL_REQUIRE_PYTHON").is_ok_and(|v| v == "1") {
        assert_eq!(python.len(), 4, "the Python client's 4 variants ran (SENTINEL_REQUIRE_PYTHON=1): {report}");
        for run in &python {
            assert!(run["note"].is_null(), "a Python row was skipped (SENTINEL_REQUIRE_PYTHON=1): {run}");
            percentiles(run, "rtt_us").expect("Python rtt measured");
        }
        let notes = report["notes"].as_array().map(Vec::as_slice).unwrap_or_default();
        assert!(
            !notes.iter().any(|n| n.as_str().is_some_and(|n| n.contains("skipped"))),
            "nothing Python skipped (SENTINEL_REQUIRE_PYTHON=1): {notes:?}"
        );
    }
    assert!(report["targets"].as_array().is_some_and(|t| !t.is_empty()));
    assert!(dir.path().join("latency-cdf.svg").exists());
}
