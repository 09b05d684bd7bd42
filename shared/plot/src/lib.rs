//! The plot set-up shared by the `sentinel` CLI (`evaluate --plots`), the simulated demo's
//! report and the latency benchmark's CDFs, on plotters:
//!
//! - [`render`]: one [`Figure`] to an SVG or PNG file (white background, drawn, presented);
//! - [`cumulative_chart`], [`CumulativeAxes`] and [`threshold_line`]: the paper's Fig. 4 frame
//!   (cumulative score over time, the constant threshold dashed);
//! - [`legend`]: the series labels, boxed the same way in every plot.
//!
//! A crate of its own so that the daemon, which links the core crate, never links plotters.

use std::path::Path;

use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

/// A plotting failure (plotters' drawing error, as text).
#[derive(Debug, thiserror::Error)]
#[error("plotting: {0}")]
pub struct PlotError(pub String);

/// Maps any plotters error into a [`PlotError`] (use with `map_err`).
pub fn drawing_error<E: std::fmt::Debug>(e: E) -> PlotError {
    PlotError(format!("{e:?}"))
}

/// Output format of a plot file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// Scalable vector graphics.
    Svg,
    /// Bitmap (PNG).
    Png,
}

impl Format {
    /// PNG when `path` ends in `.png`, else SVG.
    pub fn of_path(path: &Path) -> Format {
        if path.extension().is_some_and(|e| e == "png") { Format::Png } else { Format::Svg }
    }

    /// The file extension, without the dot.
    pub fn extension(self) -> &'static str {
        match self {
            Format::Svg => "svg",
            Format::Png => "png",
        }
    }
}

/// Something drawn on a drawing area of any backend (the same code for SVG and PNG).
pub trait Figure {
    /// Draws on `root`, which is already filled white; [`render`] presents it afterwards.
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotError>
    where
        DB::ErrorType: 'static;
}

/// Writes `figure` to `path` as `format`, `size` pixels: fills the area white, draws, presents.
pub fn render(path: &Path, format: Format, size: (u32, u32), figure: &impl Figure) -> Result<(), PlotError> {
    fn on<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, figure: &impl Figure) -> Result<(), PlotError>
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE).map_err(drawing_error)?;
        figure.draw(&root)?;
        root.present().map_err(drawing_error)
    }
    match format {
        Format::Svg => on(SVGBackend::new(path, size).into_drawing_area(), figure),
        Format::Png => on(BitMapBackend::new(path, size).into_drawing_area(), figure),
    }
}

/// The size of a cumulative-score plot, pixels.
pub const CUMULATIVE_SIZE: (u32, u32) = (900, 560);

/// A chart with linear `f64` axes.
pub type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// The axis ranges of a cumulative-score plot: time `0..t_max`, score `0..y_max`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CumulativeAxes {
    /// Largest time (s) of any curve (at least 1e-9).
    pub t_max: f64,
    /// Largest score of any curve or the threshold when finite, plus 8 % headroom.
    pub y_max: f64,
}

impl CumulativeAxes {
    /// The ranges that show every `(t, score)` point of `curves` and a finite `threshold`.
    pub fn fit<'a>(curves: impl IntoIterator<Item = &'a [(f64, f64)]> + Clone, threshold: f64) -> CumulativeAxes {
        let t_max = curves.clone().into_iter().flat_map(|c| c.iter().map(|p| p.0)).fold(1e-9, f64::max);
        let y_data = curves.into_iter().flat_map(|c| c.iter().map(|p| p.1)).fold(0.0, f64::max);
        let y_max = if threshold.is_finite() { y_data.max(threshold) } else { y_data } * 1.08 + 1e-12;
        CumulativeAxes { t_max, y_max }
    }
}

/// The frame of a cumulative-score plot on `root`: `caption` on top, time (s) across,
/// cumulative score up, no minor grid lines.
pub fn cumulative_chart<'a, DB: DrawingBackend + 'a>(
    root: &'a DrawingArea<DB, Shift>,
    caption: &str,
    axes: CumulativeAxes,
) -> Result<Chart<'a, DB>, PlotError>
where
    DB::ErrorType: 'static,
{
    let mut chart = ChartBuilder::on(root)
        .caption(caption, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..axes.t_max, 0.0..axes.y_max)
        .map_err(drawing_error)?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc("cumulative score")
        .light_line_style(WHITE.mix(0.0))
        .draw()
        .map_err(drawing_error)?;
    Ok(chart)
}

