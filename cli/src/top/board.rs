//! What `sentinel top` shows, folded from the daemon's events (`<prefix>/events`,
//! [`sentinel_core::wire::Event`]) and its status: one row per open episode, the recent alarms
//! and ended episodes, the events lost; and its plain-text frame (`--once`).

use std::collections::{BTreeMap, VecDeque};
use std::fmt::Write;

use sentinel_core::wire::{
    Event, MAX_DETECTORS, decode_text, detector, event_kind, success_label, verdict_flags, vlm_status,
};

/// Recent alarms and ended episodes kept.
pub const KEEP_RECENT: usize = 8;

/// One open episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRow {
    /// The episode id.
    pub id: u64,
    /// Its task.
    pub task: String,
    /// The last query index seen (None before the first check).
    pub query: Option<u64>,
    /// Cumulative scores of the last check.
    pub scores: [f64; MAX_DETECTORS],
    /// Thresholds of the last check.
    pub thresholds: [f64; MAX_DETECTORS],
    /// Slots computed.
    pub detector_mask: u32,
    /// Slots over their threshold.
    pub alarm_mask: u32,
    /// Slots raising the combined alarm.
    pub alarm_detectors: u32,
    /// Verdict flags of the last check (BEGIN's response flags before it).
    pub flags: u32,
    /// The VLM state code.
    pub vlm_status: u32,
    /// The VLM's last answer, if any.
    pub vlm_answer: String,
    /// The per-query scalar names (slots 5..), from BEGIN.
    pub scalar_names: Vec<String>,
    /// The first query index at which the combined alarm was seen.
    pub alarmed_at: Option<u64>,
}

impl EpisodeRow {
    fn new(id: u64, task: String) -> EpisodeRow {
        EpisodeRow {
            id,
            task,
            query: None,
            scores: [0.0; MAX_DETECTORS],
            thresholds: [f64::INFINITY; MAX_DETECTORS],
            detector_mask: 0,
            alarm_mask: 0,
            alarm_detectors: 0,
            flags: 0,
            vlm_status: vlm_status::DISABLED,
            vlm_answer: String::new(),
            scalar_names: Vec::new(),
            alarmed_at: None,
        }
    }

    /// Whether the combined alarm is raised.
    pub fn alarm(&self) -> bool {
        self.flags & verdict_flags::ALARM != 0
    }

    /// The name of detector slot `slot`.
    pub fn detector_name(&self, slot: usize) -> String {
        match slot {
            s if s < detector::SCALAR_BASE => detector::FIXED_NAMES[s].to_owned(),
            s => match self.scalar_names.get(s - detector::SCALAR_BASE) {
                Some(name) => format!("scalar_{name}"),
                None => format!("slot_{s}"),
            },
        }
    }

    /// The slots shown: the alarm detectors, else (uncalibrated) STAC's MMD.
    pub fn shown_slots(&self) -> Vec<usize> {
        let slots: Vec<usize> = (0..MAX_DETECTORS).filter(|s| self.alarm_detectors & (1 << s) != 0).collect();
        if slots.is_empty() { vec![detector::STAC_MMD] } else { slots }
    }

    /// The largest score-to-threshold ratio among the shown slots (0 without thresholds).
    pub fn ratio(&self) -> f64 {
        self.shown_slots()
            .into_iter()
            .map(|s| {
                if self.thresholds[s].is_finite() && self.thresholds[s] > 0.0 {
                    self.scores[s] / self.thresholds[s]
                } else {
                    0.0
                }
            })
            .fold(0.0, f64::max)
    }

