//! `sentineld [--config FILE]`: the Sentinel failure-monitor daemon.

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use sentineld::config::{DEFAULT_CONFIG, DaemonConfig};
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
    let signals = SignalFlags::install().context("installing signal handlers")?;
    run(config, signals).context("sentineld")?;
    Ok(())
}
