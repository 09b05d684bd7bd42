//! `sentinel evaluate --calibration FILE EPISODES...`: detection metrics on labelled episodes.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use sentinel_core::calibration::{CalibrationFile, ThresholdKind};
use sentinel_core::metrics::{DetectionMetrics, EpisodeOutcome};
use sentinel_core::task::VLM_ALARM;
use sentinel_core::vlm::VlmRecord;
use serde_json::{Map, Value, json};

use crate::batch::{self, Scored};
use crate::detection::{DetectorResult, evaluate};
use crate::plots::{self, PlotFormat};
use crate::settings::Setup;
use sentinel_core::table::{Table, number};

/// Flags of `sentinel evaluate`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Calibration file written by `sentinel calibrate` (its STAC settings are used).
    #[arg(long, value_name = "FILE")]
    pub calibration: PathBuf,
    /// Episode directories, or folders containing them (unlabelled episodes are skipped).
    #[arg(required = true)]
    pub episodes: Vec<PathBuf>,
    /// Write the metrics as JSON to FILE ("-": stdout, instead of the table).
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Write one plot per detector into DIR: cumulative scores of successful and failed
    /// episodes over time against the threshold.
    #[arg(long, value_name = "DIR")]
    pub plots: Option<PathBuf>,
    /// Plot file format.
    #[arg(long, value_enum, default_value_t = PlotFormat::Svg)]
    pub plot_format: PlotFormat,
    /// Exit with an error if any episode could not be processed.
    #[arg(long)]
    pub strict: bool,
}

pub fn run(args: Args) -> Result<ExitCode> {
    let calibration = CalibrationFile::load(&args.calibration)?;
    let setup = Setup::from_calibration(&calibration);
    let (paths, mut failures) = batch::discover(&args.episodes);
    let (scored, load_failures, skipped) = batch::score_all(&paths, &setup, "evaluate", |meta| match meta.success {
        Some(_) => Ok(()),
        None => Err("unlabelled".into()),
    });
    failures.extend(load_failures);
    batch::report_failures(&failures, scored.len() + skipped.len());
    if scored.is_empty() {
        bail!(
            "no labelled episode could be scored ({} found, {} unlabelled, {} with errors)",
            paths.len(),
            skipped.len(),
            failures.len()
        );
    }
    if let Some(other) = scored.iter().find(|s| !calibration.task.split('+').any(|t| t == s.meta.task)) {
        eprintln!(
            "warning: {} is recorded for task {:?}, the calibration is for {:?}",
            other.path.display(),
            other.meta.task,
            calibration.task
        );
    }

    let results = evaluate(&calibration, &scored);
    let alarm_set: Vec<&str> = calibration.stac.alarm.iter().map(String::as_str).collect();
    let vlm_rows = vlm_rows(&calibration, &scored, &results, &mut failures);

    let json_out = to_json(&args, &calibration, &scored, &results, &vlm_rows, &failures, skipped.len());
    match args.json.as_deref() {
        Some(p) if p.as_os_str() == "-" => outln!("{}", serde_json::to_string_pretty(&json_out)?),
        other => {
            if let Some(p) = other {
                std::fs::write(p, serde_json::to_string_pretty(&json_out)? + "\n")
                    .with_context(|| format!("writing {}", p.display()))?;
            }
            let (succ, fail) = (
                scored.iter().filter(|s| s.meta.success == Some(true)).count(),
                scored.iter().filter(|s| s.meta.success == Some(false)).count(),
            );
            outln!(
                "evaluated {} episodes ({succ} successful, {fail} failed; {} unlabelled skipped) against {}",
                scored.len(),
                skipped.len(),
                args.calibration.display()
            );
            outln!(
                "calibration: task {}, {} rule, delta = {}, {} episodes; * = the task's alarm\n",
                calibration.task,
                calibration.quantile,
                calibration.delta,
                calibration.episodes
            );
            let mut t = Table::numeric([
                "detector",
                "threshold",
                "TP",
                "FP",
                "TN",
                "FN",
                "TPR",
                "TNR",
                "accuracy",
                "bal_acc",
                "det_time_s",
                "det_med_s",
                "det_p90_s",
                "AUROC",
            ])
            .without_header_rule();
            let band = calibration.threshold == ThresholdKind::Band;
            for r in &results {
                let name = r.detector.to_string();
                let mark = if alarm_set.contains(&name.as_str()) { " *" } else { "" };
                let threshold =
                    if band { format!("band <= {}", number(Some(r.threshold))) } else { number(Some(r.threshold)) };
                let mut row = metrics_row(format!("{name}{mark}"), threshold, &r.metrics);
                row.push(number(r.auroc));
                t.row(row)?;
            }
            for r in &vlm_rows {
                let mut row = metrics_row(r.name.to_string(), "-".into(), &r.metrics);
                row.push("-".into());
                t.row(row)?;
            }
            out!("{}", t.render());
            if let Some(first) = results.first() {
                let mut running = Table::numeric(
                    std::iter::once("running AUROC".to_string())
                        .chain(first.auroc_running.iter().map(|(at, _)| format!("t = {at:.1} s")))
                        .collect::<Vec<_>>(),
                )
                .without_header_rule();
                for r in &results {
                    running.row(
                        std::iter::once(r.detector.to_string()).chain(r.auroc_running.iter().map(|(_, a)| number(*a))),
                    )?;
                }
                outln!("\nthreshold-free: AUROC of the cumulative score so far (failure positive)");
                out!("{}", running.render());
            }
            if let Some(r) = vlm_rows.first() {
                outln!(
                    "\nvlm: the recorded VLM answers (vlm.json) of {} episode(s), alarm at the first query counted as \
                     a failure (time asked); sentinel: {} OR vlm, the earlier alarm",
                    r.metrics.episodes(),
                    stac_alarm_names(&calibration).join(" OR ")
                );
            }
            if let Some(p) = other {
                outln!("\nwrote {}", p.display());
            }
        }
    }

    if let Some(dir) = &args.plots {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        for r in &results {
            match plots::cumulative_scores(dir, args.plot_format, r, &calibration, &scored) {
                Ok(path) => eprintln!("plot: {}", path.display()),
                Err(e) => eprintln!("warning: plot of {} not written: {e:#}", r.detector),
            }
        }
    }
    if args.strict && !failures.is_empty() {
        bail!("{} input(s) could not be processed (--strict)", failures.len());
    }
    Ok(ExitCode::SUCCESS)
}

