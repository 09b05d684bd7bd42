//! `sentineld [--config FILE]`: the Sentinel failure-monitor daemon.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use sentineld::config::{DEFAULT_CONFIG, DaemonConfig};
use sentineld::fds;
use sentineld::server::{SignalFlags, StartError, run};

/// Sentinel's daemon: runtime failure monitoring of generative robot policies.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Configuration file (TOML); keys it leaves out keep the built-in default.
    #[arg(long, short)]
    config: Option<PathBuf>,
    /// Override `service.prefix` (the iceoryx2 service-name prefix).
    #[arg(long)]
    prefix: Option<String>,
    /// Print the built-in default configuration and exit.
    #[arg(long)]
    print_default_config: bool,
}

/// Exit status of a configuration error (a bad file, key or value): nothing was started.
const EXIT_CONFIG: u8 = 2;

/// Errors end the daemon with one line on stderr (the cause chain joined by `: `, never a
/// backtrace, whatever `RUST_BACKTRACE` says): exit status 2 for a configuration error, 1 for
/// anything else.
fn main() -> ExitCode {
    let args = Args::parse();
    if args.print_default_config {
        print!("{DEFAULT_CONFIG}");
        return ExitCode::SUCCESS;
    }
    let config = match load_config(&args) {
        Ok(config) => config,
        Err(e) => {
            // The message names the file (or `--prefix`) and the key.
            eprintln!("sentineld: {e}");
            return ExitCode::from(EXIT_CONFIG);
        }
    };
    match serve(config) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sentineld: {e:#}");
            if is_config_error(&e) { ExitCode::from(EXIT_CONFIG) } else { ExitCode::FAILURE }
        }
    }
}

/// Whether a start-up failure is a configuration file's fault: the VLM monitor's file, read
/// when the daemon starts the monitor.
fn is_config_error(e: &anyhow::Error) -> bool {
    matches!(e.downcast_ref::<StartError>(), Some(StartError::Vlm(v)) if v.is_config_file())
}

/// The configuration `--config` (or the built-in default) and `--prefix` give.
fn load_config(args: &Args) -> Result<DaemonConfig, sentinel_core::config_file::ConfigFileError> {
    let mut config = match &args.config {
        Some(path) => DaemonConfig::load(path)?,
        None => DaemonConfig::default(),
    };
    if let Some(prefix) = &args.prefix {
        let text = format!("[service]\nprefix = {}", toml::Value::String(prefix.clone()));
        let overlay = DaemonConfig::parse(&text, "--prefix")?;
        config.service.prefix = overlay.service.prefix;
    }
    Ok(config)
}

/// Sets up logging, the umask and the file-descriptor budget, then runs the daemon.
fn serve(mut config: DaemonConfig) -> anyhow::Result<()> {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .or_else(|_| tracing_subscriber::EnvFilter::try_new(&config.log.filter))
        .context("log filter")?;
    // Colour codes only for a terminal: a log file or journald gets plain text.
    let ansi = std::io::stderr().is_terminal();
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(ansi).init();
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    warn_about_missing_folders(&config);
    // Nothing the daemon creates (iceoryx2's files and sockets before it sets their final
    // modes, recordings) is ever writable by group or others, nor readable by others.
    // SAFETY: umask has no preconditions and cannot fail.
    unsafe { libc::umask(0o027) };
    // Before any thread starts: Linux niceness is per thread, and threads inherit it.
    apply_nice(config.service.nice);
    fit_clients_to_file_descriptors(&mut config)?;
    let signals = SignalFlags::install().context("installing signal handlers")?;
    run(config, signals)?;
    Ok(())
}

