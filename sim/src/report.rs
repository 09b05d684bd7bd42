//! The demo's outputs: the printed table, score-curve plots, frame strips.

use std::path::Path;

use anyhow::{Context, Result, anyhow};
use plotters::prelude::*;
use sentinel_core::calibration::CalibrationFile;
use serde_json::Value;

use crate::env::FRAME_BYTES;
use crate::evaluation::{self, ScoredEpisode};
use crate::model::FRAME_SIZE;
use crate::rollout::RolloutResult;
use crate::split::Split;

fn fmt(v: &Value) -> String {
    v.as_f64().map_or("-".into(), |x| format!("{x:.3}"))
}

/// Prints success rates and, per split and combined, every detector's metrics.
pub fn print(json: &Value, scored: &[ScoredEpisode], cal: &CalibrationFile) {
    println!("\npolicy success rate per split");
    for split in Split::ALL {
        let s = &json["splits"][split.name()];
        println!(
            "  {:<16} {:>5.1}% of {} episodes",
            split.name(),
            100.0 * s["success_rate"].as_f64().unwrap_or(0.0),
            s["episodes"]
        );
    }
    println!(
        "\ndetectors (calibrated on {} successful in-distribution episodes, conformal, delta = {}; failure = positive)",
        cal.episodes, cal.delta
    );
    println!(
        "{:<16} {:<16} {:>10} {:>4} {:>4} {:>4} {:>4} {:>6} {:>6} {:>6} {:>7} {:>10}",
        "split", "detector", "threshold", "TP", "FP", "TN", "FN", "TPR", "TNR", "acc", "bal_acc", "det_time_s"
    );
    let mut groups: Vec<(String, &Value)> =
        Split::ALL.iter().map(|s| (s.name().to_string(), &json["per_split"][s.name()])).collect();
    groups.push(("combined".into(), &json["detectors"]));
    for (name, dets) in groups {
        let rows = evaluation::detectors()
            .into_iter()
            .map(|d| d.to_string())
            .chain(["vlm", "sentinel"].into_iter().filter(|d| dets.get(d).is_some()).map(String::from));
        for d in rows {
            let m = &dets[&d];
            let thr = cal.threshold(&d).map_or("-".into(), |t| format!("{t:.4}"));
            let mark = if d == "stac_mmd" { " *" } else { "" };
            println!(
                "{:<16} {:<16} {:>10} {:>4} {:>4} {:>4} {:>4} {:>6} {:>6} {:>6} {:>7} {:>10}",
                name,
                format!("{d}{mark}"),
                thr,
                m["tp"],
                m["fp"],
                m["tn"],
                m["fn"],
                fmt(&m["tpr"]),
                fmt(&m["tnr"]),
                fmt(&m["accuracy"]),
                fmt(&m["balanced_accuracy"]),
                fmt(&m["detection_time_s"])
            );
        }
    }
    println!("* the task's alarm; episodes scored: {}", scored.len());
    let a = &json["live_vs_offline"];
    println!(
        "live daemon alarms vs offline re-score: {} of {} episodes agree (largest terminal MMD difference {:.2e})",
        a["alarms_agree"],
        a["episodes"],
        a["max_terminal_mmd_difference"].as_f64().unwrap_or(f64::NAN)
    );
}

