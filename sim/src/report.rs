//! The demo's outputs: the printed tables, score-curve plots with a legend, and frame strips
//! captioned with each frame's time and the alarm query marked.

use std::path::Path;

use anyhow::{Context, Result, anyhow};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use sentinel_core::calibration::CalibrationFile;
use sentinel_core::score::Detector;
use sentinel_plot::{
    CUMULATIVE_SIZE, CumulativeAxes, Figure, Format, PlotError, cumulative_chart, drawing_error, legend, render,
    threshold_line,
};
use serde_json::Value;

use crate::env::FRAME_BYTES;
use crate::evaluation::{self, ScoredEpisode};
use crate::model::{FRAME_SIZE, SUBSTEPS, TIMESTEP};
use crate::policy::EXEC_HORIZON;
use crate::rollout::RolloutResult;
use crate::split::Split;
use sentinel_core::table::{self, Align, Table};

/// Seconds between two recorded frames: one control step (10 Hz).
pub const FRAME_STEP_S: f64 = TIMESTEP * SUBSTEPS as f64;

fn rate(v: &Value) -> String {
    table::fixed(v.as_f64(), 3)
}

fn count(v: &Value) -> String {
    v.as_u64().map_or("-".into(), |n| n.to_string())
}

/// The policy's success rate per split, as a table.
pub fn success_table(json: &Value) -> Table {
    let mut t = Table::new([
        ("split", Align::Left),
        ("episodes", Align::Right),
        ("successes", Align::Right),
        ("success rate", Align::Right),
    ]);
    for split in Split::ALL {
        let s = &json["splits"][split.name()];
        let episodes = s["episodes"].as_u64().unwrap_or(0);
        let r = s["success_rate"].as_f64().unwrap_or(0.0);
        let successes = (r * episodes as f64).round() as u64;
        t.row([split.name().to_string(), episodes.to_string(), successes.to_string(), format!("{:.1}%", 100.0 * r)])
            .expect("4 cells");
    }
    t
}

/// Every detector's metrics per split and combined (a rule between groups); the task's
/// alarm, `stac_mmd`, marked `*`.
pub fn detector_table(json: &Value, cal: &CalibrationFile) -> Table {
    let mut t = Table::new([
        ("split", Align::Left),
        ("detector", Align::Left),
        ("threshold", Align::Right),
        ("TP", Align::Right),
        ("FP", Align::Right),
        ("TN", Align::Right),
        ("FN", Align::Right),
        ("TPR", Align::Right),
        ("TNR", Align::Right),
        ("acc", Align::Right),
        ("bal_acc", Align::Right),
        ("det_time_s", Align::Right),
        ("det_med_s", Align::Right),
        ("AUROC", Align::Right),
    ]);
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
            let mark = if d == "stac_mmd" { " *" } else { "" };
            t.row([
                name.clone(),
                format!("{d}{mark}"),
                table::number(cal.threshold(&d)),
                count(&m["tp"]),
                count(&m["fp"]),
                count(&m["tn"]),
                count(&m["fn"]),
                rate(&m["tpr"]),
                rate(&m["tnr"]),
                rate(&m["accuracy"]),
                rate(&m["balanced_accuracy"]),
                table::fixed(m["detection_time_s"].as_f64(), 1),
                table::fixed(m["detection_time_median_s"].as_f64(), 1),
                table::fixed(m["auroc"].as_f64(), 3),
            ])
            .expect("14 cells");
        }
        t.rule();
    }
    t
}

/// The STAC detectors under the constant threshold (the daemon's) and the band fitted on the
/// same calibration episodes, per split and combined: `None` without a band.
pub fn band_table(json: &Value) -> Option<Table> {
    let band = json.get("band").filter(|b| b.is_object())?;
    let mut t = Table::new([
        ("split", Align::Left),
        ("detector", Align::Left),
        ("TPR const", Align::Right),
        ("TPR band", Align::Right),
        ("FPR const", Align::Right),
        ("FPR band", Align::Right),
        ("det_med const", Align::Right),
        ("det_med band", Align::Right),
    ]);
    let fpr = |m: &Value| m["tnr"].as_f64().map(|t| 1.0 - t);
    let mut groups: Vec<(String, &Value, &Value)> =
        Split::ALL.iter().map(|s| (s.name().to_string(), &json["per_split"][s.name()], &band[s.name()])).collect();
    groups.push(("combined".into(), &json["detectors"], &band["combined"]));
    for (name, constant, banded) in groups {
        for d in ["stac_mmd", "stac_kl_forward", "stac_kl_reverse"] {
            let (c, b) = (&constant[d], &banded[d]);
            t.row([
                name.clone(),
                d.to_string(),
                rate(&c["tpr"]),
                rate(&b["tpr"]),
                table::fixed(fpr(c), 3),
                table::fixed(fpr(b), 3),
                table::fixed(c["detection_time_median_s"].as_f64(), 1),
                table::fixed(b["detection_time_median_s"].as_f64(), 1),
            ])
            .expect("8 cells");
        }
        t.rule();
    }
    Some(t)
}

