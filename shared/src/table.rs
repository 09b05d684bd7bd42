//! Plain-text tables for a terminal or a log, as the tools print them (`sentinel`, the demo,
//! the latency harness): every column as wide as its widest cell, text columns left-aligned
//! and number columns right-aligned, a rule under the header (unless left out) and,
//! optionally, between groups of rows.
//!
//! ```
//! use sentinel_core::table::{Align, Table};
//! let mut t = Table::new([("split", Align::Left), ("TP", Align::Right)]);
//! t.row(["in_distribution", "3"]).unwrap();
//! t.row(["combined", "104"]).unwrap();
//! assert_eq!(
//!     t.to_string(),
//!     "split             TP\n---------------  ---\nin_distribution    3\ncombined         104\n"
//! );
//! ```

use std::fmt;

/// How a column's cells sit in its width.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Align {
    /// Padded on the right (names, labels).
    Left,
    /// Padded on the left (numbers, so their digits line up).
    Right,
}

/// A row that does not fit the table.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TableError {
    /// The row has a different number of cells than the table has columns.
    #[error("a table row has {got} cells, the table {expected} columns")]
    Cells {
        /// The table's columns.
        expected: usize,
        /// The row's cells.
        got: usize,
    },
    /// A cell holds a line break (each row is one line).
    #[error("table cell {0:?} holds a line break")]
    LineBreak(String),
}

/// One line of the body.
#[derive(Debug, Clone)]
enum Line {
    Cells(Vec<String>),
    Rule,
}

/// A table of text cells under a header row; [`Table::render`] (or `Display`) lays it out.
#[derive(Debug, Clone)]
pub struct Table {
    header: Vec<String>,
    align: Vec<Align>,
    lines: Vec<Line>,
    gap: usize,
    header_rule: bool,
}

/// The display width of a cell: its characters (the tables hold ASCII, Greek letters and
/// the like, one column each).
fn width(s: &str) -> usize {
    s.chars().count()
}

impl Table {
    /// A table with these column titles and alignments, columns two spaces apart.
    pub fn new<S: Into<String>>(columns: impl IntoIterator<Item = (S, Align)>) -> Self {
        let (header, align) = columns.into_iter().map(|(h, a)| (h.into(), a)).unzip();
        Self { header, align, lines: Vec::new(), gap: 2, header_rule: true }
    }

    /// A table whose first column is left-aligned (names) and the others right-aligned
    /// (numbers).
    pub fn numeric<S: Into<String>>(header: impl IntoIterator<Item = S>) -> Self {
        Self::new(header.into_iter().enumerate().map(|(i, h)| (h, if i == 0 { Align::Left } else { Align::Right })))
    }

    /// Leaves out the rule under the header.
    pub fn without_header_rule(mut self) -> Self {
        self.header_rule = false;
        self
    }

    /// Spaces between columns (default 2).
    pub fn with_gap(mut self, gap: usize) -> Self {
        self.gap = gap;
        self
    }

    /// The number of columns.
    pub fn columns(&self) -> usize {
        self.header.len()
    }

    /// The number of data rows (rules not counted).
    pub fn rows(&self) -> usize {
        self.lines.iter().filter(|l| matches!(l, Line::Cells(_))).count()
    }

    /// Appends a row of exactly [`Table::columns`] one-line cells.
    pub fn row<S: Into<String>>(&mut self, cells: impl IntoIterator<Item = S>) -> Result<&mut Self, TableError> {
        let cells: Vec<String> = cells.into_iter().map(Into::into).collect();
        if cells.len() != self.header.len() {
            return Err(TableError::Cells { expected: self.header.len(), got: cells.len() });
        }
        if let Some(bad) = cells.iter().find(|c| c.contains(['\n', '\r'])) {
            return Err(TableError::LineBreak(bad.clone()));
        }
        self.lines.push(Line::Cells(cells));
        Ok(self)
    }

    /// Appends a rule (a line of dashes across every column), e.g. between groups of rows.
    /// A rule right after the header or another rule, or at the end, is not drawn twice.
    pub fn rule(&mut self) -> &mut Self {
        if matches!(self.lines.last(), Some(Line::Cells(_))) {
            self.lines.push(Line::Rule);
        }
        self
    }

    /// Each column's width: its widest cell, header included.
    pub fn widths(&self) -> Vec<usize> {
        let mut widths: Vec<usize> = self.header.iter().map(|h| width(h)).collect();
        for line in &self.lines {
            if let Line::Cells(cells) = line {
                for (w, c) in widths.iter_mut().zip(cells) {
                    *w = (*w).max(width(c));
                }
            }
        }
        widths
    }

    /// The table as text: the header, a rule (unless left out), the rows; every line ends in
    /// `\n` and carries no trailing spaces.
    pub fn render(&self) -> String {
        let widths = self.widths();
        let gap = " ".repeat(self.gap);
        let cells_line = |cells: &[String]| {
            let mut s = String::new();
            for (i, ((c, &w), a)) in cells.iter().zip(&widths).zip(&self.align).enumerate() {
                if i > 0 {
                    s.push_str(&gap);
                }
                let pad = " ".repeat(w - width(c));
                match a {
                    Align::Left => {
                        s.push_str(c);
                        s.push_str(&pad);
                    }
                    Align::Right => {
                        s.push_str(&pad);
                        s.push_str(c);
                    }
                }
            }
            s.truncate(s.trim_end().len());
            s
        };
        let rule = widths.iter().map(|&w| "-".repeat(w)).collect::<Vec<_>>().join(&gap);
        let mut out = cells_line(&self.header);
        out.push('\n');
        if self.header_rule {
            out.push_str(&rule);
            out.push('\n');
        }
        let last_cells = self.lines.iter().rposition(|l| matches!(l, Line::Cells(_)));
        for (i, line) in self.lines.iter().enumerate() {
            match line {
                Line::Cells(cells) => out.push_str(&cells_line(cells)),
                Line::Rule if Some(i) < last_cells => out.push_str(&rule),
                Line::Rule => continue,
            }
            out.push('\n');
        }
        out
    }
}

