//! `sentinel top`: a live view of one `sentineld`, fed by its event stream
//! (`<prefix>/events`, `docs/wire.md`) and its status (`STATUS_DETAIL`, as `sentinel status`):
//! the daemon's load and clients, one row per open episode (task, query, each alarm
//! detector's cumulative score as a bar against its threshold, alarm state, VLM state and last
//! answer), the recent alarms and ended episodes. Interactive (ratatui + crossterm) by default;
//! `--once` collects events for one refresh and prints one frame as plain text.

mod board;
mod ui;

use std::cell::RefCell;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use sentinel_client::EventSubscriber;

pub use board::{Board, SortKey, render_text};

/// Arguments of `sentinel top`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The daemon's service prefix (`[service] prefix` of sentineld.toml).
    #[arg(long, default_value = "sentinel")]
    pub prefix: String,
    /// Print one frame as plain text after collecting events for one refresh, and exit.
    #[arg(long)]
    pub once: bool,
    /// Refresh period, milliseconds (the status is asked for once per refresh).
    #[arg(long, default_value_t = 500)]
    pub refresh_ms: u64,
    /// Initial sort of the open episodes (`s` cycles it).
    #[arg(long, value_enum, default_value_t = SortKey::Id)]
    pub sort: SortKey,
    /// Show only the episodes whose task contains this text (`/` edits it).
    #[arg(long, default_value = "")]
    pub filter: String,
}

/// The subscriber of `<prefix>/events` (`sentinel_client::EventSubscriber`, which the Python
/// `sentinel.EventStream` wraps too).
pub struct EventStream {
    subscriber: RefCell<EventSubscriber>,
}

impl EventStream {
    /// Opens the daemon's event service (the daemon creates it; none: the daemon is not running,
    /// or runs with `[events] enabled = false`).
    pub fn open(prefix: &str) -> Result<EventStream> {
        Ok(EventStream { subscriber: RefCell::new(EventSubscriber::open(prefix)?) })
    }

    /// Folds every waiting event into `board`; returns how many.
    pub fn drain(&self, board: &mut Board) -> Result<usize> {
        let mut subscriber = self.subscriber.borrow_mut();
        let mut n = 0;
        while let Some(event) = subscriber.receive()? {
            board.apply(&event);
            n += 1;
        }
        Ok(n)
    }
}

/// The daemon's `STATUS_DETAIL` JSON, or why there is none.
pub fn status(prefix: &str, timeout: Duration) -> Result<serde_json::Value, String> {
    sentinel_client::query_status_detail(prefix, timeout).map(|s| s.json).map_err(|e| e.to_string())
}

/// Runs `sentinel top`.
pub fn run(args: &Args) -> Result<()> {
    let stream = EventStream::open(&args.prefix)?;
    let refresh = Duration::from_millis(args.refresh_ms.max(10));
    let mut board = Board::default();
    if args.once {
        // Collect for one refresh (the history a new subscriber is handed arrives first).
        let deadline = Instant::now() + refresh;
        while Instant::now() < deadline {
            stream.drain(&mut board)?;
            std::thread::sleep(Duration::from_millis(10));
        }
        stream.drain(&mut board)?;
        let status = status(&args.prefix, refresh.max(Duration::from_millis(500)));
        out!("{}", render_text(&board, &status, args.sort, &args.filter));
        return Ok(());
    }
    ui::run(&args.prefix, &stream, board, refresh, args.sort, args.filter.clone()).context("the terminal view")
}
