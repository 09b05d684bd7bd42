//! `sentinel evaluate` on episodes whose recordings hold VLM answers (`vlm.json`): the `vlm`
//! and combined `sentinel` rows, checked against counts and times worked out by hand.

use std::path::Path;
use std::process::Command;

use sentinel_core::episode::{Episode, EpisodeMeta};
use sentinel_core::vlm::{VlmQueryRecord, VlmRecord, VlmState, VlmStatus};
use serde_json::Value;

const B: usize = 4;
const H: usize = 4;
const K: usize = 2;
const Q: usize = 6;

/// An episode of Q queries whose samples are all 0 before query `jump` and all 5 from it on (so
/// STAC's MMD is 0 except at the jump), with VLM answers at `vlm` = [(time, failure?)].
fn write_episode(root: &Path, name: &str, success: bool, jump: Option<usize>, vlm: &[(f64, bool)]) {
    let mut meta = EpisodeMeta::new("toy", H, K, 1, 10.0);
    meta.success = Some(success);
    let mut actions = Vec::new();
    for q in 0..Q {
        let v = if jump.is_some_and(|j| q >= j) { 5.0 } else { 0.0 };
        actions.extend(std::iter::repeat_n(v, B * H));
    }
    let episode = Episode { meta, batch: B, queries: Q, actions, executed: None, scalars: None, frames: None };
    let dir = root.join(name);
    episode.save_atomic(&dir).unwrap();
    if vlm.is_empty() {
        return;
    }
    let queries = vlm
        .iter()
        .enumerate()
        .map(|(i, &(time_s, failure))| VlmQueryRecord {
            index: i as u32,
            step: (time_s * 10.0).round() as i64,
            time_s,
            video_steps: vec![0],
            state: if failure { VlmState::Failure } else { VlmState::Ok },
            counts_as_failure: failure,
            answers: vec![],
        })
        .collect();
    VlmRecord::new("toy", VlmStatus::default(), queries).save(&dir).unwrap();
}

#[test]
fn evaluate_prints_vlm_and_sentinel_rows() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("episodes");
    // STAC alarms at the jump query q (t = q k / rate = 0.2 q s); the VLM at its first failure.
    write_episode(&root, "a", false, Some(3), &[(0.3, true), (0.9, true)]); // STAC 0.6, VLM 0.3: sentinel 0.3
    write_episode(&root, "b", false, None, &[(0.4, false), (0.8, true)]); // VLM 0.8
    write_episode(&root, "c", false, Some(2), &[(0.5, false)]); // STAC 0.4, VLM none: sentinel 0.4
    write_episode(&root, "d", true, None, &[(0.5, false)]); // nothing
    write_episode(&root, "e", true, None, &[(0.5, true)]); // VLM 0.5: a false positive
    let calibration = tmp.path().join("toy.toml");
    std::fs::write(
        &calibration,
        sentinel_core::calibration::seal(
        "format = \"sentinel.calibration.v2\"\ntask = \"toy\"\ndelta = 0.05\nquantile = \"conformal\"\nepisodes = 10\n\
         [stac]\nmmd_gamma = 1.0\nkde_bandwidth = 1.0\nalarm = [\"stac_mmd\"]\n[thresholds]\nstac_mmd = 0.5\n",
        ),
    )
    .unwrap();
    let run = |json: bool| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_sentinel"));
        cmd.arg("evaluate").arg("--calibration").arg(&calibration).arg(&root);
        if json {
            cmd.args(["--json", "-"]);
        }
        let out = cmd.output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8(out.stdout).unwrap()
    };
    let json: Value = serde_json::from_str(&run(true)).unwrap();
    let row = |name: &str| json["detectors"][name].clone();
    let counts = |name: &str| {
        let r = row(name);
        [&r["tp"], &r["fp"], &r["tn"], &r["fn"]].map(|v| v.as_u64().unwrap())
    };
    let close = |v: &Value, want: f64| (v.as_f64().unwrap() - want).abs() < 1e-9;
    assert_eq!(counts("stac_mmd"), [2, 0, 2, 1], "{json:#}");
    assert_eq!(counts("vlm"), [2, 1, 1, 1]);
    assert!(close(&row("vlm")["detection_time_s"], (0.3 + 0.8) / 2.0));
    assert!(close(&row("vlm")["tpr"], 2.0 / 3.0) && close(&row("vlm")["tnr"], 0.5));
    assert_eq!(counts("sentinel"), [3, 1, 1, 0]);
    assert!(close(&row("sentinel")["detection_time_s"], (0.3 + 0.8 + 0.4) / 3.0));
    assert!(close(&row("sentinel")["balanced_accuracy"], (1.0 + 0.5) / 2.0));
    let a =
        json["per_episode"].as_array().unwrap().iter().find(|e| e["path"].as_str().unwrap().ends_with("/a")).unwrap();
    assert!(close(&a["first_alarm_s"]["sentinel"], 0.3) && close(&a["first_alarm_s"]["stac_mmd"], 0.6));

    let table = run(false);
    for name in ["stac_mmd", "vlm", "sentinel"] {
        assert!(table.lines().any(|l| l.trim_start().starts_with(name)), "{name} row missing:\n{table}");
    }
}

#[test]
fn evaluate_without_vlm_answers_has_no_vlm_rows() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("episodes");
    write_episode(&root, "a", false, Some(3), &[]);
    write_episode(&root, "b", true, None, &[]);
    let calibration = tmp.path().join("toy.toml");
    std::fs::write(
        &calibration,
        sentinel_core::calibration::seal(
        "format = \"sentinel.calibration.v2\"\ntask = \"toy\"\ndelta = 0.05\nquantile = \"conformal\"\nepisodes = 10\n\
         [stac]\nmmd_gamma = 1.0\nkde_bandwidth = 1.0\n[thresholds]\nstac_mmd = 0.5\n",
        ),
    )
    .unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_sentinel"))
        .args(["evaluate", "--json", "-", "--calibration"])
        .arg(&calibration)
        .arg(&root)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let json: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(json["detectors"].get("stac_mmd").is_some() && json["detectors"].get("vlm").is_none(), "{json:#}");
}