    /// The VLM column: its state and the start of its last answer.
    pub fn vlm_text(&self) -> String {
        if self.flags & verdict_flags::VLM == 0 {
            return "-".into();
        }
        let state = match self.vlm_status {
            vlm_status::PENDING => "pending",
            vlm_status::OK => "ok",
            vlm_status::FAILURE => "FAILURE",
            vlm_status::UNAVAILABLE => "unavailable",
            vlm_status::UNPARSABLE => "unparsable",
            _ => "none",
        };
        let answer: String = self.vlm_answer.split_whitespace().collect::<Vec<_>>().join(" ");
        if answer.is_empty() { state.to_owned() } else { format!("{state}: {}", truncate(&answer, 40)) }
    }
}

/// An alarm as it was raised.
#[derive(Debug, Clone, PartialEq)]
pub struct AlarmNote {
    /// Unix time in nanoseconds of the check.
    pub unix_ns: u64,
    /// The episode.
    pub id: u64,
    /// Its task.
    pub task: String,
    /// The query that raised it.
    pub query: u64,
    /// The detectors over their thresholds, by name (and `vlm` for the VLM half).
    pub detectors: Vec<String>,
}

/// An ended episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EndedNote {
    /// The episode.
    pub id: u64,
    /// Its task.
    pub task: String,
    /// Queries scored.
    pub queries: u64,
    /// `success`, `failure` or `unlabelled`.
    pub label: &'static str,
    /// Why it ended.
    pub why: String,
    /// Whether it had alarmed at its end.
    pub alarm: bool,
}

/// How the rows are ordered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum SortKey {
    /// Episode id (begin order within a daemon).
    #[default]
    Id,
    /// Task name.
    Task,
    /// Highest score-to-threshold ratio first.
    Score,
    /// Most queries first.
    Query,
}

impl SortKey {
    /// The next key (the `s` key of the interactive view).
    pub fn next(self) -> SortKey {
        match self {
            SortKey::Id => SortKey::Task,
            SortKey::Task => SortKey::Score,
            SortKey::Score => SortKey::Query,
            SortKey::Query => SortKey::Id,
        }
    }

    /// Its name.
    pub fn name(self) -> &'static str {
        match self {
            SortKey::Id => "id",
            SortKey::Task => "task",
            SortKey::Score => "score",
            SortKey::Query => "query",
        }
    }
}

/// Everything `sentinel top` folded from the events.
#[derive(Debug, Default)]
pub struct Board {
    /// Open episodes by id.
    pub open: BTreeMap<u64, EpisodeRow>,
    /// Most recent alarms, newest last.
    pub alarms: VecDeque<AlarmNote>,
    /// Most recently ended episodes, newest last.
    pub ended: VecDeque<EndedNote>,
    /// Events received.
    pub received: u64,
    /// Events lost (gaps in the sequence numbers).
    pub lost: u64,
    /// The last sequence number seen.
    pub last_sequence: u64,
    /// The last calibration reload: (tasks calibrated, files rejected).
    pub last_reload: Option<(u32, u32)>,
}

fn text_of(field: &[u8]) -> String {
    decode_text(field).unwrap_or("?").to_owned()
}

fn truncate(s: &str, n: usize) -> String {
    if s.chars().count() <= n { s.to_owned() } else { format!("{}…", s.chars().take(n - 1).collect::<String>()) }
}