/// Prints success rates and, per split and combined, every detector's metrics.
pub fn print(json: &Value, scored: &[ScoredEpisode], cal: &CalibrationFile) {
    println!("\npolicy success rate per split\n{}", success_table(json));
    println!(
        "detectors (calibrated on {} successful in-distribution episodes, conformal, delta = {}; failure = positive)\n{}",
        cal.episodes,
        cal.delta,
        detector_table(json, cal)
    );
    println!("* the task's alarm; episodes scored: {}; \"-\": undefined (no positives or no negatives)", scored.len());
    match band_table(json) {
        Some(t) => println!(
            "\nconstant vs band threshold (the band fitted on the same calibration episodes, offline; \
             FPR = false alarms on successful episodes)\n{t}"
        ),
        None => println!(
            "band threshold not fitted: {} too few at delta = {} (a band takes its \
             conformal rank among half of them; see docs/offline-tools.md)",
            sentinel_core::calibration::counted(cal.episodes, "calibration episode is", "calibration episodes are"),
            cal.delta
        ),
    }
    let a = &json["live_vs_offline"];
    println!(
        "live daemon alarms vs offline re-score: {} of {} episodes agree (largest terminal MMD difference {:.2e})",
        a["alarms_agree"],
        a["episodes"],
        a["max_terminal_mmd_difference"].as_f64().unwrap_or(f64::NAN)
    );
}

/// The colour of a group of curves: successes in blue shades, failures in warm ones, one per
/// split.
fn curve_colour(split: &str, success: bool) -> RGBColor {
    match (split, success) {
        ("in_distribution", true) => RGBColor(31, 119, 180),
        ("in_distribution", false) => RGBColor(255, 127, 14),
        ("large_object", true) => RGBColor(23, 190, 207),
        ("large_object", false) => RGBColor(214, 39, 40),
        ("stuck_object", true) => RGBColor(44, 160, 44),
        ("stuck_object", false) => RGBColor(148, 103, 189),
        ("moved_goal", true) => RGBColor(188, 189, 34),
        ("moved_goal", false) => RGBColor(227, 119, 194),
        (_, true) => RGBColor(127, 127, 127),
        (_, false) => RGBColor(140, 86, 75),
    }
}

/// The legend entries of a plot: one per (split, outcome) group that has curves, successes
/// first, in split order, with its episode count: `(split, success, label)`.
pub fn legend_groups(scored: &[ScoredEpisode]) -> Vec<(String, bool, String)> {
    let mut splits: Vec<&str> = Split::ALL.iter().map(|s| s.name()).collect();
    for e in scored {
        if !splits.contains(&e.split.as_str()) {
            splits.push(&e.split);
        }
    }
    let mut out = Vec::new();
    for success in [true, false] {
        for split in &splits {
            let n = scored.iter().filter(|e| e.split == *split && e.success == success).count();
            if n > 0 {
                let outcome = if success { "successes" } else { "failures" };
                out.push((split.to_string(), success, format!("{split} {outcome} ({n})")));
            }
        }
    }
    out
}

/// One PNG per detector: cumulative scores over time of the test episodes, coloured by split
/// and outcome, with the threshold, and a legend naming each group.
pub fn plots(dir: &Path, scored: &[ScoredEpisode], cal: &CalibrationFile) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    for det in evaluation::detectors() {
        let path = dir.join(format!("{det}.png"));
        render(&path, Format::Png, CUMULATIVE_SIZE, &DetectorPlot { det, scored, cal })?;
    }
    Ok(())
}

