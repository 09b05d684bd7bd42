//! `sentinel demo` / `sentinel-sim demo`: the whole system end to end. Starts a private
//! `sentineld`, collects successful in-distribution calibration rollouts of the diffusion
//! policy, calibrates, runs test rollouts in distribution and under each shift, and reports
//! detection metrics.
//!
//! [`DemoArgs`] is the command line (a clap `Args` struct, so any binary can embed the
//! subcommand with its real `--help`) and [`run`] the entry point.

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
use crate::progress::{Goal, Progress};
use crate::report;
use crate::rollout::{Rollout, RolloutResult};
use crate::split::Split;

/// Calibrate on in-distribution rollouts, test under shifts, report detection metrics: a
/// simulated pusher driven by a trained diffusion policy, every query checked by a private
/// `sentineld` (docs/sim.md).
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Fewer episodes (M = 20 calibration, 10 test per split): a few minutes on 2 cores.
    #[arg(long)]
    pub quick: bool,
    /// Write the JSON summary to FILE too.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Output folder: episodes, calibration.toml, plots, frame strips, demo.json.
    #[arg(long, value_name = "DIR", default_value = DEFAULT_OUT)]
    pub out: PathBuf,
    /// Policy weights (safetensors) [default: $SENTINEL_SIM_WEIGHTS, else the committed
    /// sim/weights/pusher-policy.safetensors under the current folder or the repository this
    /// executable was built in (its ../../)].
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// Successful calibration episodes M (overrides --quick's).
    #[arg(long, value_name = "M")]
    pub calibration: Option<usize>,
    /// Test episodes per split (overrides --quick's).
    #[arg(long, value_name = "N")]
    pub test: Option<usize>,
    /// Samples per query B.
    #[arg(long, value_name = "B", default_value_t = 64)]
    pub batch: usize,
    /// Conformal false-alarm level delta; M must be at least the smallest M at which delta
    /// gives finite thresholds (19 at 0.05).
    #[arg(long, value_name = "DELTA", default_value_t = 0.05)]
    pub delta: f64,
    /// The daemon's VLM monitor configuration (docs/vlm.md): adds the vlm and combined
    /// sentinel rows.
    #[arg(long, value_name = "FILE")]
    pub vlm: Option<PathBuf>,
}

impl DemoArgs {
    /// What these options run: `--quick`'s or the full sizes, overridden by `--calibration`
    /// and `--test`; the weights resolved ([`crate::weights::default_weights`]) when not given.
    pub fn config(&self) -> Result<DemoConfig> {
        let weights = match &self.weights {
            Some(w) => w.clone(),
            None => crate::weights::default_weights(true)?,
        };
        if self.batch < 2 {
            bail!("--batch {}: STAC needs at least 2 samples per query", self.batch);
        }
        if !(self.delta > 0.0 && self.delta < 1.0) {
            bail!("--delta {}: must be in (0, 1)", self.delta);
        }
        let mut cfg = DemoConfig::new(self.quick, weights, self.out.clone(), self.json.clone());
        cfg.calibration = self.calibration.unwrap_or(cfg.calibration);
        cfg.test = self.test.unwrap_or(cfg.test);
        cfg.batch = self.batch;
        cfg.delta = self.delta;
        cfg.vlm = self.vlm.clone();
        Ok(cfg)
    }
}

/// Runs the demo these options say and prints its report (the entry point of `sentinel demo`
/// and `sentinel-sim demo`).
pub fn run(args: &DemoArgs) -> Result<DemoOutcome> {
    run_config(&args.config()?)
}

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