impl fmt::Display for Table {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.render())
    }
}

/// A number for a table cell with a fixed number of decimals, `-` for none (an undefined
/// rate), `inf` / `-inf` for infinities, `nan` for NaN.
pub fn fixed(v: Option<f64>, decimals: usize) -> String {
    match v {
        None => "-".into(),
        Some(x) if x.is_nan() => "nan".into(),
        Some(x) if x.is_infinite() => if x > 0.0 { "inf" } else { "-inf" }.into(),
        Some(x) => format!("{x:.decimals$}"),
    }
}

/// A number of any magnitude for a table cell, e.g. a threshold: 4 decimals, or 3 in
/// scientific notation below 1e-3 and from 1e5 on, so a column never mixes `2.790e-4` with
/// a long `0.0003`; `0` for zero, `-` for none.
pub fn number(v: Option<f64>) -> String {
    match v {
        Some(0.0) => "0".into(),
        Some(x) if x.is_finite() && (x.abs() >= 1e5 || x.abs() < 1e-3) => format!("{x:.3e}"),
        other => fixed(other, 4),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Table {
        let mut t = Table::new([
            ("split", Align::Left),
            ("detector", Align::Left),
            ("TP", Align::Right),
            ("TPR", Align::Right),
        ]);
        t.row(["in_distribution", "stac_mmd *", "3", "0.600"]).unwrap();
        t.row(["in_distribution", "vlm", "12", "-"]).unwrap();
        t.rule();
        t.row(["combined", "output_variance", "104", "1.000"]).unwrap();
        t
    }

    #[test]
    fn columns_are_as_wide_as_their_widest_cell_and_line_up() {
        let text = sample().render();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(
            lines,
            [
                "split            detector          TP    TPR",
                "---------------  ---------------  ---  -----",
                "in_distribution  stac_mmd *         3  0.600",
                "in_distribution  vlm               12      -",
                "---------------  ---------------  ---  -----",
                "combined         output_variance  104  1.000",
            ]
        );
        // Every column starts (left-aligned) or ends (right-aligned) at the same offset on
        // every line, whatever the cell widths.
        let widths = sample().widths();
        assert_eq!(widths, [15, 15, 3, 5]);
        let tp_end = 15 + 2 + 15 + 2 + 3;
        for line in &lines[2..] {
            if !line.starts_with('-') {
                assert_ne!(line.as_bytes()[tp_end - 1], b' ', "{line:?}");
                assert_eq!(line.as_bytes()[tp_end], b' ', "{line:?}");
            }
        }
        assert!(text.lines().all(|l| l == l.trim_end()), "no trailing spaces");
    }

    #[test]
    fn wide_and_non_ascii_cells_widen_their_column_only() {
        let mut t = Table::new([("δ", Align::Left), ("value", Align::Right)]);
        t.row(["0.05", "76.4000"]).unwrap();
        t.row(["δ = 0.5 (quick)", "1"]).unwrap();
        let text = t.render();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "δ                  value");
        assert_eq!(lines[2], "0.05             76.4000");
        assert_eq!(lines[3], "δ = 0.5 (quick)        1");
        assert_eq!(lines.iter().map(|l| l.chars().count()).max(), Some(24));
    }

    #[test]
    fn bad_rows_are_typed_errors() {
        let mut t = Table::new([("a", Align::Left), ("b", Align::Right)]);
        assert_eq!(t.row(["1"]).unwrap_err(), TableError::Cells { expected: 2, got: 1 });
        assert_eq!(t.row(["1", "2", "3"]).unwrap_err(), TableError::Cells { expected: 2, got: 3 });
        assert!(matches!(t.row(["1", "2\r"]), Err(TableError::LineBreak(_))));
        assert_eq!(t.rows(), 0);
    }

    #[test]
    fn rules_are_never_doubled_nor_trailing() {
        let mut t = Table::new([("a", Align::Left)]).with_gap(1);
        t.rule();
        t.row(["x"]).unwrap();
        t.rule().rule();
        t.row(["y"]).unwrap();
        t.rule();
        assert_eq!(t.render(), "a\n-\nx\n-\ny\n");
        assert_eq!(t.rows(), 2);
    }

    #[test]
    fn numeric_tables_right_align_all_but_the_first_column() {
        let mut t = Table::numeric(["detector", "threshold"]).without_header_rule();
        t.row(["stac_mmd", "0.4364"]).unwrap();
        t.row(["output_variance", "16.1007"]).unwrap();
        assert_eq!(t.render(), "detector         threshold\nstac_mmd            0.4364\noutput_variance    16.1007\n");
    }

    #[test]
    fn numbers_keep_one_notation_per_magnitude() {
        assert_eq!(number(Some(76.4)), "76.4000");
        assert_eq!(number(Some(2.79e-4)), "2.790e-4");
        assert_eq!(number(Some(0.0)), "0");
        assert_eq!(number(Some(123456.0)), "1.235e5");
        assert_eq!(number(Some(f64::INFINITY)), "inf");
        assert_eq!(number(None), "-");
        assert_eq!(fixed(Some(0.97777), 3), "0.978");
        assert_eq!(fixed(Some(f64::NAN), 3), "nan");
        assert_eq!(fixed(None, 3), "-");
    }
}