/// A detector row that is not a calibrated score: `vlm` and the combined `sentinel`.
pub struct CombinedResult {
    pub name: &'static str,
    pub metrics: DetectionMetrics,
    /// Per scored episode (same order): seconds to the first alarm (`None` also for episodes
    /// without VLM answers, which these rows leave out).
    pub first_alarm_s: Vec<Option<f64>>,
}

/// The task's STAC alarm detectors (the calibration's alarm list without `vlm`).
fn stac_alarm_names(calibration: &CalibrationFile) -> Vec<&str> {
    calibration.stac.alarm.iter().map(String::as_str).filter(|n| *n != VLM_ALARM).collect()
}

/// The `vlm` and `sentinel` rows, over the episodes whose recordings hold VLM answers; none when
/// no episode does. Sentinel = the task's STAC alarm detectors OR the VLM, detected at the earlier.
fn vlm_rows(
    calibration: &CalibrationFile,
    scored: &[Scored],
    results: &[DetectorResult],
    failures: &mut Vec<batch::Failure>,
) -> Vec<CombinedResult> {
    let records: Vec<Option<VlmRecord>> = scored
        .iter()
        .map(|s| match VlmRecord::load(&s.path) {
            Ok(r) => r,
            Err(e) => {
                eprintln!("warning: {e}");
                failures.push(batch::Failure { path: s.path.clone(), error: e.to_string() });
                None
            }
        })
        .collect();
    let with = records.iter().filter(|r| r.is_some()).count();
    if with == 0 {
        return Vec::new();
    }
    if with < scored.len() {
        eprintln!(
            "warning: {} of {} episodes hold no VLM answers (vlm.json); the vlm and sentinel rows leave them out",
            scored.len() - with,
            scored.len()
        );
    }
    let stac: Vec<&DetectorResult> =
        results.iter().filter(|r| stac_alarm_names(calibration).contains(&r.detector.to_string().as_str())).collect();
    let (mut vlm, mut sentinel) = (Vec::new(), Vec::new());
    let (mut vlm_first, mut sentinel_first) = (Vec::new(), Vec::new());
    for (i, (s, record)) in scored.iter().zip(&records).enumerate() {
        let (Some(success), Some(record)) = (s.meta.success, record) else {
            vlm_first.push(None);
            sentinel_first.push(None);
            continue;
        };
        let v = record.first_failure_s();
        let stac_first = stac.iter().filter_map(|r| r.first_alarm_s[i]).reduce(f64::min);
        let both = [v, stac_first].into_iter().flatten().reduce(f64::min);
        vlm.push(EpisodeOutcome { success, first_alarm_s: v });
        sentinel.push(EpisodeOutcome { success, first_alarm_s: both });
        vlm_first.push(v);
        sentinel_first.push(both);
    }
    vec![
        CombinedResult { name: "vlm", metrics: DetectionMetrics::from_outcomes(&vlm), first_alarm_s: vlm_first },
        CombinedResult {
            name: "sentinel",
            metrics: DetectionMetrics::from_outcomes(&sentinel),
            first_alarm_s: sentinel_first,
        },
    ]
}

