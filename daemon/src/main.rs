//! `sentineld [--config FILE]`: the Sentinel failure-monitor daemon.

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use sentineld::config::{DEFAULT_CONFIG, DaemonConfig};
use sentineld::fds;
use sentineld::server::{SignalFlags, run};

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

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    if args.print_default_config {
        print!("{DEFAULT_CONFIG}");
        return Ok(());
    }
    let mut config = match &args.config {
        Some(path) => DaemonConfig::load(path).with_context(|| format!("loading {}", path.display()))?,
        None => DaemonConfig::builtin(),
    };
    if let Some(prefix) = args.prefix {
        let text = format!("[service]\nprefix = {}", toml::Value::String(prefix));
        let overlay = DaemonConfig::parse(&text, "--prefix")?;
        config.service.prefix = overlay.service.prefix;
    }
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .or_else(|_| tracing_subscriber::EnvFilter::try_new(&config.log.filter))
        .context("log filter")?;
    // Colour codes only for a terminal: a log file or journald gets plain text.
    let ansi = std::io::stderr().is_terminal();
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(ansi).init();
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    // Nothing the daemon creates (iceoryx2's files and sockets before it sets their final
    // modes, recordings) is ever writable by group or others, nor readable by others.
    // SAFETY: umask has no preconditions and cannot fail.
    unsafe { libc::umask(0o027) };
    fit_clients_to_file_descriptors(&mut config)?;
    let signals = SignalFlags::install().context("installing signal handlers")?;
    run(config, signals).context("sentineld")?;
    Ok(())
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