/// The constant threshold `threshold` as a black dashed line from 0 to `t_max`, labelled
/// `label` in the legend.
pub fn threshold_line<DB: DrawingBackend>(
    chart: &mut Chart<'_, DB>,
    t_max: f64,
    threshold: f64,
    label: String,
) -> Result<(), PlotError>
where
    DB::ErrorType: 'static,
{
    let dashes = (0..60).map(|i| {
        let (a, b) = (t_max * i as f64 / 60.0, t_max * (i as f64 + 0.5) / 60.0);
        PathElement::new([(a, threshold), (b, threshold)], BLACK.stroke_width(2))
    });
    chart
        .draw_series(dashes)
        .map_err(drawing_error)?
        .label(label)
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.stroke_width(2)));
    Ok(())
}

/// Draws the labelled series' legend at `position`: a white, slightly transparent box with a
/// black border; labels in sans-serif `font_size` (plotters' default when `None`).
pub fn legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
    font_size: Option<u32>,
) -> Result<(), PlotError>
where
    DB::ErrorType: 'static,
{
    let mut labels = chart.configure_series_labels();
    labels.position(position).background_style(WHITE.mix(0.85)).border_style(BLACK);
    if let Some(size) = font_size {
        labels.label_font(("sans-serif", size));
    }
    labels.draw().map_err(drawing_error)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axes_cover_the_curves_and_a_finite_threshold() {
        let a = [(0.0, 1.0), (2.0, 3.0)];
        let b = [(1.0, 5.0)];
        let curves = [&a[..], &b[..]];
        let axes = CumulativeAxes::fit(curves.iter().copied(), 10.0);
        assert_eq!(axes.t_max, 2.0);
        assert!((axes.y_max - (10.0 * 1.08 + 1e-12)).abs() < 1e-12);
        let axes = CumulativeAxes::fit(curves.iter().copied(), f64::INFINITY);
        assert!((axes.y_max - (5.0 * 1.08 + 1e-12)).abs() < 1e-12);
        let none: [&[(f64, f64)]; 0] = [];
        assert_eq!(CumulativeAxes::fit(none.iter().copied(), f64::NAN).t_max, 1e-9);
    }

    #[test]
    fn the_format_follows_the_extension() {
        assert_eq!(Format::of_path(Path::new("a/b.png")), Format::Png);
        assert_eq!(Format::of_path(Path::new("a/b.svg")), Format::Svg);
        assert_eq!(Format::of_path(Path::new("a/b")), Format::Svg);
        assert_eq!(Format::Png.extension(), "png");
    }

    struct Threshold;

    impl Figure for Threshold {
        fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotError>
        where
            DB::ErrorType: 'static,
        {
            let axes = CumulativeAxes::fit([&[(0.0, 0.0), (4.0, 2.0)][..]], 1.0);
            let mut chart = cumulative_chart(root, "a threshold", axes)?;
            threshold_line(&mut chart, axes.t_max, 1.0, "threshold 1".into())?;
            legend(&mut chart, SeriesLabelPosition::UpperLeft, Some(15))
        }
    }

    #[test]
    fn a_figure_renders_as_svg_and_png() {
        let dir = tempfile::tempdir().unwrap();
        let svg = dir.path().join("t.svg");
        render(&svg, Format::of_path(&svg), CUMULATIVE_SIZE, &Threshold).unwrap();
        let text = std::fs::read_to_string(&svg).unwrap();
        assert!(text.contains("a threshold") && text.contains("threshold 1") && text.contains("cumulative score"));
        let png = dir.path().join("t.png");
        render(&png, Format::Png, CUMULATIVE_SIZE, &Threshold).unwrap();
        assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
    }

    #[test]
    fn an_unwritable_path_is_an_error() {
        let err = render(Path::new("/nonexistent/dir/t.png"), Format::Png, (10, 10), &Threshold).unwrap_err();
        assert!(err.to_string().starts_with("plotting: "), "{err}");
    }
}
