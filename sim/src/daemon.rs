//! Starting a private `sentineld` for the demo and the tests: unique service prefix, its own
//! temporary config, task settings, calibration and recording folders.

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result, bail};

/// The task name the pusher episodes use.
pub const TASK: &str = "pusher";

/// The per-task settings given to the daemon (`<tasks>/pusher.toml`).
pub fn task_toml(batch: usize) -> String {
    format!(
        "name = \"{TASK}\"\nh = {}\nk = {}\naction_dim = {}\nrate_hz = 10.0\nbatch = {batch}\n\n[stac]\nmmd_gamma = \"median\"\nkde_bandwidth = \"max_eig\"\nalarm = [\"stac_mmd\"]\n",
        crate::policy::HORIZON,
        crate::policy::EXEC_HORIZON,
        crate::policy::ACTION_DIM
    )
}

/// A `sentineld` child process; SIGTERM and wait on drop.
pub struct DaemonProcess {
    child: Child,
    /// Its service prefix.
    pub prefix: String,
    /// Its folders (config, tasks, calibration, recordings, log).
    pub dir: tempfile::TempDir,
    /// Where it records episodes.
    recording: PathBuf,
    /// How it was started (for the report).
    pub how: String,
    /// Whether its VLM monitor is on (recordings then end with `vlm.json`).
    vlm: bool,
}

impl DaemonProcess {
    /// Starts a daemon serving a fresh prefix for the pusher task with `batch` samples per
    /// query, recording into `recording`, with the VLM monitor of `vlm_config` when given.
    /// Uses the `sentineld` binary next to this executable (or `$SENTINELD`, or on PATH);
    /// without one, runs the same daemon code in a `sentinel-sim daemon` child (this
    /// executable when it is `sentinel-sim`, else the `sentinel-sim` beside it).
    pub fn start(batch: usize, recording: &Path, vlm_config: Option<&Path>) -> Result<DaemonProcess> {
        let dir = tempfile::Builder::new().prefix("sentinel-sim-").tempdir().context("creating a temp folder")?;
        let nanos = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0) % 1_000_000_000;
        let prefix = format!("sentinel-sim/{}-{nanos}", std::process::id());
        for sub in ["tasks", "cal"] {
            std::fs::create_dir_all(dir.path().join(sub))?;
        }
        std::fs::create_dir_all(recording).with_context(|| format!("creating {}", recording.display()))?;
        // Absolute: relative paths in a sentineld config file are relative to the file's folder.
        let recording =
            &std::fs::canonicalize(recording).with_context(|| format!("locating {}", recording.display()))?;
        std::fs::write(dir.path().join("tasks").join(format!("{TASK}.toml")), task_toml(batch))?;
        let mut config = format!(
            "[service]\nprefix = \"{prefix}\"\ntick_ms = 50\n\n[tasks]\ndir = \"{}\"\ncalibration_dir = \"{}\"\nreload_poll_s = 0.5\n\n[recording]\ndir = \"{}\"\ntasks = [\"{TASK}\"]\n# Frames are published every step but not recorded: 150 kB a frame would make the\n# demo's episodes gigabytes.\nframes = false\n\n[log]\nfilter = \"warn\"\n",
            dir.path().join("tasks").display(),
            dir.path().join("cal").display(),
            recording.display()
        );
        if let Some(vlm) = vlm_config {
            let vlm = std::fs::canonicalize(vlm).with_context(|| format!("VLM config {}", vlm.display()))?;
            // The recorder waits for the answer to a query still in flight at the episode's end.
            config.push_str(&format!("\n[vlm]\nconfig = {:?}\nanswer_wait_s = 60.0\n", vlm.display().to_string()));
        }
        let config_path = dir.path().join("sentineld.toml");
        std::fs::write(&config_path, config)?;
        let log = std::fs::File::create(dir.path().join("sentineld.log"))?;
        let (mut cmd, how) = match find_sentineld() {
            Some(exe) => {
                let how = format!("{} (pid below)", exe.display());
                let mut c = Command::new(exe);
                c.arg("--config").arg(&config_path);
                (c, how)
            }
            None => {
                let exe = find_sentinel_sim().context(
                    "no sentineld binary found ($SENTINELD, beside this executable, on PATH) and no sentinel-sim \
                     to run its code: build one (cargo build --release -p sentineld)",
                )?;
                let mut c = Command::new(&exe);
                c.arg(DAEMON_SUBCOMMAND).arg("--config").arg(&config_path);
                (c, format!("{} {DAEMON_SUBCOMMAND} (sentineld's code; no sentineld binary found)", exe.display()))
            }
        };
        // SAFETY: prctl is async-signal-safe; it makes the daemon exit with its parent, so a
        // demo killed by a signal leaves no daemon behind.
        unsafe {
            cmd.pre_exec(|| {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let child = cmd.stdout(Stdio::null()).stderr(log).spawn().context("starting sentineld")?;
        Ok(DaemonProcess { child, prefix, dir, recording: recording.to_path_buf(), how, vlm: vlm_config.is_some() })
    }

    /// The daemon's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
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
        std::fs::read_to_string(self.dir.path().join("sentineld.log")).unwrap_or_default()
    }

    /// Asks the daemon to reload calibrations now (SIGHUP).
    pub fn reload(&self) {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGHUP) };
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
        if let Ok(None) = self.child.try_wait() {
            // SAFETY: kill(2) on our own child's pid.
            unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
            let deadline = Instant::now() + Duration::from_secs(10);
            while Instant::now() < deadline {
                if let Ok(Some(_)) = self.child.try_wait() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

impl Drop for DaemonProcess {
    fn drop(&mut self) {
        self.stop();
    }
}

/// The hidden `sentinel-sim` subcommand that runs sentineld's code ([`serve`]).
pub const DAEMON_SUBCOMMAND: &str = "daemon";

/// Runs sentineld's daemon code with the config file `config` until SIGTERM / SIGINT (what
/// `sentinel-sim daemon --config FILE` does when no `sentineld` binary is found).
pub fn serve(config: &Path) -> Result<()> {
    let cfg = sentineld::config::DaemonConfig::load(config).with_context(|| format!("loading {}", config.display()))?;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .or_else(|_| tracing_subscriber::EnvFilter::try_new(&cfg.log.filter))
        .context("log filter")?;
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).init();
    let signals = sentineld::server::SignalFlags::install().context("installing signal handlers")?;
    sentineld::server::run(cfg, signals).context("sentineld")
}

/// The executable that has the [`DAEMON_SUBCOMMAND`]: this one when it is `sentinel-sim`
/// (another binary embedding the demo, e.g. `sentinel`, has not), else a `sentinel-sim`
/// beside it.
fn find_sentinel_sim() -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    if exe.file_stem().is_some_and(|n| n == "sentinel-sim") {
        return Some(exe);
    }
    let beside = exe.parent()?.join("sentinel-sim");
    beside.is_file().then_some(beside)
}

fn find_sentineld() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("SENTINELD") {
        return Some(PathBuf::from(p));
    }
    let exe = std::env::current_exe().ok()?;
    let mut dirs: Vec<&Path> = Vec::new();
    if let Some(d) = exe.parent() {
        dirs.push(d);
        // Test executables live in target/<profile>/deps.
        if let Some(up) = d.parent() {
            dirs.push(up);
        }
    }
    let path_dirs: Vec<PathBuf> =
        std::env::var_os("PATH").map(|p| std::env::split_paths(&p).collect()).unwrap_or_default();
    dirs.into_iter().map(Path::to_path_buf).chain(path_dirs).map(|d| d.join("sentineld")).find(|p| p.is_file())
}
