//! Test support: a private `sentineld` child process for the daemon's integration tests, the
//! latency benchmark and the simulated demo.
//!
//! - [`unique_prefix`]: a service-name prefix no other test, run or process uses;
//! - [`DaemonConfig`]: the `sentineld.toml` the launcher writes, a typed overlay of the daemon's
//!   configuration (keys left `None` are not written, so the daemon's defaults hold), serialised
//!   with serde + toml, plus [`DaemonConfig::extra`] for whatever a caller sets beyond it. It
//!   names only the keys launchers set, rather than reusing sentineld's own config types, so
//!   that nothing here links the daemon;
//! - [`find_sentineld`]: the binary, from an explicit path, `$SENTINELD_BIN`, or beside the
//!   running executable (and one folder up: test executables live in `target/<profile>/deps`);
//! - [`viewer::ViewerPython`]: the Python that runs the Rerun viewer, found and probed once
//!   for `sentinel view` and the demo's `.rrd` files;
//! - [`Launch`]: writes the config into a folder, spawns the daemon with its log in that
//!   folder, and optionally waits until it serves; the [`Daemon`] it gives is stopped on drop
//!   (SIGTERM, then SIGKILL after 10 s), so the daemon removes its shared memory itself.
//!
//! A crate of its own rather than a module of `sentinel-client`: the client library that
//! policies link stays free of process management, and nothing here links the daemon's code
//! (the tests start the real binary).

pub mod viewer;

use std::io::Read;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use serde::Serialize;

/// The environment variable naming the `sentineld` binary to start.
pub const BINARY_ENV: &str = "SENTINELD_BIN";

/// The name of the config file [`Launch`] writes into its folder.
pub const CONFIG_FILE: &str = "sentineld.toml";

/// The default name of the daemon's log (its stderr) in the folder.
pub const LOG_FILE: &str = "sentineld.log";

/// How long [`Daemon::stop`] waits after SIGTERM before it kills the daemon.
pub const STOP_GRACE: Duration = Duration::from_secs(10);

/// Why a daemon could not be started.
#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    /// No `sentineld` binary where the launcher looked.
    #[error(
        "no sentineld binary found (looked at {}); build it (`cargo build -p sentineld`, or with --release for a \
         release executable) or name one with ${BINARY_ENV}",
        list(searched)
    )]
    NotFound {
        /// The paths tried, in order.
        searched: Vec<PathBuf>,
    },
    /// The binary named explicitly (argument or `$SENTINELD_BIN`) is not a file.
    #[error("{origin} names {}, which is not a file; build sentineld (`cargo build -p sentineld`)", path.display())]
    Missing {
        /// Where the name came from.
        origin: &'static str,
        /// The path.
        path: PathBuf,
    },
    /// A file of the daemon's folder could not be written.
    #[error("writing {}: {cause}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// The cause.
        cause: std::io::Error,
    },
    /// The configuration does not serialise to TOML, or `extra` text is not TOML.
    #[error("daemon configuration: {0}")]
    Toml(String),
    /// The process could not be spawned.
    #[error("starting {}: {cause}", binary.display())]
    Spawn {
        /// The binary.
        binary: PathBuf,
        /// The cause.
        cause: std::io::Error,
    },
    /// The daemon exited before it served.
    #[error("sentineld ({}) exited before serving ({status}); its log:\n{log}", binary.display())]
    Exited {
        /// The binary.
        binary: PathBuf,
        /// Its exit status.
        status: ExitStatus,
        /// Its log.
        log: String,
    },
    /// The daemon did not serve within the timeout.
    #[error("sentineld ({}) did not serve prefix {prefix:?} within {timeout:?} ({last}); its log:\n{log}", binary.display())]
    NotServing {
        /// The binary.
        binary: PathBuf,
        /// Its prefix.
        prefix: String,
        /// The wait.
        timeout: Duration,
        /// The client's last error.
        last: String,
        /// Its log.
        log: String,
    },
}

fn list(paths: &[PathBuf]) -> String {
    paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
}

static COUNTER: AtomicUsize = AtomicUsize::new(0);

/// A service prefix `<namespace>/<name>-<pid>-<n>-<nanos>` no other caller uses: the process
/// id and a per-process counter tell apart the processes and daemons of one run, the clock's
/// nanoseconds tell apart runs that reuse a pid.
pub fn unique_prefix(namespace: &str, name: &str) -> String {
    let nanos = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0) % 1_000_000_000;
    format!("{namespace}/{name}-{}-{}-{nanos}", std::process::id(), next_count())
}

/// A number no earlier call of this process returned (for prefixes and log file names).
pub fn next_count() -> usize {
    COUNTER.fetch_add(1, Ordering::Relaxed)
}

