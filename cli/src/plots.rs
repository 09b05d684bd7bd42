//! The paper's Fig. 4: per detector, the cumulative scores of successful and failed episodes
//! over time, against the calibrated threshold.

use std::path::{Path, PathBuf};

use anyhow::{Result, anyhow};
use plotters::coord::Shift;
use plotters::prelude::*;
use sentinel_core::calibration::CalibrationFile;

use crate::batch::Scored;
use crate::detection::DetectorResult;

/// Output format of the plots.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PlotFormat {
    /// Scalable vector graphics.
    Svg,
    /// Bitmap.
    Png,
}

const SIZE: (u32, u32) = (900, 560);
const SUCCESS: RGBColor = RGBColor(31, 119, 180);
const FAILURE: RGBColor = RGBColor(214, 39, 40);

/// Writes `DIR/<detector>.svg|png`; returns its path.
pub fn cumulative_scores(
    dir: &Path,
    format: PlotFormat,
    result: &DetectorResult,
    calibration: &CalibrationFile,
    scored: &[Scored],
) -> Result<PathBuf> {
    let ext = match format {
        PlotFormat::Svg => "svg",
        PlotFormat::Png => "png",
    };
    let path = dir.join(format!("{}.{ext}", result.detector));
    match format {
        PlotFormat::Svg => draw(SVGBackend::new(&path, SIZE).into_drawing_area(), result, calibration, scored)?,
        PlotFormat::Png => draw(BitMapBackend::new(&path, SIZE).into_drawing_area(), result, calibration, scored)?,
    }
    Ok(path)
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    result: &DetectorResult,
    calibration: &CalibrationFile,
    scored: &[Scored],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("{e:?}");
    root.fill(&WHITE).map_err(err)?;
    let curves: Vec<(bool, Vec<(f64, f64)>)> = scored
        .iter()
        .filter_map(|s| {
            let success = s.meta.success?;
            let scores = s.scores.scores.get(&result.detector)?;
            Some((success, scores.iter().enumerate().map(|(q, &v)| (s.meta.query_seconds(q), v)).collect()))
        })
        .collect();
    let t_max = curves.iter().flat_map(|c| c.1.iter().map(|p| p.0)).fold(1e-9, f64::max);
    let y_data = curves.iter().flat_map(|c| c.1.iter().map(|p| p.1)).fold(0.0, f64::max);
    let thr = result.threshold;
    let y_max = if thr.is_finite() { y_data.max(thr) } else { y_data } * 1.08 + 1e-12;

    let m = &result.metrics;
    let caption = format!(
        "{}: TPR {} TNR {} ({} rule, delta {})",
        result.detector,
        m.tpr.map_or("-".into(), |v| format!("{v:.2}")),
        m.tnr.map_or("-".into(), |v| format!("{v:.2}")),
        calibration.quantile,
        calibration.delta
    );
    let mut chart = ChartBuilder::on(&root)
        .caption(caption, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..t_max, 0.0..y_max)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc("cumulative score")
        .light_line_style(WHITE.mix(0.0))
        .draw()
        .map_err(err)?;

    let mut labelled = [false, false];
    // Successes first, so failures are drawn on top.
    for want in [true, false] {
        for (success, pts) in curves.iter().filter(|c| c.0 == want) {
            let color = if *success { SUCCESS } else { FAILURE };
            let series = chart
                .draw_series(LineSeries::new(pts.iter().copied(), color.mix(0.55).stroke_width(1)))
                .map_err(err)?;
            let slot = usize::from(!*success);
            if !labelled[slot] {
                labelled[slot] = true;
                let label = if *success { "successful episodes" } else { "failed episodes" };
                series
                    .label(label)
                    .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], color.stroke_width(2)));
            }
        }
    }
    if let (Some(band), Some(first)) = (calibration.bands.get(&result.detector.to_string()), scored.first()) {
        let queries = scored.iter().map(|s| s.scores.queries).max().unwrap_or(0).max(band.mean.len());
        let pts: Vec<(f64, f64)> = (0..queries).map(|q| (first.meta.query_seconds(q), band.at(q).min(y_max))).collect();
        chart
            .draw_series(LineSeries::new(pts, BLACK.stroke_width(2)))
            .map_err(err)?
            .label(format!("band threshold (width {:.2})", band.width))
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.stroke_width(2)));
    } else if thr.is_finite() {
        let dashes = (0..60).map(|i| {
            let (a, b) = (t_max * i as f64 / 60.0, t_max * (i as f64 + 0.5) / 60.0);
            PathElement::new([(a, thr), (b, thr)], BLACK.stroke_width(2))
        });
        chart
            .draw_series(dashes)
            .map_err(err)?
            .label(format!("threshold {thr:.4}"))
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}
