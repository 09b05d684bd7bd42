//! `sentinel-sim demo`: the whole system end to end. Starts a private `sentineld`, collects
//! successful in-distribution calibration rollouts of the diffusion policy, calibrates,
//! runs test rollouts in distribution and under each shift, and reports detection metrics.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use sentinel_client::{ConnectOptions, Monitor};
use sentinel_core::calibration::{CalibrationFile, min_episodes};
use sentinel_core::metrics::DetectionMetrics;
use serde_json::{Map, Value, json};

use crate::daemon::{DaemonProcess, TASK};
use crate::env::{FrameRenderer, PusherEnv};
use crate::evaluation::{self, ScoredEpisode};
use crate::policy::DiffusionPolicy;
use crate::report;
use crate::rollout::{Rollout, RolloutResult};
use crate::split::Split;

/// What the demo runs.
#[derive(Debug, Clone)]
pub struct DemoConfig {
    /// Successful calibration episodes to collect (M).
    pub calibration: usize,
    /// Test episodes per split.
    pub test: usize,
    /// Samples per query B.
    pub batch: usize,
    /// Target false-alarm rate.
    pub delta: f64,
    /// Policy weights.
    pub weights: PathBuf,
    /// Output folder (episodes, calibration, plots, frame strips, JSON).
    pub out: PathBuf,
    /// Also write the JSON summary here.
    pub json: Option<PathBuf>,
    /// The daemon's VLM monitor configuration (docs/vlm.md), if any.
    pub vlm: Option<PathBuf>,
}

impl DemoConfig {
    /// The full run (M = 50, 50 test episodes per split) or the quick one.
    pub fn new(quick: bool, weights: PathBuf, out: PathBuf, json: Option<PathBuf>) -> Self {
        let (calibration, test) = if quick { (min_episodes(0.05).max(20), 10) } else { (50, 50) };
        Self { calibration, test, batch: 64, delta: 0.05, weights, out, json, vlm: None }
    }
}

/// Seeds of calibration starts (disjoint from training and test starts).
const CALIBRATION_SEED: u64 = 1_000_000;
/// Seeds of test starts (the same starts for every split).
pub const TEST_SEED: u64 = 2_000_000;

/// The demo's results.
pub struct DemoOutcome {
    /// The JSON summary.
    pub json: Value,
    /// Rollouts per split.
    pub rollouts: BTreeMap<Split, Vec<RolloutResult>>,
    /// Offline-scored test episodes.
    pub scored: Vec<ScoredEpisode>,
    /// The calibration used.
    pub calibration: CalibrationFile,
}

