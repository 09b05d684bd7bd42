//! Issue 21 at CI size: an end storm (16 pusht-shaped client processes at 10 Hz, 8 of them END,
//! close and exit at once while the other 8 keep checking) and a join burst (32 processes at
//! once, 10 checks each), every client with the default 2 s timeout. Asserts counts only: no
//! timeout, no error, no lost check (the figures are printed; full size: docs/latency.md).

use std::process::Command;

use serde_json::Value;

mod common;
use common::sentineld;

fn count(v: &Value, key: &str) -> u64 {
    v[key].as_u64().unwrap_or_else(|| panic!("{key} is a count in {v}"))
}

/// Asserts a tally of checks: `checks` at least `min`, nothing failed or lost.
fn assert_clean(report: &Value, key: &str, min: u64) {
    let t = &report[key];
    assert!(count(t, "checks") >= min, "{key}: too few checks in {t}");
    assert_eq!(count(t, "timeouts"), 0, "{key}: timeouts in {t}");
    assert_eq!(count(t, "errors"), 0, "{key}: errors in {t}");
    assert_eq!(count(t, "lost"), 0, "{key}: lost checks in {t}");
    assert!(t["rtt_ms"]["max"].as_f64().is_some(), "{key}: answered checks in {t}");
}

fn storm(extra: &[&str]) -> Value {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("storm.json");
    let status = Command::new(env!("CARGO_BIN_EXE_sentinel-bench"))
        .args(["storm", "--clients", "16", "--leave", "8", "--join", "32", "--join-checks", "10"])
        .args(["--steady-s", "1.5", "--after-s", "3"])
        .args(extra)
        .arg("--json")
        .arg(&out)
        .arg("--sentineld")
        .arg(sentineld())
        .status()
        .expect("sentinel-bench runs");
    assert!(status.success(), "sentinel-bench storm failed");
    serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap()
}

#[test]
fn end_storm_and_join_burst_lose_nothing_and_time_nothing_out() {
    let report = storm(&["--record"]);
    assert_eq!(count(&report, "clients"), 16);
    assert_eq!(count(&report, "leave"), 8);
    // 16 clients x 1.5 s at 10 Hz before the leave; 8 survivors x 3 s after it (with slack for
    // a loaded machine: the counts only have to show that checking went on).
    assert_clean(&report, "steady", 16 * 5);
    assert_clean(&report, "after_leave", 8 * 10);
    assert_eq!(count(&report, "storm_client_errors"), 0, "{report}");
    assert_eq!(count(&report, "join"), 32);
    assert_clean(&report, "join_checks", 32 * 10);
    assert_eq!(count(&report["join_checks"], "checks"), 32 * 10, "every joining process made its 10 checks");
    assert_eq!(count(&report, "join_client_errors"), 0, "{report}");
    // After the burst the daemon gives the memory of the ended episodes back: its RSS returns
    // near idle (a generous bound: well under the 48 recorded episodes' buffers).
    let rss = &report["daemon_rss_kib"];
    let (idle, peak, after) = (count(rss, "idle"), count(rss, "peak"), count(rss, "after"));
    assert!(after <= idle + 48 * 1024, "RSS {after} KiB after the burst, {idle} KiB idle, {peak} KiB peak");
}
