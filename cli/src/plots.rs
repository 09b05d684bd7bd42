//! The paper's Fig. 4: per detector, the cumulative scores of successful and failed episodes
//! over time, against the calibrated threshold.

use std::path::{Path, PathBuf};

use anyhow::Result;
use plotters::coord::Shift;
use plotters::prelude::*;
use sentinel_core::calibration::CalibrationFile;
use sentinel_plot::{
    CUMULATIVE_SIZE, CumulativeAxes, Figure, Format, PlotError, cumulative_chart, drawing_error, legend, render,
    threshold_line,
};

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
    let format = match format {
        PlotFormat::Svg => Format::Svg,
        PlotFormat::Png => Format::Png,
    };
    let path = dir.join(format!("{}.{}", result.detector, format.extension()));
    render(&path, format, CUMULATIVE_SIZE, &CumulativeScores { result, calibration, scored })?;
    Ok(path)
}

/// One detector's cumulative scores, successes and failures, against its threshold or band.
struct CumulativeScores<'a> {
    result: &'a DetectorResult,
    calibration: &'a CalibrationFile,
    scored: &'a [Scored],
}

impl Figure for CumulativeScores<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotError>
    where
        DB::ErrorType: 'static,
    {
        let (result, calibration, scored) = (self.result, self.calibration, self.scored);
        let err = drawing_error;
        let curves: Vec<(bool, Vec<(f64, f64)>)> = scored
            .iter()
            .filter_map(|s| {
                let success = s.meta.success?;
                let scores = s.scores.scores.get(&result.detector)?;
                Some((success, scores.iter().enumerate().map(|(q, &v)| (s.meta.query_seconds(q), v)).collect()))
            })
            .collect();
        let thr = result.threshold;
        let axes = CumulativeAxes::fit(curves.iter().map(|c| &c.1[..]), thr);
        let (t_max, y_max) = (axes.t_max, axes.y_max);

        let m = &result.metrics;
        let caption = format!(
            "{}: TPR {} TNR {} ({} rule, delta {})",
            result.detector,
            m.tpr.map_or("-".into(), |v| format!("{v:.2}")),
            m.tnr.map_or("-".into(), |v| format!("{v:.2}")),
            calibration.quantile,
            calibration.delta
        );
        let mut chart = cumulative_chart(root, &caption, axes)?;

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
            let pts: Vec<(f64, f64)> =
                (0..queries).map(|q| (first.meta.query_seconds(q), band.at(q).min(y_max))).collect();
            chart
                .draw_series(LineSeries::new(pts, BLACK.stroke_width(2)))
                .map_err(err)?
                .label(format!("band threshold (width {:.2})", band.width))
                .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.stroke_width(2)));
        } else if thr.is_finite() {
            threshold_line(&mut chart, t_max, thr, format!("threshold {thr:.4}"))?;
        }
        legend(&mut chart, SeriesLabelPosition::UpperLeft, None)
    }
}