impl Board {
    /// Folds one event in.
    pub fn apply(&mut self, e: &Event) {
        self.received += 1;
        if self.last_sequence != 0 && e.sequence > self.last_sequence + 1 {
            self.lost += e.sequence - self.last_sequence - 1;
        }
        if e.sequence < self.last_sequence {
            // A restarted daemon counts from 1 again: its episodes are new.
            self.open.clear();
        }
        self.last_sequence = e.sequence;
        match e.kind {
            event_kind::BEGIN => {
                let mut row = EpisodeRow::new(e.episode_id, text_of(&e.task));
                row.flags = e.flags & (verdict_flags::UNCALIBRATED | verdict_flags::VLM);
                let names = text_of(&e.text);
                row.scalar_names = names.split(',').filter(|n| !n.is_empty()).map(str::to_owned).collect();
                self.open.insert(e.episode_id, row);
            }
            event_kind::CHECK if e.error == 0 => {
                let row =
                    self.open.entry(e.episode_id).or_insert_with(|| EpisodeRow::new(e.episode_id, text_of(&e.task)));
                let was = row.alarm();
                row.query = Some(e.query_index);
                row.scores = e.scores;
                row.thresholds = e.thresholds;
                row.detector_mask = e.detector_mask;
                row.alarm_mask = e.alarm_mask;
                row.alarm_detectors = e.alarm_detectors;
                row.flags = e.flags;
                row.vlm_status = e.vlm_status;
                if e.alarm() && !was {
                    row.alarmed_at.get_or_insert(e.query_index);
                    let mut detectors: Vec<String> = (0..MAX_DETECTORS)
                        .filter(|s| e.alarm_mask & e.alarm_detectors & (1 << s) != 0)
                        .map(|s| row.detector_name(s))
                        .collect();
                    if e.flags & verdict_flags::VLM_ALARM != 0 {
                        detectors.push("vlm".into());
                    }
                    let note = AlarmNote {
                        unix_ns: e.unix_ns,
                        id: e.episode_id,
                        task: row.task.clone(),
                        query: e.query_index,
                        detectors,
                    };
                    push_bounded(&mut self.alarms, note);
                }
            }
            event_kind::VLM_ANSWER => {
                if let Some(row) = self.open.get_mut(&e.episode_id) {
                    row.vlm_status = e.vlm_status;
                    row.vlm_answer = text_of(&e.text);
                    row.flags |= verdict_flags::VLM;
                }
            }
            event_kind::END => {
                let row = self.open.remove(&e.episode_id);
                let label = match e.success {
                    success_label::SUCCESS => "success",
                    success_label::FAILURE => "failure",
                    _ => "unlabelled",
                };
                let note = EndedNote {
                    id: e.episode_id,
                    task: row.map_or_else(|| text_of(&e.task), |r| r.task),
                    queries: e.query_index,
                    label,
                    why: text_of(&e.text),
                    alarm: e.alarm(),
                };
                push_bounded(&mut self.ended, note);
            }
            event_kind::RELOAD => self.last_reload = Some((e.calibrated_tasks, e.rejected_files)),
            _ => {}
        }
    }

    /// The open episodes shown: those whose task contains `filter` (all when empty), in `sort` order.
    pub fn rows(&self, sort: SortKey, filter: &str, alarmed_only: bool) -> Vec<&EpisodeRow> {
        let mut rows: Vec<&EpisodeRow> = self
            .open
            .values()
            .filter(|r| filter.is_empty() || r.task.contains(filter))
            .filter(|r| !alarmed_only || r.alarm())
            .collect();
        match sort {
            SortKey::Id => {}
            SortKey::Task => rows.sort_by(|a, b| a.task.cmp(&b.task).then(a.id.cmp(&b.id))),
            SortKey::Score => rows.sort_by(|a, b| b.ratio().total_cmp(&a.ratio()).then(a.id.cmp(&b.id))),
            SortKey::Query => rows.sort_by(|a, b| b.query.cmp(&a.query).then(a.id.cmp(&b.id))),
        }
        rows
    }
}

fn push_bounded<T>(queue: &mut VecDeque<T>, item: T) {
    if queue.len() == KEEP_RECENT {
        queue.pop_front();
    }
    queue.push_back(item);
}

/// A bar of `width` cells: `score / threshold` filled, `!` past the threshold.
pub fn bar(score: f64, threshold: f64, width: usize) -> String {
    if !threshold.is_finite() || threshold <= 0.0 {
        return format!("{:width$}", "(no threshold)");
    }
    let ratio = (score / threshold).max(0.0);
    let filled = ((ratio.min(1.0) * width as f64).round() as usize).min(width);
    let fill = if ratio > 1.0 { '!' } else { '#' };
    format!("{}{}", fill.to_string().repeat(filled), ".".repeat(width - filled))
}

