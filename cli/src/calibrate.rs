//! `sentinel calibrate EPISODES... --out FILE`: thresholds from the successful episodes, written
//! atomically as a self-checking `sentinel.calibration.v2` file; nothing is written when a
//! threshold would be infinite (too few episodes) or an alarm detector cannot be calibrated.
//! `--threshold band` calibrates a per-query band per detector instead of one number.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Result, bail};
use sentinel_core::calibration::{CALIBRATION_FORMAT, CalibrationFile, QuantileRule, ThresholdBand, ThresholdKind};
use sentinel_core::score::Detector;

use crate::batch;
use crate::settings::StacArgs;
use sentinel_core::table::{Table, number};

/// Flags of `sentinel calibrate`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Episode directories, or folders containing them (only successful episodes are used).
    #[arg(required = true)]
    pub episodes: Vec<PathBuf>,
    /// Target false-alarm rate.
    #[arg(long, default_value_t = 0.05)]
    pub delta: f64,
    /// conformal: the paper's ceil((M+1)(1-delta))-th smallest terminal score, alarm on >;
    /// reference: numpy's linear quantile at 1-delta, alarm on >= (the authors' code).
    #[arg(long, default_value = "conformal", value_parser = parse_rule)]
    pub quantile: QuantileRule,
    /// constant: one threshold on the cumulative score; band: a per-query threshold curve with
    /// the same false-alarm guarantee over the whole episode (conformal only; docs/offline-tools.md).
    #[arg(long, default_value = "constant", value_parser = parse_kind)]
    pub threshold: ThresholdKind,
    /// Where to write the calibration file (TOML).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Exit with an error if any episode could not be processed.
    #[arg(long)]
    pub strict: bool,
    #[command(flatten)]
    pub stac: StacArgs,
}

fn parse_rule(s: &str) -> Result<QuantileRule, String> {
    s.parse().map_err(|e: sentinel_core::calibration::CalibrationError| e.to_string())
}

fn parse_kind(s: &str) -> Result<ThresholdKind, String> {
    s.parse().map_err(|e: sentinel_core::calibration::CalibrationError| e.to_string())
}