fn to_json(
    args: &Args,
    calibration: &CalibrationFile,
    scored: &[Scored],
    results: &[DetectorResult],
    vlm_rows: &[CombinedResult],
    failures: &[batch::Failure],
    skipped: usize,
) -> Value {
    let mut detectors: Map<String, Value> = results
        .iter()
        .map(|r| {
            let mut v = serde_json::to_value(r.metrics).expect("metrics serialise");
            v["threshold"] = json!(finite_or_string(r.threshold));
            v["episodes"] = json!(r.metrics.episodes());
            v["auroc"] = json!(r.auroc);
            v["auroc_running"] =
                r.auroc_running.iter().map(|(at, a)| json!({"t_s": at, "auroc": a})).collect::<Vec<_>>().into();
            (r.detector.to_string(), v)
        })
        .collect();
    for r in vlm_rows {
        let mut v = serde_json::to_value(r.metrics).expect("metrics serialise");
        v["threshold"] = Value::Null;
        v["episodes"] = json!(r.metrics.episodes());
        detectors.insert(r.name.to_owned(), v);
    }
    let per_episode: Vec<Value> = scored
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let alarms: BTreeMap<String, Option<f64>> = results
                .iter()
                .map(|r| (r.detector.to_string(), r.first_alarm_s[i]))
                .chain(vlm_rows.iter().map(|r| (r.name.to_owned(), r.first_alarm_s[i])))
                .collect();
            let terminal: BTreeMap<String, Option<f64>> =
                results.iter().map(|r| (r.detector.to_string(), s.scores.terminal(&r.detector))).collect();
            json!({"path": s.path, "success": s.meta.success, "queries": s.scores.queries,
                   "first_alarm_s": alarms, "terminal_scores": terminal})
        })
        .collect();
    json!({
        "episodes": scored.len(),
        "calibration": args.calibration,
        "task": calibration.task,
        "quantile": calibration.quantile,
        "threshold": calibration.threshold,
        "delta": calibration.delta,
        "alarm": calibration.stac.alarm,
        "detectors": detectors,
        "per_episode": per_episode,
        "skipped_unlabelled": skipped,
        "failed": failures,
    })
}

/// JSON has no infinity: an infinite threshold is written as the string "inf".
fn finite_or_string(v: f64) -> Value {
    if v.is_finite() { json!(v) } else { json!(if v > 0.0 { "inf" } else { "-inf" }) }
}

/// One row of the detection table: name, threshold, then the metrics.
fn metrics_row(name: String, threshold: String, m: &DetectionMetrics) -> Vec<String> {
    vec![
        name,
        threshold,
        m.tp.to_string(),
        m.fp.to_string(),
        m.tn.to_string(),
        m.fn_.to_string(),
        number(m.tpr),
        number(m.tnr),
        number(m.accuracy),
        number(m.balanced_accuracy),
        number(m.detection_time_s),
        number(m.detection_time_median_s),
        number(m.detection_time_p90_s),
    ]
}