/// The `sentineld` binary: `explicit` when given, else `$SENTINELD_BIN` when set, else the
/// first `sentineld` file beside the running executable or in its parent folder (test and
/// example executables live in `target/<profile>/deps`, the daemon in `target/<profile>`).
pub fn find_sentineld(explicit: Option<&Path>) -> Result<PathBuf, LaunchError> {
    let named = |origin: &'static str, path: PathBuf| {
        if path.is_file() { Ok(path) } else { Err(LaunchError::Missing { origin, path }) }
    };
    if let Some(path) = explicit {
        return named("the explicit path", path.to_path_buf());
    }
    if let Some(path) = std::env::var_os(BINARY_ENV).filter(|v| !v.is_empty()) {
        return named("$SENTINELD_BIN", PathBuf::from(path));
    }
    let searched = beside_executable();
    searched.iter().find(|p| p.is_file()).cloned().ok_or(LaunchError::NotFound { searched })
}

fn beside_executable() -> Vec<PathBuf> {
    let Ok(exe) = std::env::current_exe() else { return Vec::new() };
    exe.ancestors().skip(1).take(2).map(|d| d.join("sentineld")).collect()
}

/// How the daemon waits for requests (`service.wake`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Wake {
    /// WaitSet, woken by client notifications.
    Event,
    /// Spin over the ports.
    BusyPoll,
}

/// `[service]` of [`DaemonConfig`].
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Service {
    /// Service-name prefix (see [`unique_prefix`]).
    pub prefix: String,
    /// Wake-up mode.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub wake: Option<Wake>,
    /// Most clients.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_clients: Option<usize>,
    /// Most open episodes.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_episodes: Option<usize>,
    /// Housekeeping tick, ms.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tick_ms: Option<u64>,
    /// Liveness watcher period, ms.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub liveness_ms: Option<u64>,
    /// Folder of the iceoryx2 files and the daemon's lock (absolute).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub runtime_dir: Option<PathBuf>,
}

/// `[tasks]` of [`DaemonConfig`]; an empty path means none (as in `sentineld.toml`).
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Tasks {
    /// Task settings folder.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dir: Option<PathBuf>,
    /// Calibration folder.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub calibration_dir: Option<PathBuf>,
    /// Seconds between calibration folder scans.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reload_poll_s: Option<f64>,
}

/// `[recording]` of [`DaemonConfig`].
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Recording {
    /// Recording folder ("" none).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dir: Option<PathBuf>,
    /// Tasks recorded (`"*"`: all).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tasks: Option<Vec<String>>,
    /// Record frames too.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub frames: Option<bool>,
}

/// `[vlm]` of [`DaemonConfig`].
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Vlm {
    /// The VLM monitor's configuration file ("" none).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub config: Option<PathBuf>,
    /// Seconds the recorder waits after END for a VLM query still in flight.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub answer_wait_s: Option<f64>,
}

/// `[log]` of [`DaemonConfig`].
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Log {
    /// tracing env filter.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub filter: Option<String>,
}

/// The `sentineld.toml` a launcher writes: the keys the launchers set, each `None` leaving the
/// daemon's built-in default, and [`DaemonConfig::extra`] merged over them. sentineld checks
/// the file at start-up (unknown keys and bad values are refused, naming the key); relative
/// paths in it are relative to the file's folder.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct DaemonConfig {
    /// `[service]`.
    pub service: Service,
    /// `[tasks]`.
    pub tasks: Tasks,
    /// `[recording]`.
    pub recording: Recording,
    /// `[vlm]`.
    pub vlm: Vlm,
    /// `[log]`.
    pub log: Log,
    /// Further keys, by section (`extra["limits"]["max_batch"]`), merged over the typed ones:
    /// tables key by key, other values replace.
    #[serde(skip)]
    pub extra: toml::Table,
}

impl DaemonConfig {
    /// A configuration serving `prefix`, every other key at the daemon's default.
    pub fn new(prefix: impl Into<String>) -> DaemonConfig {
        DaemonConfig { service: Service { prefix: prefix.into(), ..Service::default() }, ..DaemonConfig::default() }
    }

    /// Merges the TOML document `text` into [`DaemonConfig::extra`].
    pub fn merge_toml(&mut self, text: &str) -> Result<(), LaunchError> {
        let table: toml::Table = text.parse().map_err(|e: toml::de::Error| LaunchError::Toml(e.to_string()))?;
        merge(&mut self.extra, table);
        Ok(())
    }

    /// The file's text.
    pub fn to_toml(&self) -> Result<String, LaunchError> {
        let mut table = toml::Table::try_from(self).map_err(|e| LaunchError::Toml(e.to_string()))?;
        merge(&mut table, self.extra.clone());
        toml::to_string(&table).map_err(|e| LaunchError::Toml(e.to_string()))
    }
}

