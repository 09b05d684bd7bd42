//! An observer of the daemon's event stream beside a measured case (issue 23's target: a
//! stopped or spinning subscriber must not change the checks' latency): a process of this
//! binary (`sentinel-bench observer`) that subscribes to `<prefix>/events` and then spins on
//! `receive` at 100% of a core, or reads as `sentinel top` does (events, and the daemon's
//! status once a refresh), or reads for a moment and is stopped with SIGSTOP, its queue left to
//! fill, as a `sentinel top` suspended with Ctrl-Z would be (not under tmux, which resumes a
//! pane's stopped process).

use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use sentinel_client::EventSubscriber;

/// `sentinel top`'s default refresh period.
const REFRESH: Duration = Duration::from_millis(250);

/// What the observer does while the case is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObserverMode {
    /// Subscribed, then stopped (SIGSTOP) before the measured part: never reads again.
    Stopped,
    /// Polls `receive` in a loop that never sleeps.
    Spinning,
    /// As `sentinel top`: drains the events and asks for STATUS_DETAIL every 250 ms.
    Refreshing,
}

impl ObserverMode {
    /// The report's name of the mode.
    pub fn name(self) -> &'static str {
        match self {
            ObserverMode::Stopped => "stopped",
            ObserverMode::Spinning => "spinning",
            ObserverMode::Refreshing => "refreshing",
        }
    }
}

/// The observer process's own loop (the hidden `observer` subcommand): opens the stream
/// (retrying while the daemon starts), prints `READY`, then reads as `mode` says until killed.
/// A stopped observer reads like a live one until the bench stops it.
pub fn run_observer(prefix: &str, mode: ObserverMode) -> Result<()> {
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut subscriber = loop {
        match EventSubscriber::open(prefix) {
            Ok(s) => break s,
            Err(e) if Instant::now() >= deadline => return Err(e).context("opening the event stream"),
            Err(_) => std::thread::sleep(Duration::from_millis(20)),
        }
    };
    let mut out = std::io::stdout().lock();
    writeln!(out, "READY")?;
    out.flush()?;
    let mut received: u64 = 0;
    loop {
        while subscriber.receive()?.is_some() {
            received += 1;
        }
        match mode {
            ObserverMode::Spinning => std::hint::spin_loop(),
            // As `sentinel top` does between refreshes (until it is stopped).
            ObserverMode::Stopped => std::thread::sleep(Duration::from_millis(100)),
            ObserverMode::Refreshing => {
                // A new client of `<prefix>/vlm` each time, as `sentinel top` and `sentinel status` do.
                let _ = sentinel_client::query_status_detail(prefix, Duration::from_millis(500));
                std::thread::sleep(REFRESH);
            }
        }
        std::hint::black_box(received);
    }
}

/// A running observer process, killed (and reaped) on drop.
pub struct Observer {
    child: Child,
    mode: ObserverMode,
}

impl Observer {
    /// Starts `sentinel-bench observer` on `prefix` and waits until it is subscribed; a
    /// [`ObserverMode::Stopped`] one is stopped by [`Observer::settle`].
    pub fn start(prefix: &str, mode: ObserverMode) -> Result<Observer> {
        let exe = std::env::current_exe().context("locating sentinel-bench")?;
        let mut child = Command::new(exe)
            .args(["observer", "--prefix", prefix, "--mode", mode.name()])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .context("starting the event-stream observer")?;
        let stdout: ChildStdout = child.stdout.take().context("observer output")?;
        let mut line = String::new();
        BufReader::new(stdout).read_line(&mut line)?;
        if line.trim() != "READY" {
            let _ = child.kill();
            let status = child.wait()?;
            bail!("the event-stream observer did not subscribe ({status})");
        }
        Ok(Observer { child, mode })
    }

    /// Just before the measured part: a stopped observer is stopped now, with the history and
    /// the warm-up's events read, so its queue fills during the measurement.
    pub fn settle(&mut self) -> Result<()> {
        if self.mode == ObserverMode::Stopped {
            // A moment for the warm-up's events to be read, as a live `top` would have.
            std::thread::sleep(Duration::from_millis(150));
            signal(self.child.id(), libc::SIGSTOP)?;
        }
        Ok(())
    }
}

impl Drop for Observer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = signal(self.child.id(), libc::SIGCONT);
        let _ = self.child.wait();
    }
}

fn signal(pid: u32, signal: libc::c_int) -> Result<()> {
    // SAFETY: kill(2) on our own child's pid, which is not reaped before Drop's wait.
    if unsafe { libc::kill(pid as libc::pid_t, signal) } != 0 {
        bail!("cannot signal the observer: {}", std::io::Error::last_os_error());
    }
    Ok(())
}