/// One detector's plot of [`plots`].
struct DetectorPlot<'a> {
    det: Detector,
    scored: &'a [ScoredEpisode],
    cal: &'a CalibrationFile,
}

impl Figure for DetectorPlot<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotError>
    where
        DB::ErrorType: 'static,
    {
        let (det, scored, cal) = (&self.det, self.scored, self.cal);
        let e = drawing_error;
        let curve = |s: &ScoredEpisode| -> Option<Vec<(f64, f64)>> {
            let v = s.scores.scores.get(det)?;
            Some(v.iter().enumerate().map(|(q, &x)| (q as f64 * s.query_s, x)).collect())
        };
        let curves: Vec<(&ScoredEpisode, Vec<(f64, f64)>)> =
            scored.iter().filter_map(|s| Some((s, curve(s)?))).collect();
        let thr = cal.threshold(&det.to_string()).unwrap_or(f64::INFINITY);
        let axes = CumulativeAxes::fit(curves.iter().map(|c| &c.1[..]), thr);
        let m = evaluation::metrics(scored, det, cal);
        let caption = format!(
            "{det}: TPR {} TNR {} (conformal, delta {})",
            m.tpr.map_or("-".into(), |v| format!("{v:.2}")),
            m.tnr.map_or("-".into(), |v| format!("{v:.2}")),
            cal.delta
        );
        let mut chart = cumulative_chart(root, &caption, axes)?;
        // Successes first, so failures are drawn on top; each group labelled once.
        for (split, success, label) in legend_groups(scored) {
            let colour = curve_colour(&split, success);
            let mut labelled = false;
            for (_, pts) in curves.iter().filter(|(s, _)| s.split == split && s.success == success) {
                let series = chart
                    .draw_series(LineSeries::new(pts.iter().copied(), colour.mix(0.6).stroke_width(1)))
                    .map_err(e)?;
                if !labelled {
                    labelled = true;
                    series
                        .label(label.clone())
                        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(3)));
                }
            }
        }
        if thr.is_finite() {
            threshold_line(&mut chart, axes.t_max, thr, format!("threshold {}", table::number(Some(thr))))?;
        }
        legend(&mut chart, SeriesLabelPosition::UpperLeft, Some(15))
    }
}

fn plot_error<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("plotting: {e:?}")
}

/// Keeps frame strips: the first in-distribution success, the first caught failure under a
/// shift (alarm raised), and the first rollout of each shift (`frames-<split>.png`, what the
/// shift looks like, caught or not).
#[derive(Default)]
pub struct StripPicker {
    success: bool,
    failure: bool,
    shifts: Vec<Split>,
}

/// Frames per strip.
pub const STRIP_FRAMES: usize = 8;