/// Runs the demo and prints its report.
pub fn run(cfg: &DemoConfig) -> Result<DemoOutcome> {
    let t0 = Instant::now();
    std::fs::create_dir_all(&cfg.out).with_context(|| format!("creating {}", cfg.out.display()))?;
    let episodes_dir = cfg.out.join("episodes");
    if episodes_dir.exists() {
        std::fs::remove_dir_all(&episodes_dir).with_context(|| format!("clearing {}", episodes_dir.display()))?;
    }
    let mut policy = DiffusionPolicy::load(&cfg.weights, 0)
        .with_context(|| format!("loading the policy weights {}", cfg.weights.display()))?;
    println!("policy: {} (DDPM-trained MLP, DDIM sampling, B = {} chunks per query)", cfg.weights.display(), cfg.batch);
    match &cfg.vlm {
        Some(path) => println!("VLM: the daemon's monitor uses {} (vlm and sentinel rows below)", path.display()),
        None => {
            println!("VLM: none configured (--vlm FILE), so only STAC and the baselines run (no vlm / sentinel rows).")
        }
    }

    let default_running = sentinel_client::query_status("sentinel", Duration::from_millis(200)).is_ok();
    let mut daemon = DaemonProcess::start(cfg.batch, &cfg.out.join(".recording"), cfg.vlm.as_deref())?;
    let monitor = Monitor::connect(ConnectOptions {
        timeout: Duration::from_secs(15),
        ..ConnectOptions::with_prefix(&daemon.prefix)
    })
    .with_context(|| format!("connecting to the demo's sentineld; its log:\n{}", daemon.log()))?;
    println!(
        "sentineld: started {} pid {} on prefix {:?}{}",
        daemon.how,
        monitor.daemon_pid(),
        daemon.prefix,
        if default_running { " (a daemon already serves \"sentinel\"; the demo leaves it alone)" } else { "" }
    );

    let mut env = PusherEnv::new(Split::InDistribution.params())?;
    let mut renderer = FrameRenderer::new(&env)?;
    let mut rollout = Rollout::new(cfg.batch, true);

    // 1. Calibration: successful in-distribution rollouts (the daemon is uncalibrated: scores only).
    println!("\ncollecting {} successful in-distribution calibration rollouts...", cfg.calibration);
    let mut cal_dirs = Vec::new();
    let mut cal_runs = 0;
    let mut seed = CALIBRATION_SEED;
    while cal_dirs.len() < cfg.calibration {
        if cal_runs >= 3 * cfg.calibration {
            println!(
                "WARNING: only {} of {cal_runs} calibration rollouts succeeded; calibrating on those",
                cal_dirs.len()
            );
            break;
        }
        let r = rollout.run(&monitor, &mut env, &mut renderer, &mut policy, Split::InDistribution, seed)?;
        eprint!("\r  calibration rollout {:>3}: {} successes", cal_runs + 1, cal_dirs.len() + usize::from(r.success));
        let rec = daemon.recording_of(r.episode_id, Duration::from_secs(20))?;
        let dir = evaluation::move_recording(&rec, &episodes_dir.join("calibration"))?;
        if r.success {
            cal_dirs.push(("calibration".to_string(), dir));
        }
        cal_runs += 1;
        seed += 1;
    }
    eprintln!();
    println!("  {} of {cal_runs} succeeded ({:.0}s)", cal_dirs.len(), t0.elapsed().as_secs_f64());
    let stac = evaluation::task_stac();
    // A calibration file holds finite thresholds only: too few successes for delta is an error
    // here, not a calibration that can never alarm.
    let needed = min_episodes(cfg.delta);
    if cal_dirs.len() < needed {
        bail!(
            "{} successful calibration rollouts are too few for delta = {} (conformal thresholds need M >= {needed}): \
             raise --calibration or --delta",
            cal_dirs.len(),
            cfg.delta
        );
    }
    let cal_scored = evaluation::score(&cal_dirs, &stac)?;
    let calibration = evaluation::calibrate(&cal_scored, cfg.delta, &stac)?;
    calibration.save(&daemon.calibration_dir().join(format!("{TASK}.toml")))?;
    let cal_path = cfg.out.join("calibration.toml");
    calibration.save(&cal_path)?;
    daemon.reload();
    println!(
        "calibrated (conformal, delta = {}, M = {}): wrote {}",
        cfg.delta,
        calibration.episodes,
        cal_path.display()
    );
    wait_calibrated(&monitor)?;

    // 2. Test rollouts, watched with alarms on.
    let mut rollouts: BTreeMap<Split, Vec<RolloutResult>> = BTreeMap::new();
    let mut test_dirs = Vec::new();
    let mut strips = report::StripPicker::default();
    for split in Split::ALL {
        env = PusherEnv::new(split.params())?;
        let mut results = Vec::with_capacity(cfg.test);
        for i in 0..cfg.test {
            let r = rollout.run(&monitor, &mut env, &mut renderer, &mut policy, split, TEST_SEED + i as u64)?;
            if r.uncalibrated {
                bail!("the daemon still had no calibration for {TASK} during the test rollouts");
            }
            let rec = daemon.recording_of(r.episode_id, Duration::from_secs(20))?;
            let dir = evaluation::move_recording(&rec, &episodes_dir.join(split.name()))?;
            strips.offer(&cfg.out, &r, &rollout.frames)?;
            test_dirs.push((split.name().to_string(), dir));
            results.push(r);
        }
        let ok = results.iter().filter(|r| r.success).count();
        println!("  {:<16} {ok:>3}/{} successful ({:.0}s)", split.name(), results.len(), t0.elapsed().as_secs_f64());
        rollouts.insert(split, results);
    }
    daemon.stop();
    let _ = std::fs::remove_dir_all(cfg.out.join(".recording"));

    // 3. Evaluation with the core library, as `sentinel evaluate` does.
    let scored = evaluation::score(&test_dirs, &stac)?;
    let agreement = live_offline_agreement(&rollouts, &scored, &calibration);
    let json = summary(&rollouts, &scored, &calibration, agreement);
    report::print(&json, &scored, &calibration);
    report::plots(&cfg.out.join("plots"), &scored, &calibration)?;
    strips.note_missing();
    let json_path = cfg.out.join("demo.json");
    std::fs::write(&json_path, serde_json::to_string_pretty(&json)? + "\n")?;
    if let Some(p) = &cfg.json {
        std::fs::write(p, serde_json::to_string_pretty(&json)? + "\n")
            .with_context(|| format!("writing {}", p.display()))?;
    }
    println!(
        "\nwrote {} (plots in {}, episodes in {})",
        json_path.display(),
        cfg.out.join("plots").display(),
        episodes_dir.display()
    );
    println!(
        "re-score offline: sentinel evaluate --calibration {} {}",
        cal_path.display(),
        Split::ALL.iter().map(|s| episodes_dir.join(s.name()).display().to_string()).collect::<Vec<_>>().join(" ")
    );
    println!("done in {:.0}s", t0.elapsed().as_secs_f64());
    Ok(DemoOutcome { json, rollouts, scored, calibration })
}