/// One detector cell: `name score/threshold [bar]`.
pub fn detector_cell(row: &EpisodeRow, slot: usize, width: usize) -> String {
    let threshold = row.thresholds[slot];
    let thr = if threshold.is_finite() { format!("{threshold:.3}") } else { "-".into() };
    format!("{} {:.3}/{} [{}]", row.detector_name(slot), row.scores[slot], thr, bar(row.scores[slot], threshold, width))
}

/// The daemon's header line from its `STATUS_DETAIL` JSON (or why there is none).
pub fn status_line(status: &Result<serde_json::Value, String>) -> String {
    match status {
        Ok(s) => {
            let num = |v: &serde_json::Value| v.as_f64().map_or("-".to_owned(), |x| format!("{x:.0}"));
            format!(
                "sentineld {} prefix {} pid {} up {} s | clients {} | open episodes {} | checks {} | compute p50 {} us p99 {} us",
                s["version"].as_str().unwrap_or("?"),
                s["prefix"].as_str().unwrap_or("?"),
                s["pid"],
                num(&s["uptime_s"]),
                num(&s["clients"]),
                num(&s["open_episodes"]),
                num(&s["checks_served"]),
                num(&s["compute_us"]["p50"]),
                num(&s["compute_us"]["p99"]),
            )
        }
        Err(e) => format!("sentineld: no status ({e})"),
    }
}

