//! The interactive view of `sentinel top` (ratatui, crossterm backend): the frame of
//! [`super::render_text`] laid out with alarms in red, redrawn every refresh and at every key.
//! Keys: `q` / Esc quit, `s` cycles the sort, `a` shows alarmed episodes only, `/` edits the
//! task filter (Enter keeps it, Esc clears it).

use std::time::{Duration, Instant};

use ratatui::crossterm::event::{self, Event as TermEvent, KeyCode, KeyEventKind};
use ratatui::layout::{Constraint, Layout};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Paragraph};

use super::EventStream;
use super::board::{Board, SortKey, detector_cell, status_line};

struct View {
    sort: SortKey,
    filter: String,
    editing: bool,
    alarmed_only: bool,
}

fn lines(board: &Board, view: &View) -> Vec<Line<'static>> {
    let mut out = Vec::new();
    let rows = board.rows(view.sort, &view.filter, view.alarmed_only);
    let header = format!("{:<16} {:<16} {:>6} {:<6} {:<24} DETECTORS", "EPISODE", "TASK", "QUERY", "STATE", "VLM");
    out.push(Line::from(Span::styled(header, Style::default().add_modifier(Modifier::BOLD))));
    for r in rows {
        let (state, style) = if r.alarm() {
            ("ALARM", Style::default().fg(Color::Red).add_modifier(Modifier::BOLD))
        } else if r.flags & sentinel_core::wire::verdict_flags::UNCALIBRATED != 0 {
            ("uncal", Style::default().fg(Color::DarkGray))
        } else {
            ("ok", Style::default().fg(Color::Green))
        };
        let cells: Vec<String> = r.shown_slots().into_iter().map(|s| detector_cell(r, s, 20)).collect();
        let vlm: String = r.vlm_text().chars().take(24).collect();
        out.push(Line::from(vec![
            Span::raw(format!(
                "{:016x} {:<16} {:>6} ",
                r.id,
                r.task.chars().take(16).collect::<String>(),
                r.query.map_or("-".to_owned(), |q| q.to_string())
            )),
            Span::styled(format!("{state:<6}"), style),
            Span::raw(format!(" {vlm:<24} {}", cells.join("  "))),
        ]));
    }
    out
}

fn recent(board: &Board) -> Vec<Line<'static>> {
    let mut out: Vec<Line<'static>> = board
        .alarms
        .iter()
        .rev()
        .map(|a| {
            Line::from(Span::styled(
                format!("ALARM {:016x} {:<16} query {:>5}  {}", a.id, a.task, a.query, a.detectors.join(", ")),
                Style::default().fg(Color::Red),
            ))
        })
        .collect();
    out.extend(board.ended.iter().rev().map(|e| {
        Line::from(format!(
            "ended {:016x} {:<16} {:>5} queries  {:<10} {}{}",
            e.id,
            e.task,
            e.queries,
            e.label,
            e.why,
            if e.alarm { "  (alarmed)" } else { "" }
        ))
    }));
    out
}

/// Runs the view until `q` or Esc; the terminal is restored on every exit path.
pub fn run(
    prefix: &str,
    stream: &EventStream,
    mut board: Board,
    refresh: Duration,
    sort: SortKey,
    filter: String,
) -> anyhow::Result<()> {
    let mut terminal = ratatui::init();
    let result = (|| -> anyhow::Result<()> {
        let mut view = View { sort, filter, editing: false, alarmed_only: false };
        let mut status = super::status(prefix, refresh);
        let mut last_status = Instant::now();
        loop {
            stream.drain(&mut board)?;
            if last_status.elapsed() >= refresh {
                status = super::status(prefix, refresh);
                last_status = Instant::now();
            }
            terminal.draw(|frame| {
                let [head, table, bottom, keys] = Layout::vertical([
                    // Borders and two lines: the daemon's status, the events counts.
                    Constraint::Length(4),
                    Constraint::Min(4),
                    Constraint::Length(10),
                    Constraint::Length(1),
                ])
                .areas(frame.area());
                let events = format!("events: {} received, {} lost", board.received, board.lost);
                frame.render_widget(
                    Paragraph::new(vec![Line::from(status_line(&status)), Line::from(events)])
                        .block(Block::default().borders(Borders::ALL).title(" sentinel top ")),
                    head,
                );
                let title = format!(
                    " open episodes: sort {}{}{} ",
                    view.sort.name(),
                    if view.filter.is_empty() { String::new() } else { format!(", task ~ {:?}", view.filter) },
                    if view.alarmed_only { ", alarmed only" } else { "" }
                );
                frame.render_widget(
                    Paragraph::new(lines(&board, &view)).block(Block::default().borders(Borders::ALL).title(title)),
                    table,
                );
                frame.render_widget(
                    Paragraph::new(recent(&board))
                        .block(Block::default().borders(Borders::ALL).title(" recent alarms and ended episodes ")),
                    bottom,
                );
                let help = if view.editing {
                    format!("filter: {}_   (Enter keep, Esc clear)", view.filter)
                } else {
                    "q quit  s sort  a alarmed only  / filter by task".to_owned()
                };
                frame.render_widget(Paragraph::new(help), keys);
            })?;
            let wait = refresh.min(Duration::from_millis(100));
            if event::poll(wait)?
                && let TermEvent::Key(key) = event::read()?
                && key.kind == KeyEventKind::Press
            {
                if view.editing {
                    match key.code {
                        KeyCode::Enter => view.editing = false,
                        KeyCode::Esc => {
                            view.filter.clear();
                            view.editing = false;
                        }
                        KeyCode::Backspace => {
                            view.filter.pop();
                        }
                        KeyCode::Char(c) => view.filter.push(c),
                        _ => {}
                    }
                } else {
                    match key.code {
                        KeyCode::Char('q') | KeyCode::Esc => return Ok(()),
                        KeyCode::Char('s') => view.sort = view.sort.next(),
                        KeyCode::Char('a') => view.alarmed_only = !view.alarmed_only,
                        KeyCode::Char('/') => view.editing = true,
                        _ => {}
                    }
                }
            }
        }
    })();
    ratatui::restore();
    result
}