/// `over` into `base`: tables merged key by key (recursively), other values replaced.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (key, value) in over {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}

/// A caller's adjustment of the daemon's command (see [`Launch::configure`]).
type Configure = Box<dyn FnOnce(&mut Command)>;

/// How to start a daemon: [`Launch::new`], the optional settings, then [`Launch::spawn`] or
/// [`Launch::start`].
pub struct Launch {
    config: DaemonConfig,
    dir: PathBuf,
    binary: Option<PathBuf>,
    log_file: String,
    exit_with_parent: bool,
    configure: Option<Configure>,
}

impl std::fmt::Debug for Launch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Launch")
            .field("config", &self.config)
            .field("dir", &self.dir)
            .field("binary", &self.binary)
            .field("log_file", &self.log_file)
            .field("exit_with_parent", &self.exit_with_parent)
            .field("configure", &self.configure.is_some())
            .finish()
    }
}

impl Launch {
    /// A daemon running `config`, its config file ([`CONFIG_FILE`]) and log ([`LOG_FILE`]) in
    /// the folder `dir` (which must exist and outlive the daemon).
    pub fn new(config: DaemonConfig, dir: impl Into<PathBuf>) -> Launch {
        Launch {
            config,
            dir: dir.into(),
            binary: None,
            log_file: LOG_FILE.into(),
            exit_with_parent: false,
            configure: None,
        }
    }

    /// Lets `f` adjust the command before it is spawned (environment, resource limits in a
    /// `pre_exec`), after the launcher set its arguments and output.
    pub fn configure(mut self, f: impl FnOnce(&mut Command) + 'static) -> Launch {
        self.configure = Some(Box::new(f));
        self
    }

    /// Starts this binary (else [`find_sentineld`]'s search).
    pub fn binary(mut self, binary: impl Into<PathBuf>) -> Launch {
        self.binary = Some(binary.into());
        self
    }

    /// Names the log file in the folder (e.g. one per restart).
    pub fn log_file(mut self, name: impl Into<String>) -> Launch {
        self.log_file = name.into();
        self
    }

    /// Whether the daemon gets SIGTERM when the thread that spawned it ends (`PR_SET_PDEATHSIG`):
    /// a program killed by a signal then leaves no daemon behind. Off by default: the signal
    /// follows the spawning *thread*, so spawn from one that lives as long as the daemon should.
    pub fn exit_with_parent(mut self, on: bool) -> Launch {
        self.exit_with_parent = on;
        self
    }

    /// Writes the config file and starts the daemon, without waiting for it to serve.
    pub fn spawn(self) -> Result<Daemon, LaunchError> {
        let binary = find_sentineld(self.binary.as_deref())?;
        let config_path = self.dir.join(CONFIG_FILE);
        let write_err = |path: &Path| {
            let path = path.to_path_buf();
            move |cause| LaunchError::Write { path, cause }
        };
        std::fs::write(&config_path, self.config.to_toml()?).map_err(write_err(&config_path))?;
        let log_path = self.dir.join(&self.log_file);
        let log = std::fs::File::create(&log_path).map_err(write_err(&log_path))?;
        let mut cmd = Command::new(&binary);
        cmd.arg("--config").arg(&config_path).stdin(Stdio::null()).stdout(Stdio::null()).stderr(log);
        if self.exit_with_parent {
            // SAFETY: prctl is async-signal-safe and touches no memory of the parent.
            unsafe {
                cmd.pre_exec(|| {
                    if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                        return Err(std::io::Error::last_os_error());
                    }
                    Ok(())
                });
            }
        }
        if let Some(configure) = self.configure {
            configure(&mut cmd);
        }
        let child = cmd.spawn().map_err(|cause| LaunchError::Spawn { binary: binary.clone(), cause })?;
        Ok(Daemon { child, prefix: self.config.service.prefix.clone(), binary, config_path, log_path })
    }

    /// [`Launch::spawn`], then [`Daemon::wait_serving`] up to `timeout`.
    pub fn start(self, timeout: Duration) -> Result<Daemon, LaunchError> {
        let mut daemon = self.spawn()?;
        daemon.wait_serving(timeout)?;
        Ok(daemon)
    }
}

/// A running `sentineld`, stopped on drop ([`Daemon::stop`]).
#[derive(Debug)]
pub struct Daemon {
    /// The process (tests signal it and wait on it directly).
    pub child: Child,
    /// Its service prefix.
    pub prefix: String,
    binary: PathBuf,
    config_path: PathBuf,
    log_path: PathBuf,
}