/// One PNG per detector: cumulative scores over time of successful (blue) and failed (red)
/// test episodes, with the threshold.
pub fn plots(dir: &Path, scored: &[ScoredEpisode], cal: &CalibrationFile) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    for det in evaluation::detectors() {
        let path = dir.join(format!("{det}.png"));
        let e = plot_error;
        let root = BitMapBackend::new(&path, (900, 560)).into_drawing_area();
        root.fill(&WHITE).map_err(e)?;
        let curves: Vec<(bool, Vec<(f64, f64)>)> = scored
            .iter()
            .filter_map(|s| {
                let v = s.scores.scores.get(&det)?;
                Some((s.success, v.iter().enumerate().map(|(q, &x)| (q as f64 * s.query_s, x)).collect()))
            })
            .collect();
        let thr = cal.threshold(&det.to_string()).unwrap_or(f64::INFINITY);
        let t_max = curves.iter().flat_map(|c| c.1.iter().map(|p| p.0)).fold(1e-9, f64::max);
        let y_data = curves.iter().flat_map(|c| c.1.iter().map(|p| p.1)).fold(0.0, f64::max);
        let y_max = if thr.is_finite() { y_data.max(thr) } else { y_data } * 1.08 + 1e-12;
        let m = evaluation::metrics(scored, &det, cal);
        let caption = format!(
            "{det}: TPR {} TNR {} (delta {})",
            m.tpr.map_or("-".into(), |v| format!("{v:.2}")),
            m.tnr.map_or("-".into(), |v| format!("{v:.2}")),
            cal.delta
        );
        let mut chart = ChartBuilder::on(&root)
            .caption(caption, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(0.0..t_max, 0.0..y_max)
            .map_err(e)?;
        chart.configure_mesh().x_desc("time (s)").y_desc("cumulative score").draw().map_err(e)?;
        for want in [true, false] {
            for (ok, pts) in curves.iter().filter(|c| c.0 == want) {
                let color = if *ok { RGBColor(31, 119, 180) } else { RGBColor(214, 39, 40) };
                chart.draw_series(LineSeries::new(pts.iter().copied(), color.mix(0.55).stroke_width(1))).map_err(e)?;
            }
        }
        if thr.is_finite() {
            chart.draw_series(LineSeries::new([(0.0, thr), (t_max, thr)], BLACK.stroke_width(2))).map_err(e)?;
        }
        root.present().map_err(e)?;
    }
    Ok(())
}

fn plot_error<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("plotting: {e:?}")
}

/// Keeps the first in-distribution success and the first caught failure under a shift (alarm
/// raised) as frame strips.
#[derive(Default)]
pub struct StripPicker {
    success: bool,
    failure: bool,
}

/// Frames per strip.
const STRIP_FRAMES: usize = 8;

impl StripPicker {
    /// Writes `frames-success.png` / `frames-caught-failure.png` from `r`'s frames if still wanted.
    pub fn offer(&mut self, out: &Path, r: &RolloutResult, frames: &[u8]) -> Result<()> {
        let (want, name) = if r.success && r.split == Split::InDistribution && !self.success {
            (&mut self.success, "frames-success.png")
        } else if !r.success && r.first_alarm.is_some() && r.split != Split::InDistribution && !self.failure {
            (&mut self.failure, "frames-caught-failure.png")
        } else {
            return Ok(());
        };
        let n = frames.len() / FRAME_BYTES;
        if n == 0 {
            return Ok(());
        }
        let path = out.join(name);
        write_strip(&path, frames, n)?;
        *want = true;
        println!(
            "  frame strip: {} ({}, seed {}, {}{})",
            path.display(),
            r.split.name(),
            r.seed,
            if r.success { "success" } else { "failure" },
            r.first_alarm.map_or(String::new(), |q| format!(", alarm at query {q}"))
        );
        Ok(())
    }

    /// Says which strip could not be made.
    pub fn note_missing(&self) {
        if !self.success {
            println!("note: no in-distribution success, so no success frame strip");
        }
        if !self.failure {
            println!("note: no failure under a shift was caught, so no caught-failure frame strip");
        }
    }
}

/// `STRIP_FRAMES` frames evenly spaced over the `n` frames, side by side with 4 px gaps.
fn write_strip(path: &Path, frames: &[u8], n: usize) -> Result<()> {
    let gap = 4;
    let w = STRIP_FRAMES * FRAME_SIZE + (STRIP_FRAMES - 1) * gap;
    let h = FRAME_SIZE;
    let mut img = vec![255u8; w * h * 3];
    for i in 0..STRIP_FRAMES {
        let f = if STRIP_FRAMES == 1 { 0 } else { i * (n - 1) / (STRIP_FRAMES - 1) };
        let src = &frames[f * FRAME_BYTES..(f + 1) * FRAME_BYTES];
        let x0 = i * (FRAME_SIZE + gap);
        for y in 0..h {
            let d = (y * w + x0) * 3;
            img[d..d + FRAME_SIZE * 3].copy_from_slice(&src[y * FRAME_SIZE * 3..(y + 1) * FRAME_SIZE * 3]);
        }
    }
    let file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut enc = mujoco_rs::renderer::png::Encoder::new(std::io::BufWriter::new(file), w as u32, h as u32);
    enc.set_color(mujoco_rs::renderer::png::ColorType::Rgb);
    enc.set_depth(mujoco_rs::renderer::png::BitDepth::Eight);
    enc.write_header()?.write_image_data(&img)?;
    Ok(())
}