pub fn run(args: Args) -> Result<ExitCode> {
    if !(args.delta > 0.0 && args.delta < 1.0) {
        bail!("--delta {} is not in (0, 1)", args.delta);
    }
    if args.threshold == ThresholdKind::Band && args.quantile != QuantileRule::Conformal {
        bail!("--threshold band is conformal only: drop --quantile {}", args.quantile);
    }
    let setup = args.stac.resolve()?;
    let (paths, mut failures) = batch::discover(&args.episodes);
    let (scored, load_failures, skipped) =
        batch::score_all(&paths, &setup, "calibrate", |meta| match (meta.success, meta.aborted) {
            (Some(true), false) => Ok(()),
            (Some(true), true) => Err("aborted".into()),
            (Some(false), _) => Err("failed".into()),
            (None, _) => Err("unlabelled".into()),
        });
    failures.extend(load_failures);
    batch::report_failures(&failures, scored.len() + skipped.len());
    if scored.is_empty() {
        bail!(
            "no successful episode could be scored ({} found, {} skipped as failed/unlabelled/aborted, {} with errors)",
            paths.len(),
            skipped.len(),
            failures.len()
        );
    }

    let task = match &setup.task {
        Some(t) => t.name.clone(),
        None => {
            let mut names: Vec<&str> = scored.iter().map(|s| s.meta.task.as_str()).collect();
            names.sort_unstable();
            names.dedup();
            if names.len() > 1 {
                eprintln!("warning: episodes of several tasks ({}); calibrating them together", names.join(", "));
            }
            names.join("+")
        }
    };
    if let Some(t) = &setup.task
        && let Some(other) = scored.iter().find(|s| s.meta.task != t.name)
    {
        eprintln!(
            "warning: {} is recorded for task {:?}, calibrating as {:?}",
            other.path.display(),
            other.meta.task,
            t.name
        );
    }

    // Detectors every episode has (temporal_min needs executed.npy, scalars must be recorded).
    let mut detectors: Vec<Detector> = scored[0].scores.scores.keys().cloned().collect();
    let mut dropped = Vec::new();
    detectors.retain(|d| {
        let all = scored.iter().all(|s| s.scores.scores.contains_key(d));
        if !all {
            dropped.push(d.to_string());
        }
        all
    });
    if !dropped.is_empty() {
        eprintln!("note: not calibrated (missing in some episodes): {}", dropped.join(", "));
    }

    let m = scored.len();
    let mut thresholds = BTreeMap::new();
    let mut bands = BTreeMap::new();
    let mut table = Table::numeric(["detector", "episodes", "min", "median", "max", "threshold"]).without_header_rule();
    let mut too_few = None;
    for d in &detectors {
        let terminal: Vec<f64> = scored.iter().map(|s| s.scores.terminal(d).unwrap_or(0.0)).collect();
        let mut sorted = terminal.clone();
        sorted.sort_by(f64::total_cmp);
        let shown = match args.threshold {
            ThresholdKind::Constant => {
                let t = args.quantile.threshold(&terminal, args.delta)?;
                too_few = too_few.or(t.too_few_episodes());
                thresholds.insert(d.to_string(), t.value);
                number(Some(t.value))
            }
            ThresholdKind::Band => {
                let trajectories: Vec<&[f64]> =
                    scored.iter().map(|s| s.scores.scores.get(d).map_or(&[][..], Vec::as_slice)).collect();
                let band = ThresholdBand::fit(&trajectories, args.delta)?;
                let top = band.max();
                let shown =
                    format!("band {} .. {} (width {:.3})", number(Some(band.at(0))), number(Some(top)), band.width);
                thresholds.insert(d.to_string(), top.max(0.0));
                bands.insert(d.to_string(), band);
                shown
            }
        };
        table.row(vec![
            d.to_string(),
            m.to_string(),
            number(sorted.first().copied()),
            number(Some(sentinel_core::calibration::reference_quantile(&sorted, 0.5))),
            number(sorted.last().copied()),
            shown,
        ])?;
    }

    let file = CalibrationFile {
        format: CALIBRATION_FORMAT.into(),
        task,
        delta: args.delta,
        quantile: args.quantile,
        episodes: m,
        samples: setup.samples,
        seed: setup.samples.map(|_| setup.seed),
        stac: setup.stac.clone(),
        thresholds,
        threshold: args.threshold,
        bands,
    };
    if let Some(missing) =
        file.stac.alarm.iter().find(|d| *d != sentinel_core::task::VLM_ALARM && !file.thresholds.contains_key(*d))
    {
        out!("{}", table.render());
        bail!(
            "alarm detector {missing} (stac.alarm) could not be calibrated (not computed for every episode); \
             nothing written to {}",
            args.out.display()
        );
    }
    if let Some(msg) = &too_few {
        // A calibration that can never raise an alarm is not written (the daemon would refuse it).
        out!("{}", table.render());
        bail!("{msg}; nothing written to {}", args.out.display());
    }
    file.save(&args.out)?;

    let rule = match args.quantile {
        QuantileRule::Conformal if args.threshold == ThresholdKind::Band => format!(
            "band: mean + width x deviation per query, fitted on {} and calibrated (conformal rank {} of {}) \
             on the others, alarm when score > band",
            m.div_ceil(2),
            sentinel_core::calibration::conformal_rank(m / 2, args.delta),
            m / 2
        ),
        QuantileRule::Conformal => format!(
            "conformal rank ceil((M+1)(1-delta)) = {} of M = {m}, alarm when score > threshold",
            sentinel_core::calibration::conformal_rank(m, args.delta)
        ),
        QuantileRule::Reference => {
            format!("numpy linear quantile at {}, alarm when score >= threshold", 1.0 - args.delta)
        }
    };
    outln!(
        "calibrated {} on {} ({} skipped: failed, unlabelled or aborted), delta = {}",
        file.task,
        sentinel_core::calibration::counted(m, "successful episode", "successful episodes"),
        skipped.len(),
        args.delta
    );
    outln!("{rule}");
    outln!("settings: {}\n", setup.describe());
    out!("{}", table.render());
    outln!("\nwrote {}", args.out.display());
    if args.strict && !failures.is_empty() {
        bail!("{} input(s) could not be processed (--strict)", failures.len());
    }
    Ok(ExitCode::SUCCESS)
}