impl StripPicker {
    /// Writes the strips `r`'s frames are still wanted for; returns the lines that say so.
    pub fn offer(&mut self, out: &Path, r: &RolloutResult, frames: &[u8]) -> Result<Vec<String>> {
        let n = frames.len() / FRAME_BYTES;
        let mut names = Vec::new();
        if n == 0 {
            return Ok(names);
        }
        if r.success && r.split == Split::InDistribution && !self.success {
            self.success = true;
            names.push("frames-success.png".to_string());
        }
        if !r.success && r.first_alarm.is_some() && r.split != Split::InDistribution && !self.failure {
            self.failure = true;
            names.push("frames-caught-failure.png".to_string());
        }
        if r.split != Split::InDistribution && !self.shifts.contains(&r.split) {
            self.shifts.push(r.split);
            names.push(format!("frames-{}.png", r.split.name()));
        }
        let alarm = r.first_alarm.map(|q| (q, alarm_frame(q)));
        let title = format!(
            "{}, seed {}: {}{}",
            r.split.name(),
            r.seed,
            if r.success { "success" } else { "failure" },
            alarm.map_or("; no alarm".into(), |(q, f)| format!(
                "; alarm at query {q} (t = {:.1} s, red frame)",
                f as f64 * FRAME_STEP_S
            ))
        );
        let cells = strip_cells(n, STRIP_FRAMES, FRAME_STEP_S, alarm.map(|a| a.1));
        let mut notes = Vec::with_capacity(names.len());
        for name in names {
            let path = out.join(name);
            write_strip(&path, frames, &cells, &title)?;
            notes.push(format!("  frame strip: {} ({title})", path.display()));
        }
        Ok(notes)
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

/// The frame index at which query `q` was asked: frame 0 is the start, one frame follows each
/// control step, and each query but the last executes [`EXEC_HORIZON`] steps.
pub fn alarm_frame(q: usize) -> usize {
    q * EXEC_HORIZON
}

/// One frame of a strip.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StripCell {
    /// Its index among the rollout's frames.
    pub frame: usize,
    /// Its time since the start (s).
    pub t_s: f64,
    /// Whether it is the first alarmed frame (the alarm query's).
    pub alarm: bool,
}

impl StripCell {
    /// Its caption: `t = 5.6 s`, or `ALARM  t = 5.6 s` on the alarm query's frame.
    pub fn caption(&self) -> String {
        if self.alarm { format!("ALARM  t = {:.1} s", self.t_s) } else { format!("t = {:.1} s", self.t_s) }
    }
}

/// Which of `n` frames a strip of `slots` shows: evenly spaced from the first to the last,
/// each distinct (fewer when `n < slots`); with an alarm at frame `alarm`, the pick nearest to
/// it is moved onto it (not the first or last when there are three or more), so the alarm
/// query's own frame is shown, and marked.
pub fn strip_cells(n: usize, slots: usize, step_s: f64, alarm: Option<usize>) -> Vec<StripCell> {
    let k = slots.min(n);
    if k == 0 {
        return Vec::new();
    }
    let mut picks: Vec<usize> = if k == 1 { vec![0] } else { (0..k).map(|i| i * (n - 1) / (k - 1)).collect() };
    let alarm = alarm.map(|a| a.min(n - 1));
    if let Some(a) = alarm
        && !picks.contains(&a)
    {
        let movable = if k >= 3 { 1..k - 1 } else { 0..k };
        let nearest = movable.min_by_key(|&i| picks[i].abs_diff(a)).expect("at least one pick");
        picks[nearest] = a;
        picks.sort_unstable();
    }
    picks.into_iter().map(|f| StripCell { frame: f, t_s: f as f64 * step_s, alarm: Some(f) == alarm }).collect()
}

/// The strip's geometry (pixels).
struct StripLayout {
    width: usize,
    height: usize,
}

const MARGIN: usize = 8;
const GAP: usize = 10;
const BORDER: usize = 4;
const TITLE_H: usize = 30;
const CAPTION_H: usize = 28;
const ALARM_RED: [u8; 3] = [214, 39, 40];

impl StripLayout {
    fn new(cells: usize) -> Self {
        let cells = cells.max(1);
        Self {
            width: 2 * MARGIN + cells * FRAME_SIZE + (cells - 1) * GAP,
            height: TITLE_H + FRAME_SIZE + CAPTION_H + MARGIN / 2,
        }
    }