impl Daemon {
    /// Waits until the daemon serves its prefix (a client connects), failing early when it
    /// exits first.
    pub fn wait_serving(&mut self, timeout: Duration) -> Result<(), LaunchError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Ok(Some(status)) = self.child.try_wait() {
                return Err(LaunchError::Exited { binary: self.binary.clone(), status, log: self.log() });
            }
            let left = deadline.saturating_duration_since(Instant::now());
            let options = sentinel_client::ConnectOptions {
                timeout: left.min(Duration::from_millis(250)),
                ..sentinel_client::ConnectOptions::with_prefix(&self.prefix)
            };
            match sentinel_client::Monitor::connect(options) {
                Ok(_) => return Ok(()),
                Err(e) if left.is_zero() => {
                    return Err(LaunchError::NotServing {
                        binary: self.binary.clone(),
                        prefix: self.prefix.clone(),
                        timeout,
                        last: e.to_string(),
                        log: self.log(),
                    });
                }
                Err(_) => std::thread::sleep(Duration::from_millis(10)),
            }
        }
    }

    /// Its process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The binary it runs.
    pub fn binary(&self) -> &Path {
        &self.binary
    }

    /// Its config file.
    pub fn config_path(&self) -> &Path {
        &self.config_path
    }

    /// Its log file (stderr).
    pub fn log_path(&self) -> &Path {
        &self.log_path
    }

    /// Its log so far ("" when unreadable).
    pub fn log(&self) -> String {
        let mut text = String::new();
        if let Ok(mut file) = std::fs::File::open(&self.log_path) {
            let _ = file.read_to_string(&mut text);
        }
        text
    }

    /// Sends signal `sig` (a no-op once the process was reaped).
    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(self.child.id() as i32, sig) };
    }

    /// Whether it still runs.
    pub fn running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// SIGTERM, then waits for the exit; SIGKILL after [`STOP_GRACE`] (the exit status is then
    /// `None`, as it is when the process had already been reaped).
    pub fn stop(&mut self) -> Option<ExitStatus> {
        match self.child.try_wait() {
            Ok(None) => {}
            Ok(Some(status)) => return Some(status),
            Err(_) => return None,
        }
        self.signal(libc::SIGTERM);
        let deadline = Instant::now() + STOP_GRACE;
        while Instant::now() < deadline {
            if let Ok(Some(status)) = self.child.try_wait() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
        None
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        self.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prefixes_differ_within_a_process() {
        let a = unique_prefix("sentinel-test", "x");
        let b = unique_prefix("sentinel-test", "x");
        assert_ne!(a, b);
        assert!(a.starts_with("sentinel-test/x-"), "{a}");
    }

    #[test]
    fn unset_keys_are_left_out_and_extra_merges_over_typed_keys() {
        let mut config = DaemonConfig::new("p \"q\"");
        config.service.tick_ms = Some(20);
        config.tasks.dir = Some(PathBuf::new());
        config.log.filter = Some("warn".into());
        config.merge_toml("[service]\ntick_ms = 5\nmax_clients = 3\n[limits]\nmax_batch = 4\n").unwrap();
        let text = config.to_toml().unwrap();
        let v: toml::Table = text.parse().unwrap();
        assert_eq!(v["service"]["prefix"].as_str(), Some("p \"q\""));
        assert_eq!(v["service"]["tick_ms"].as_integer(), Some(5));
        assert_eq!(v["service"]["max_clients"].as_integer(), Some(3));
        assert!(v["service"].get("wake").is_none(), "{text}");
        assert_eq!(v["tasks"]["dir"].as_str(), Some(""));
        assert!(v["tasks"].get("calibration_dir").is_none(), "{text}");
        assert_eq!(v["limits"]["max_batch"].as_integer(), Some(4));
        assert_eq!(v["log"]["filter"].as_str(), Some("warn"));
    }

    #[test]
    fn extra_that_is_not_toml_is_an_error() {
        assert!(matches!(DaemonConfig::new("p").merge_toml("[service"), Err(LaunchError::Toml(_))));
    }

    #[test]
    fn an_explicit_binary_that_is_missing_is_named() {
        let err = find_sentineld(Some(Path::new("/nonexistent/sentineld"))).unwrap_err();
        assert!(err.to_string().contains("/nonexistent/sentineld"), "{err}");
        assert!(err.to_string().contains("cargo build -p sentineld"), "{err}");
    }

    #[test]
    fn a_binary_that_exits_at_once_is_reported_with_its_log() {
        let dir = tempfile::tempdir().unwrap();
        // `false` ignores its arguments and exits 1: what a daemon refusing its config does.
        let launch = Launch::new(DaemonConfig::new(unique_prefix("sentinel-test", "exits")), dir.path());
        let err = launch.binary("/bin/false").start(Duration::from_secs(10)).unwrap_err();
        assert!(matches!(err, LaunchError::Exited { .. }), "{err}");
        let written = std::fs::read_to_string(dir.path().join(CONFIG_FILE)).unwrap();
        assert!(written.contains("[service]"), "{written}");
    }
}