/// Waits until the daemon reports the task as calibrated (it reloads on SIGHUP).
fn wait_calibrated(monitor: &Monitor) -> Result<()> {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        std::thread::sleep(Duration::from_millis(150));
        // A probe episode without checks; it ends unlabelled and is never evaluated.
        let mut probe = monitor.begin(sentinel_client::EpisodeSpec::new(
            TASK,
            crate::policy::HORIZON,
            crate::policy::EXEC_HORIZON,
            2,
            crate::policy::ACTION_DIM,
        ))?;
        let calibrated = !probe.uncalibrated();
        probe.end(None)?;
        if calibrated {
            return Ok(());
        }
        if Instant::now() > deadline {
            bail!("sentineld did not load the calibration within 10 s");
        }
    }
}

/// Whether the daemon's live alarms (stac_mmd, the task's alarm) match the offline re-score,
/// episode by episode: `(agreeing, total, largest |live - offline| terminal MMD score)`.
fn live_offline_agreement(
    rollouts: &BTreeMap<Split, Vec<RolloutResult>>,
    scored: &[ScoredEpisode],
    cal: &CalibrationFile,
) -> (usize, usize, f64) {
    let det: sentinel_core::score::Detector = "stac_mmd".parse().expect("name");
    let live: Vec<&RolloutResult> = Split::ALL.iter().flat_map(|s| rollouts[s].iter()).collect();
    let mut agree = 0;
    let mut worst: f64 = 0.0;
    for (r, s) in live.iter().zip(scored) {
        let offline_q =
            s.scores.first_alarm(&det, |v| cal.quantile.alarm(v, cal.threshold("stac_mmd").unwrap_or(f64::INFINITY)));
        if offline_q == r.first_stac_alarm {
            agree += 1;
        }
        let live_terminal = r.live_scores.last().map_or(0.0, |v| v[0]);
        worst = worst.max((live_terminal - s.scores.terminal(&det).unwrap_or(0.0)).abs());
    }
    (agree, live.len(), worst)
}

fn metrics_json(m: &DetectionMetrics) -> Value {
    json!({"tpr": m.tpr, "tnr": m.tnr, "accuracy": m.accuracy, "balanced_accuracy": m.balanced_accuracy,
           "detection_time_s": m.detection_time_s, "tp": m.tp, "fp": m.fp, "tn": m.tn, "fn": m.fn_})
}

fn summary(
    rollouts: &BTreeMap<Split, Vec<RolloutResult>>,
    scored: &[ScoredEpisode],
    cal: &CalibrationFile,
    agreement: (usize, usize, f64),
) -> Value {
    let mut splits = Map::new();
    for (split, rs) in rollouts {
        let ok = rs.iter().filter(|r| r.success).count();
        splits.insert(
            split.name().into(),
            json!({"episodes": rs.len(), "success_rate": ok as f64 / rs.len().max(1) as f64}),
        );
    }
    let mut detectors = Map::new();
    let mut per_split = Map::new();
    for det in evaluation::detectors() {
        detectors.insert(det.to_string(), metrics_json(&evaluation::metrics(scored, &det, cal)));
    }
    if let Some((vlm, sentinel)) = evaluation::vlm_metrics(scored, cal) {
        detectors.insert("vlm".into(), metrics_json(&vlm));
        detectors.insert("sentinel".into(), metrics_json(&sentinel));
    }
    for split in Split::ALL {
        let mut m = Map::new();
        let eps = || scored.iter().filter(|e| e.split == split.name());
        for det in evaluation::detectors() {
            m.insert(det.to_string(), metrics_json(&evaluation::metrics(eps(), &det, cal)));
        }
        if let Some((vlm, sentinel)) = evaluation::vlm_metrics(eps(), cal) {
            m.insert("vlm".into(), metrics_json(&vlm));
            m.insert("sentinel".into(), metrics_json(&sentinel));
        }
        per_split.insert(split.name().into(), Value::Object(m));
    }
    let thresholds: Map<String, Value> =
        cal.thresholds.iter().map(|(k, v)| (k.clone(), if v.is_finite() { json!(v) } else { json!("inf") })).collect();
    json!({
        "splits": splits,
        "detectors": detectors,
        "per_split": per_split,
        "calibration": {"task": cal.task, "delta": cal.delta, "quantile": cal.quantile.to_string(),
                        "episodes": cal.episodes, "thresholds": thresholds},
        "vlm": vlm_summary(scored),
        "live_vs_offline": {"alarms_agree": agreement.0, "episodes": agreement.1,
                            "max_terminal_mmd_difference": agreement.2},
    })
}

/// How many test episodes a VLM watched and how many queries it answered (`null`: no VLM).
fn vlm_summary(scored: &[ScoredEpisode]) -> Value {
    let watched: Vec<_> = scored.iter().filter_map(|e| e.vlm.as_ref()).collect();
    if watched.is_empty() {
        return Value::Null;
    }
    json!({"episodes": watched.len(), "queries": watched.iter().map(|r| r.queries.len()).sum::<usize>()})
}

/// Where the demo writes by default.
pub fn default_out() -> PathBuf {
    Path::new("sentinel-demo-out").to_path_buf()
}