/// Runs the demo `cfg` says and prints its report.
pub fn run_config(cfg: &DemoConfig) -> Result<DemoOutcome> {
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
    let mut progress = Progress::new("calibration", Goal::Successes(cfg.calibration as u64));
    while cal_dirs.len() < cfg.calibration {
        if cal_runs >= 3 * cfg.calibration {
            progress.println(&format!(
                "WARNING: only {} of {cal_runs} calibration rollouts succeeded; calibrating on those",
                cal_dirs.len()
            ));
            break;
        }
        let r = rollout.run(&monitor, &mut env, &mut renderer, &mut policy, Split::InDistribution, seed)?;
        let rec = daemon.recording_of(r.episode_id, Duration::from_secs(20))?;
        let dir = evaluation::move_recording(&rec, &episodes_dir.join("calibration"))?;
        if r.success {
            cal_dirs.push(("calibration".to_string(), dir));
        }
        progress.rollout(r.success);
        cal_runs += 1;
        seed += 1;
    }
    progress.finish();
    println!("  {} of {cal_runs} succeeded ({:.0}s)", cal_dirs.len(), t0.elapsed().as_secs_f64());
    let stac = evaluation::task_stac();
    // A calibration file holds finite thresholds only: too few successes for delta is an error
    // here, not a calibration that can never alarm.
    let needed = min_episodes(cfg.delta);
    if cal_dirs.len() < needed {
        bail!(
            "{} too few for delta = {} (conformal thresholds need M >= {needed}): \
             raise --calibration or --delta",
            sentinel_core::calibration::counted(
                cal_dirs.len(),
                "successful calibration rollout is",
                "successful calibration rollouts are"
            ),
            cfg.delta
        );
    }
    let cal_scored = evaluation::score(&cal_dirs, &stac)?;
    let calibration = evaluation::calibrate(&cal_scored, cfg.delta, &stac)?;
    calibration.save(&daemon.calibration_dir().join(format!("{TASK}.toml")))?;
    let cal_path = cfg.out.join("calibration.toml");
    calibration.save(&cal_path)?;
    // The band threshold from the same episodes, compared offline (the daemon uses the constant).
    let band = evaluation::calibrate_band(&cal_scored, cfg.delta, &stac)?;
    if let Some(b) = &band {
        b.save(&cfg.out.join("calibration-band.toml"))?;
    }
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
        let mut progress = Progress::new(split.name(), Goal::Rollouts(cfg.test as u64));
        for i in 0..cfg.test {
            let r = rollout.run(&monitor, &mut env, &mut renderer, &mut policy, split, TEST_SEED + i as u64)?;
            if r.uncalibrated {
                bail!("the daemon still had no calibration for {TASK} during the test rollouts");
            }
            let rec = daemon.recording_of(r.episode_id, Duration::from_secs(20))?;
            let dir = evaluation::move_recording(&rec, &episodes_dir.join(split.name()))?;
            for note in strips.offer(&cfg.out, &r, &rollout.frames)? {
                progress.println(&note);
            }
            test_dirs.push((split.name().to_string(), dir));
            progress.rollout(r.success);
            results.push(r);
        }
        progress.finish();
        let ok = results.iter().filter(|r| r.success).count();
        println!("  {:<16} {ok:>3}/{} successful ({:.0}s)", split.name(), results.len(), t0.elapsed().as_secs_f64());
        rollouts.insert(split, results);
    }
    daemon.stop();
    let _ = std::fs::remove_dir_all(cfg.out.join(".recording"));

    // 3. Evaluation with the core library, as `sentinel evaluate` does.
    let scored = evaluation::score(&test_dirs, &stac)?;
    let agreement = live_offline_agreement(&rollouts, &scored, &calibration);
    let mut json = summary(&rollouts, &scored, &calibration, agreement);
    json["band"] = band_json(&scored, band.as_ref());
    report::print(&json, &scored, &calibration);
    report::plots(&cfg.out.join("plots"), &scored, &calibration)?;
    for note in report::rerun_files(&cfg.out.join("plots"), &test_dirs, &cal_path) {
        println!("rerun: {note}");
    }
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
        let offline_q = s.scores.scores.get(&det).and_then(|scores| cal.first_alarm("stac_mmd", scores));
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
           "detection_time_s": m.detection_time_s, "detection_time_median_s": m.detection_time_median_s,
           "detection_time_p90_s": m.detection_time_p90_s, "tp": m.tp, "fp": m.fp, "tn": m.tn, "fn": m.fn_})
}

/// A detector's metrics under `cal` with the AUROC of its terminal score (threshold-free).
fn detector_json<'a>(
    episodes: impl IntoIterator<Item = &'a ScoredEpisode> + Clone,
    det: &sentinel_core::score::Detector,
    cal: &CalibrationFile,
) -> Value {
    let mut v = metrics_json(&evaluation::metrics(episodes.clone(), det, cal));
    v["auroc"] = json!(evaluation::auroc(episodes, det));
    v
}