/// Gives the daemon the niceness `service.nice` asks for (see its doc): logs once, at start,
/// what it got when it may not go that low.
fn apply_nice(wanted: i32) {
    // getpriority can return -1 as a value: errno tells the failure apart.
    // SAFETY: errno is thread-local; getpriority has no memory preconditions.
    let before = unsafe {
        *libc::__errno_location() = 0;
        libc::getpriority(libc::PRIO_PROCESS, 0)
    };
    if before == wanted {
        return;
    }
    // SAFETY: setpriority on the calling thread (who = 0) has no memory preconditions.
    let set = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, wanted) };
    if set == 0 {
        tracing::info!(nice = wanted, before, "scheduling niceness set (service.nice)");
    } else {
        let error = std::io::Error::last_os_error();
        tracing::warn!(
            nice = wanted,
            running_at = before,
            %error,
            "service.nice not applied: lowering the niceness needs CAP_SYS_NICE or RLIMIT_NICE (systemd: Nice= in \
             the unit; shell: ulimit -e / setcap cap_sys_nice); the daemon runs at its current niceness"
        );
    }
}

/// Warns when a configured `tasks.dir` names no folder (its tasks then fall back to the
/// built-in presets, silently otherwise), and tells where a missing `tasks.calibration_dir` is
/// looked for. The default `tasks.dir` is empty: the presets are embedded, nothing to warn about.
fn warn_about_missing_folders(config: &DaemonConfig) {
    let cwd = std::env::current_dir().map(|d| d.display().to_string()).unwrap_or_default();
    let tasks = &config.tasks.dir;
    if !tasks.as_os_str().is_empty() && !tasks.is_dir() {
        // A path from a --config file is already joined onto the file's folder.
        let presets = sentinel_core::task::PRESETS.map(|p| p.0).join(", ");
        tracing::warn!(
            tasks_dir = %tasks.display(),
            "tasks.dir does not exist: tasks use the built-in presets ({presets}) or the STAC defaults"
        );
    }
    let calibrations = &config.tasks.calibration_dir;
    if !calibrations.as_os_str().is_empty() && !calibrations.is_dir() {
        tracing::info!(
            calibration_dir = %calibrations.display(),
            working_dir = %cwd,
            "tasks.calibration_dir does not exist (yet): no task is calibrated until calibration files appear there"
        );
    }
}

/// Raises the soft `RLIMIT_NOFILE` to the hard limit, then lowers `service.max_clients` (and,
/// when recording, `service.max_episodes`) to what the limit allows, loudly, so clients past
/// capacity are refused, not left unanswered.
fn fit_clients_to_file_descriptors(config: &mut DaemonConfig) -> anyhow::Result<()> {
    let limit = fds::raise_nofile().context("reading RLIMIT_NOFILE")?;
    let s = &config.service;
    let (clients, episodes) = (s.max_clients, s.max_episodes);
    let recording = !config.recording.dir.as_os_str().is_empty();
    let needed = fds::fds_needed(clients, if recording { episodes } else { 0 });
    let fits = fds::fit(limit.soft, clients, episodes, recording);
    if fits.clients == 0 {
        anyhow::bail!(
            "RLIMIT_NOFILE is {} (hard {}): not enough file descriptors for one client (service.max_clients = \
             {clients} needs about {needed}); raise LimitNOFILE= (systemd) or `ulimit -n`",
            limit.soft,
            limit.hard,
        );
    }
    if fits.clients < clients || fits.episodes < episodes {
        tracing::error!(
            max_clients = clients,
            max_episodes = episodes,
            serving_clients = fits.clients,
            serving_episodes = fits.episodes,
            nofile_soft = limit.soft,
            nofile_hard = limit.hard,
            needed,
            "RLIMIT_NOFILE too low for service.max_clients: clients past {} are refused (capacity); raise \
             LimitNOFILE= (systemd) or `ulimit -n`",
            fits.clients
        );
        config.service.max_clients = fits.clients;
        config.service.max_episodes = fits.episodes;
    } else {
        tracing::debug!(nofile_before = limit.before, nofile_soft = limit.soft, needed, "file descriptors");
    }
    Ok(())
}
