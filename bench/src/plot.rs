//! Latency CDFs, one panel per run: round trip, floor, daemon compute and in-process STAC on a
//! log time axis.

use std::path::Path;

use anyhow::Result;
use plotters::coord::Shift;
use plotters::prelude::*;
use sentinel_plot::{Figure, Format, PlotError, drawing_error, legend, render};

/// The samples of one run's panel.
pub struct Panel {
    /// Panel title.
    pub title: String,
    /// `(label, microseconds)` per curve.
    pub series: Vec<(&'static str, Vec<f64>)>,
}

const PANEL: (u32, u32) = (520, 340);
const COLUMNS: u32 = 3;
const COLORS: [RGBColor; 5] = [
    RGBColor(31, 119, 180),
    RGBColor(60, 60, 60),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
];
/// Points per curve (quantiles), so the SVG stays small.
const POINTS: usize = 400;

/// Writes the panels to `path` (`.svg` or `.png`).
pub fn write_cdfs(path: &Path, panels: &[Panel]) -> Result<()> {
    if panels.is_empty() {
        return Ok(());
    }
    let rows = (panels.len() as u32).div_ceil(COLUMNS);
    let cols = COLUMNS.min(panels.len() as u32);
    let size = (PANEL.0 * cols, PANEL.1 * rows);
    render(path, Format::of_path(path), size, &Cdfs { panels, rows, cols })?;
    Ok(())
}

/// The panels of [`write_cdfs`] on a `rows` x `cols` grid.
struct Cdfs<'a> {
    panels: &'a [Panel],
    rows: u32,
    cols: u32,
}

fn cdf(values: &[f64]) -> Vec<(f64, f64)> {
    let mut sorted: Vec<f64> = values.iter().copied().filter(|v| *v > 0.0 && v.is_finite()).collect();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    if n == 0 {
        return Vec::new();
    }
    let step = n.div_ceil(POINTS).max(1);
    let mut pts: Vec<(f64, f64)> = (0..n).step_by(step).map(|i| (sorted[i], (i + 1) as f64 / n as f64)).collect();
    pts.push((sorted[n - 1], 1.0));
    pts
}

impl Figure for Cdfs<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotError>
    where
        DB::ErrorType: 'static,
    {
        let err = drawing_error;
        let areas = root.split_evenly((self.rows as usize, self.cols as usize));
        for (panel, area) in self.panels.iter().zip(areas) {
            let curves: Vec<(&str, Vec<(f64, f64)>)> = panel.series.iter().map(|(l, v)| (*l, cdf(v))).collect();
            let all = curves.iter().flat_map(|c| c.1.iter().map(|p| p.0));
            let (lo, hi) = all.fold((f64::INFINITY, 0.0f64), |(lo, hi), v| (lo.min(v), hi.max(v)));
            if !lo.is_finite() {
                continue;
            }
            let (lo, hi) = (lo * 0.8, (hi * 1.25).max(lo * 2.0));
            let mut chart = ChartBuilder::on(&area)
                .caption(&panel.title, ("sans-serif", 15))
                .margin(8)
                .x_label_area_size(32)
                .y_label_area_size(40)
                .build_cartesian_2d((lo..hi).log_scale(), 0.0..1.0)
                .map_err(err)?;
            chart
                .configure_mesh()
                .x_desc("microseconds (log)")
                .y_desc("CDF")
                .x_labels(6)
                .y_labels(5)
                .light_line_style(WHITE.mix(0.0))
                .draw()
                .map_err(err)?;
            for (i, (label, pts)) in curves.into_iter().enumerate() {
                if pts.is_empty() {
                    continue;
                }
                let color = COLORS[i % COLORS.len()];
                chart
                    .draw_series(LineSeries::new(pts, color.stroke_width(2)))
                    .map_err(err)?
                    .label(label)
                    .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], color.stroke_width(2)));
            }
            legend(&mut chart, SeriesLabelPosition::LowerRight, Some(11))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cdf_is_monotone_and_ends_at_one() {
        let v: Vec<f64> = (1..=5000).map(|i| (i % 977) as f64 + 1.0).collect();
        let c = cdf(&v);
        assert!(c.len() <= POINTS + 2);
        assert!(c.windows(2).all(|w| w[0].0 <= w[1].0 && w[0].1 <= w[1].1));
        assert_eq!(c.last().unwrap().1, 1.0);
        assert!(cdf(&[]).is_empty());
    }
}