    /// The top-left corner of cell `i`'s frame.
    fn frame_origin(i: usize) -> (usize, usize) {
        (MARGIN + i * (FRAME_SIZE + GAP), TITLE_H)
    }
}

/// The strip's pixels (RGB, row-major) without its text: the frames side by side on white,
/// a red border around the alarm frame.
fn strip_pixels(frames: &[u8], cells: &[StripCell]) -> (Vec<u8>, StripLayout) {
    let layout = StripLayout::new(cells.len());
    let w = layout.width;
    let mut img = vec![255u8; w * layout.height * 3];
    for (i, cell) in cells.iter().enumerate() {
        let (x0, y0) = StripLayout::frame_origin(i);
        if cell.alarm {
            for y in y0 - BORDER..y0 + FRAME_SIZE + BORDER {
                for x in x0 - BORDER..x0 + FRAME_SIZE + BORDER {
                    img[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&ALARM_RED);
                }
            }
        }
        let src = &frames[cell.frame * FRAME_BYTES..(cell.frame + 1) * FRAME_BYTES];
        for y in 0..FRAME_SIZE {
            let d = ((y0 + y) * w + x0) * 3;
            img[d..d + FRAME_SIZE * 3].copy_from_slice(&src[y * FRAME_SIZE * 3..(y + 1) * FRAME_SIZE * 3]);
        }
    }
    (img, layout)
}

/// Writes the strip of `cells` to `path`: `title` above, each frame's caption below it.
fn write_strip(path: &Path, frames: &[u8], cells: &[StripCell], title: &str) -> Result<()> {
    let (mut img, layout) = strip_pixels(frames, cells);
    let (w, h) = (layout.width, layout.height);
    {
        let e = plot_error;
        let root = BitMapBackend::with_buffer(&mut img, (w as u32, h as u32)).into_drawing_area();
        let title_style = ("sans-serif", 18).into_font().color(&BLACK).pos(Pos::new(HPos::Left, VPos::Center));
        root.draw_text(title, &title_style, (MARGIN as i32, (TITLE_H / 2) as i32 - 2)).map_err(e)?;
        for (i, cell) in cells.iter().enumerate() {
            let (x0, y0) = StripLayout::frame_origin(i);
            let colour = if cell.alarm { RGBColor(ALARM_RED[0], ALARM_RED[1], ALARM_RED[2]) } else { BLACK };
            let font =
                if cell.alarm { ("sans-serif", 17, FontStyle::Bold) } else { ("sans-serif", 17, FontStyle::Normal) };
            let style = font.into_font().color(&colour).pos(Pos::new(HPos::Center, VPos::Center));
            let at = ((x0 + FRAME_SIZE / 2) as i32, (y0 + FRAME_SIZE + BORDER + CAPTION_H / 2) as i32);
            root.draw_text(&cell.caption(), &style, at).map_err(e)?;
        }
        root.present().map_err(e)?;
    }
    let file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut enc = mujoco_rs::renderer::png::Encoder::new(std::io::BufWriter::new(file), w as u32, h as u32);
    enc.set_color(mujoco_rs::renderer::png::ColorType::Rgb);
    enc.set_depth(mujoco_rs::renderer::png::BitDepth::Eight);
    enc.write_header()?.write_image_data(&img)?;
    Ok(())
}

/// One Rerun file per split (`<dir>/<split>.rrd`) of the test episodes, written by the Python
/// viewer (`python -m sentinel.view`, rerun-sdk: docs/observe.md, "Rerun") with the demo's
/// calibration; frames JPEG-compressed, one per query, to keep the files small. The Python is
/// the one `sentinel view` runs (`sentinel_launcher::viewer::ViewerPython`). Returns one line per file written, or the one line saying why
/// none was (no such Python, no `sentinel.view` or rerun-sdk in it, or the viewer failed).
pub fn rerun_files(dir: &Path, test_dirs: &[(String, std::path::PathBuf)], calibration: &Path) -> Vec<String> {
    use std::process::Command;
    let viewer = sentinel_launcher::viewer::ViewerPython::find();
    if let Err(why) = viewer.probe() {
        return vec![format!("no .rrd written: {why}")];
    }
    let python = &viewer.path;
    let mut notes = Vec::new();
    for split in Split::ALL {
        let dirs: Vec<&std::path::PathBuf> =
            test_dirs.iter().filter(|(s, _)| s == split.name()).map(|(_, d)| d).collect();
        if dirs.is_empty() {
            continue;
        }
        let out = dir.join(format!("{}.rrd", split.name()));
        let frame_stride = EXEC_HORIZON.to_string();
        let run = Command::new(python)
            .args(["-m", "sentinel.view", "--rrd"])
            .arg(&out)
            .arg("--calibration")
            .arg(calibration)
            .args(["--jpeg-quality", "85", "--frame-stride", &frame_stride])
            .args(&dirs)
            .output();
        match run {
            Ok(o) if o.status.success() => notes.push(format!("wrote {} ({} episodes)", out.display(), dirs.len())),
            Ok(o) => {
                notes
                    .push(format!("no .rrd written: the viewer failed: {}", String::from_utf8_lossy(&o.stderr).trim()));
                break;
            }
            Err(e) => {
                notes.push(format!("no .rrd written: cannot run {} ({e})", python.display()));
                break;
            }
        }
    }
    notes
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strips_span_the_episode_and_show_the_alarm_query_frame_marked() {
        // 120 frames (12 s), alarm at query 7: frame 56, t = 5.6 s.
        let cells = strip_cells(120, 8, 0.1, Some(alarm_frame(7)));
        assert_eq!(cells.len(), 8);
        let frames: Vec<usize> = cells.iter().map(|c| c.frame).collect();
        assert_eq!(frames, [0, 17, 34, 56, 68, 85, 102, 119], "51 moved onto 56");
        assert!(frames.windows(2).all(|w| w[0] < w[1]), "in time order, distinct");
        let marked: Vec<&StripCell> = cells.iter().filter(|c| c.alarm).collect();
        assert_eq!(marked.len(), 1, "one alarm mark");
        assert_eq!(marked[0].frame, 56);
        assert_eq!(marked[0].caption(), "ALARM  t = 5.6 s");
        assert_eq!(cells[0].caption(), "t = 0.0 s");
        assert_eq!(cells[7].caption(), "t = 11.9 s");
        // Every frame before the mark is earlier than the alarm, every one after it later.
        let at = cells.iter().position(|c| c.alarm).unwrap();
        assert!(cells[..at].iter().all(|c| c.t_s < 5.6) && cells[at + 1..].iter().all(|c| c.t_s > 5.6));
    }

    #[test]
    fn the_first_and_last_frames_stay_unless_the_alarm_is_on_them() {
        // Alarm at the start: frame 0 is already shown and gets the mark.
        let cells = strip_cells(200, 8, 0.1, Some(0));
        assert_eq!(cells[0].frame, 0);
        assert!(cells[0].alarm && cells.iter().filter(|c| c.alarm).count() == 1);
        // Alarm one frame after the start: an interior pick moves, the start stays.
        let cells = strip_cells(200, 8, 0.1, Some(1));
        assert_eq!((cells[0].frame, cells[1].frame, cells[7].frame), (0, 1, 199));
        assert!(cells[1].alarm);
        // Alarm past the last frame (the episode ended at that query): the last frame is marked.
        let cells = strip_cells(50, 8, 0.1, Some(alarm_frame(9)));
        assert_eq!(cells.last().map(|c| (c.frame, c.alarm)), Some((49, true)));
        // No alarm, no mark.
        assert!(strip_cells(200, 8, 0.1, None).iter().all(|c| !c.alarm));
    }

    #[test]
    fn short_episodes_give_fewer_distinct_frames() {
        let cells = strip_cells(3, 8, 0.1, Some(2));
        assert_eq!(cells.iter().map(|c| c.frame).collect::<Vec<_>>(), [0, 1, 2]);
        assert!(cells[2].alarm);
        let one = strip_cells(1, 8, 0.1, None);
        assert_eq!(one.len(), 1);
        assert!(strip_cells(0, 8, 0.1, Some(3)).is_empty());
        // Two slots: the alarm frame may replace either end.
        let two = strip_cells(10, 2, 0.1, Some(3));
        assert_eq!(two.iter().map(|c| c.frame).collect::<Vec<_>>(), [3, 9]);
    }

    #[test]
    fn the_alarm_frame_alone_has_a_red_border() {
        let n = 4;
        // Frame i is filled with grey level 10 * (i + 1).
        let frames: Vec<u8> = (0..n).flat_map(|i| std::iter::repeat_n(10 * (i as u8 + 1), FRAME_BYTES)).collect();
        let cells = strip_cells(n, 3, 0.1, Some(1));
        assert_eq!(cells.iter().map(|c| (c.frame, c.alarm)).collect::<Vec<_>>(), [(0, false), (1, true), (3, false)]);
        let (img, layout) = strip_pixels(&frames, &cells);
        assert_eq!(img.len(), layout.width * layout.height * 3);
        let px = |x: usize, y: usize| -> [u8; 3] {
            let i = (y * layout.width + x) * 3;
            [img[i], img[i + 1], img[i + 2]]
        };
        for (i, cell) in cells.iter().enumerate() {
            let (x0, y0) = StripLayout::frame_origin(i);
            let grey = 10 * (cell.frame as u8 + 1);
            assert_eq!(px(x0 + 5, y0 + 5), [grey; 3], "cell {i} shows frame {}", cell.frame);
            let ring =
                [px(x0 - 1, y0 + 50), px(x0 + FRAME_SIZE, y0 + 50), px(x0 + 50, y0 - 1), px(x0 + 50, y0 + FRAME_SIZE)];
            let want = if cell.alarm { ALARM_RED } else { [255; 3] };
            assert!(ring.iter().all(|&p| p == want), "cell {i}: border {ring:?}");
        }
    }
}