/// The plain-text frame (`--once`, and what the interactive view lays out).
pub fn render_text(board: &Board, status: &Result<serde_json::Value, String>, sort: SortKey, filter: &str) -> String {
    let mut out = String::new();
    let w = &mut out;
    let _ = writeln!(w, "{}", status_line(status));
    let reload =
        board.last_reload.map_or(String::new(), |(c, r)| format!(" | last reload: {c} calibrated, {r} rejected"));
    let _ = writeln!(w, "events: {} received, {} lost{reload}", board.received, board.lost);
    let rows = board.rows(sort, filter, false);
    let _ = writeln!(w);
    let _ = writeln!(
        w,
        "OPEN EPISODES ({}, sort {}{})",
        rows.len(),
        sort.name(),
        if filter.is_empty() { String::new() } else { format!(", task ~ {filter:?}") }
    );
    let _ = writeln!(w, "{:<16} {:<16} {:>6} {:<6} {:<24} DETECTORS", "EPISODE", "TASK", "QUERY", "STATE", "VLM");
    for r in &rows {
        let state = if r.alarm() {
            "ALARM"
        } else if r.flags & verdict_flags::UNCALIBRATED != 0 {
            "uncal"
        } else {
            "ok"
        };
        let query = r.query.map_or("-".to_owned(), |q| q.to_string());
        let cells: Vec<String> = r.shown_slots().into_iter().map(|s| detector_cell(r, s, 20)).collect();
        let _ = writeln!(
            w,
            "{:016x} {:<16} {:>6} {:<6} {:<24} {}",
            r.id,
            truncate(&r.task, 16),
            query,
            state,
            truncate(&r.vlm_text(), 24),
            cells.join("  ")
        );
    }
    let _ = writeln!(w);
    let _ = writeln!(w, "RECENT ALARMS ({})", board.alarms.len());
    for a in board.alarms.iter().rev() {
        let _ = writeln!(
            w,
            "  {:016x} {:<16} query {:>5}  {}",
            a.id,
            truncate(&a.task, 16),
            a.query,
            a.detectors.join(", ")
        );
    }
    let _ = writeln!(w);
    let _ = writeln!(w, "ENDED ({})", board.ended.len());
    for e in board.ended.iter().rev() {
        let _ = writeln!(
            w,
            "  {:016x} {:<16} {:>5} queries  {:<10} {}{}",
            e.id,
            truncate(&e.task, 16),
            e.queries,
            e.label,
            e.why,
            if e.alarm { "  (alarmed)" } else { "" }
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use sentinel_core::wire::encode_text;

    fn event(kind: u32, seq: u64, id: u64) -> Event {
        let mut e = Event { kind, sequence: seq, episode_id: id, ..Default::default() };
        encode_text(&mut e.task, "pusht");
        e
    }

    #[test]
    fn the_board_follows_an_episode_and_counts_losses() {
        let mut b = Board::default();
        let mut begin = event(event_kind::BEGIN, 1, 7);
        encode_text(&mut begin.text, "grip");
        b.apply(&begin);
        let mut check = event(event_kind::CHECK, 2, 7);
        check.alarm_detectors = 1 | 1 << 5;
        check.thresholds[0] = 2.0;
        check.scores[0] = 1.0;
        b.apply(&check);
        assert_eq!(b.open[&7].ratio(), 0.5);
        assert_eq!(b.open[&7].detector_name(5), "scalar_grip");
        assert!(b.alarms.is_empty());
        // Two events lost, then the alarm.
        let mut alarm = check;
        alarm.sequence = 5;
        alarm.query_index = 3;
        alarm.scores[0] = 3.0;
        alarm.alarm_mask = 1;
        alarm.flags = verdict_flags::ALARM;
        b.apply(&alarm);
        assert_eq!(b.lost, 2);
        assert_eq!(b.alarms.len(), 1);
        assert_eq!((b.alarms[0].query, b.alarms[0].detectors.clone()), (3, vec!["stac_mmd".to_owned()]));
        let text = render_text(&b, &Err("test".into()), SortKey::Score, "");
        assert!(text.contains("ALARM"), "{text}");
        assert!(text.contains("stac_mmd 3.000/2.000 [!!!!!!!!!!!!!!!!!!!!]"), "{text}");
        let mut end = event(event_kind::END, 6, 7);
        end.success = success_label::FAILURE;
        end.query_index = 4;
        encode_text(&mut end.text, "ended by client");
        b.apply(&end);
        assert!(b.open.is_empty());
        assert_eq!((b.ended[0].label, b.ended[0].queries), ("failure", 4));
        assert!(b.rows(SortKey::Id, "", false).is_empty());
    }

    #[test]
    fn bars_fill_to_the_threshold() {
        assert_eq!(bar(1.0, 2.0, 10), "#####.....");
        assert_eq!(bar(0.0, 2.0, 4), "....");
        assert_eq!(bar(5.0, 2.0, 4), "!!!!");
        assert_eq!(bar(1.0, f64::INFINITY, 4).trim(), "(no threshold)");
    }

    #[test]
    fn rows_sort_and_filter() {
        let mut b = Board::default();
        for (seq, (id, task, ratio)) in [(1u64, "b", 0.1), (2, "a", 0.9), (3, "ab", 0.5)].into_iter().enumerate() {
            let mut c = event(event_kind::CHECK, seq as u64 + 1, id);
            encode_text(&mut c.task, task);
            c.alarm_detectors = 1;
            c.thresholds[0] = 1.0;
            c.scores[0] = ratio;
            c.query_index = id;
            b.apply(&c);
        }
        let ids = |rows: Vec<&EpisodeRow>| rows.iter().map(|r| r.id).collect::<Vec<_>>();
        assert_eq!(ids(b.rows(SortKey::Id, "", false)), vec![1, 2, 3]);
        assert_eq!(ids(b.rows(SortKey::Task, "", false)), vec![2, 3, 1]);
        assert_eq!(ids(b.rows(SortKey::Score, "", false)), vec![2, 3, 1]);
        assert_eq!(ids(b.rows(SortKey::Query, "", false)), vec![3, 2, 1]);
        assert_eq!(ids(b.rows(SortKey::Id, "a", false)), vec![2, 3]);
        assert!(b.rows(SortKey::Id, "", true).is_empty());
    }
}
