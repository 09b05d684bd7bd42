//! Starting a private `sentineld` for the demo and the tests with `sentinel-launcher`: unique
//! service prefix, its own temporary config, task settings, calibration and recording folders.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use sentinel_launcher::{Daemon, DaemonConfig, Launch};
use serde::Serialize;

/// The task name the pusher episodes use.
pub const TASK: &str = "pusher";

/// `<tasks>/pusher.toml`: the task settings given to the daemon.
#[derive(Debug, Serialize)]
struct TaskFile {
    name: &'static str,
    h: usize,
    k: usize,
    action_dim: usize,
    rate_hz: f64,
    batch: usize,
    stac: TaskStac,
}

/// `[stac]` of [`TaskFile`].
#[derive(Debug, Serialize)]
struct TaskStac {
    mmd_gamma: &'static str,
    kde_bandwidth: &'static str,
    alarm: [&'static str; 1],
}

/// The per-task settings given to the daemon (`<tasks>/pusher.toml`).
pub fn task_toml(batch: usize) -> String {
    let file = TaskFile {
        name: TASK,
        h: crate::policy::HORIZON,
        k: crate::policy::EXEC_HORIZON,
        action_dim: crate::policy::ACTION_DIM,
        rate_hz: 10.0,
        batch,
        stac: TaskStac { mmd_gamma: "median", kde_bandwidth: "max_eig", alarm: ["stac_mmd"] },
    };
    toml::to_string(&file).expect("the task settings serialise")
}

/// A `sentineld` child process; SIGTERM and wait on drop.
pub struct DaemonProcess {
    /// The process; declared first, so it is stopped before the folders are removed.
    daemon: Daemon,
    /// Its service prefix.
    pub prefix: String,
    /// Its folders (config, tasks, calibration, recordings, log).
    pub dir: tempfile::TempDir,
    /// Where it records episodes.
    recording: PathBuf,
    /// The binary it runs (for the report: `sentineld: started BINARY pid PID ...`).
    pub how: String,
    /// Whether its VLM monitor is on (recordings then end with `vlm.json`).
    vlm: bool,
}

impl DaemonProcess {
    /// Starts a daemon serving a fresh prefix for the pusher task with `batch` samples per
    /// query, recording into `recording`, with the VLM monitor of `vlm_config` when given.
    /// Runs the `sentineld` binary `$SENTINELD_BIN` names, else the one beside this executable
    /// (or one folder up, for test executables); without one, an error says what to build.
    /// The daemon exits with the calling thread (`PR_SET_PDEATHSIG`), so a demo killed by a
    /// signal leaves no daemon behind.
    pub fn start(batch: usize, recording: &Path, vlm_config: Option<&Path>) -> Result<DaemonProcess> {
        let dir = tempfile::Builder::new().prefix("sentinel-sim-").tempdir().context("creating a temp folder")?;
        let prefix = sentinel_launcher::unique_prefix("sentinel-sim", "demo");
        for sub in ["tasks", "cal"] {
            std::fs::create_dir_all(dir.path().join(sub))?;
        }
        std::fs::create_dir_all(recording).with_context(|| format!("creating {}", recording.display()))?;
        // Absolute: relative paths in a sentineld config file are relative to the file's folder.
        let recording =
            &std::fs::canonicalize(recording).with_context(|| format!("locating {}", recording.display()))?;
        std::fs::write(dir.path().join("tasks").join(format!("{TASK}.toml")), task_toml(batch))?;
        let mut config = DaemonConfig::new(prefix.clone());
        config.service.tick_ms = Some(50);
        config.tasks.dir = Some(dir.path().join("tasks"));
        config.tasks.calibration_dir = Some(dir.path().join("cal"));
        config.tasks.reload_poll_s = Some(0.5);
        config.recording.dir = Some(recording.clone());
        config.recording.tasks = Some(vec![TASK.to_owned()]);
        // Frames are published every step but not recorded: 150 kB a frame would make the
        // demo's episodes gigabytes.
        config.recording.frames = Some(false);
        config.log.filter = Some("warn".into());
        if let Some(vlm) = vlm_config {
            let vlm = std::fs::canonicalize(vlm).with_context(|| format!("VLM config {}", vlm.display()))?;
            config.vlm.config = Some(vlm);
            // The recorder waits for the answer to a query still in flight at the episode's end.
            config.vlm.answer_wait_s = Some(60.0);
        }
        let daemon = Launch::new(config, dir.path()).exit_with_parent(true).spawn()?;
        let how = daemon.binary().display().to_string();
        Ok(DaemonProcess { daemon, prefix, dir, recording: recording.to_path_buf(), how, vlm: vlm_config.is_some() })
    }

    /// The daemon's process id.
    pub fn pid(&self) -> u32 {
        self.daemon.pid()
    }

    /// Where calibration files go.
    pub fn calibration_dir(&self) -> PathBuf {
        self.dir.path().join("cal")
    }

    /// Where the daemon records episodes (`<rec>/pusher/<millis>-<id>`).
    pub fn recording_dir(&self) -> PathBuf {
        self.recording.join(TASK)
    }

    /// Its log so far.
    pub fn log(&self) -> String {
        self.daemon.log()
    }

    /// Asks the daemon to reload calibrations now (SIGHUP).
    pub fn reload(&self) {
        self.daemon.signal(libc::SIGHUP);
    }

    /// The finished recording of episode `id` (with its VLM answers when the monitor is on:
    /// the recorder writes them after the episode), waiting up to `timeout` for the writer.
    pub fn recording_of(&self, id: u64, timeout: Duration) -> Result<PathBuf> {
        let suffix = format!("-{id:016x}");
        let deadline = Instant::now() + timeout;
        loop {
            if let Ok(entries) = std::fs::read_dir(self.recording_dir()) {
                for e in entries.flatten() {
                    let name = e.file_name().to_string_lossy().into_owned();
                    let done = e.path().join(sentinel_core::episode::META_FILE).exists()
                        && (!self.vlm || e.path().join(sentinel_core::vlm::VLM_FILE).exists());
                    if name.ends_with(&suffix) && done {
                        return Ok(e.path());
                    }
                }
            }
            if Instant::now() > deadline {
                bail!("sentineld did not record episode {id:016x} within {timeout:?}; log:\n{}", self.log());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// SIGTERM, then waits (SIGKILL after 10 s).
    pub fn stop(&mut self) {
        self.daemon.stop();
    }
}