/// The STAC detectors under the band threshold fitted on the same calibration episodes
/// (offline, beside the constant threshold the daemon used): per split and combined.
fn band_json(scored: &[ScoredEpisode], band: Option<&CalibrationFile>) -> Value {
    let Some(band) = band else { return Value::Null };
    let stac = || evaluation::detectors().into_iter().filter(|d| d.is_stac());
    let mut out = Map::new();
    out.insert("combined".into(), stac().map(|d| (d.to_string(), detector_json(scored, &d, band))).collect());
    for split in Split::ALL {
        let eps: Vec<&ScoredEpisode> = scored.iter().filter(|e| e.split == split.name()).collect();
        let m: Map<String, Value> =
            stac().map(|d| (d.to_string(), detector_json(eps.iter().copied(), &d, band))).collect();
        out.insert(split.name().into(), Value::Object(m));
    }
    Value::Object(out)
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
        detectors.insert(det.to_string(), detector_json(scored, &det, cal));
    }
    if let Some((vlm, sentinel)) = evaluation::vlm_metrics(scored, cal) {
        detectors.insert("vlm".into(), metrics_json(&vlm));
        detectors.insert("sentinel".into(), metrics_json(&sentinel));
    }
    for split in Split::ALL {
        let mut m = Map::new();
        let eps = || scored.iter().filter(|e| e.split == split.name());
        for det in evaluation::detectors() {
            m.insert(det.to_string(), detector_json(eps(), &det, cal));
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

/// Where the demo writes by default (`--out`).
pub const DEFAULT_OUT: &str = "sentinel-demo-out";

/// Where the demo writes by default, as a path.
pub fn default_out() -> PathBuf {
    Path::new(DEFAULT_OUT).to_path_buf()
}

#[cfg(test)]
mod tests {
    use clap::{Args, FromArgMatches};

    use super::*;

    fn command() -> clap::Command {
        DemoArgs::augment_args(clap::Command::new("demo"))
    }

    fn parse(args: &[&str]) -> Result<DemoArgs, clap::Error> {
        let m = command().try_get_matches_from(std::iter::once("demo").chain(args.iter().copied()))?;
        DemoArgs::from_arg_matches(&m)
    }

    #[test]
    fn the_help_shows_every_option_and_no_build_machine_path() {
        let help = command().render_long_help().to_string();
        for opt in [
            "--quick",
            "--json <FILE>",
            "--out <DIR>",
            "--weights <FILE>",
            "--calibration <M>",
            "--test <N>",
            "--batch <B>",
            "--delta <DELTA>",
            "--vlm <FILE>",
            "[default: sentinel-demo-out]",
            "SENTINEL_SIM_WEIGHTS",
        ] {
            assert!(help.contains(opt), "help lacks {opt}:\n{help}");
        }
        assert!(!help.contains(env!("CARGO_MANIFEST_DIR")), "no path of the build machine:\n{help}");
        assert!(!help.contains("[REST]"), "{help}");
    }

    #[test]
    fn options_give_the_run_sizes() {
        let w = ["--weights", "w.safetensors"];
        let quick = parse(&[&w[..], &["--quick"]].concat()).unwrap().config().unwrap();
        assert_eq!((quick.calibration, quick.test, quick.batch, quick.delta), (20, 10, 64, 0.05));
        assert_eq!(quick.out, Path::new(DEFAULT_OUT));
        let full = parse(&w).unwrap().config().unwrap();
        assert_eq!((full.calibration, full.test), (50, 50));
        let small =
            parse(&[&w[..], &["--calibration", "2", "--delta", "0.5", "--test", "1", "--batch", "16"]].concat())
                .unwrap()
                .config()
                .unwrap();
        assert_eq!((small.calibration, small.test, small.batch, small.delta), (2, 1, 16, 0.5));
        assert_eq!(small.weights, Path::new("w.safetensors"));
    }

    #[test]
    fn bad_options_are_refused_with_their_name() {
        let w = ["--weights", "w.safetensors"];
        let err = parse(&[&w[..], &["--batch", "1"]].concat()).unwrap().config().unwrap_err().to_string();
        assert!(err.contains("--batch 1"), "{err}");
        let err = parse(&[&w[..], &["--delta", "1.5"]].concat()).unwrap().config().unwrap_err().to_string();
        assert!(err.contains("--delta 1.5"), "{err}");
        assert!(parse(&["--batch", "many"]).is_err());
        assert!(parse(&["--rest"]).is_err());
    }
}
