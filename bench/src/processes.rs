//! Child processes of the harness: the real `sentineld` (started by `sentinel-launcher`: own
//! config, unique prefix), the echo server, and the client processes; their start handshake,
//! CPU time and shutdown.

use std::io::{BufRead, BufReader, Lines, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use sentinel_launcher::{Daemon, DaemonConfig, Launch, Wake};

use crate::echo::WakeMode;

/// A service prefix no other run (or parallel test) uses.
pub fn unique_prefix(name: &str) -> String {
    sentinel_launcher::unique_prefix("sentinel-bench", name)
}

/// A child that is asked to stop with SIGTERM (SIGKILL after 10 s) when dropped.
pub struct Managed {
    /// The process.
    pub child: Child,
    /// What it is, for messages.
    pub what: String,
}

impl Managed {
    /// Its pid.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Fails if it already exited.
    pub fn ensure_running(&mut self) -> Result<()> {
        if let Some(status) = self.child.try_wait()? {
            bail!("{} exited early ({status})", self.what);
        }
        Ok(())
    }

    /// SIGTERM, then waits for the exit.
    pub fn stop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            // SAFETY: kill(2) on our own child's pid.
            unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
            let deadline = Instant::now() + Duration::from_secs(10);
            while Instant::now() < deadline {
                if let Ok(Some(_)) = self.child.try_wait() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            let _ = self.child.kill();
        }
        let _ = self.child.wait();
    }
}

impl Drop for Managed {
    fn drop(&mut self) {
        self.stop();
    }
}

/// The sentineld configuration of a benchmark daemon: the shipped defaults except the prefix,
/// the wake-up mode, no calibration folder (scores are computed, no alarm is raised: the
/// compute is the same), no recording, and the VLM monitor only when `vlm_config` is given.
pub fn daemon_config(prefix: &str, wake: WakeMode, vlm_config: Option<&Path>) -> DaemonConfig {
    let mut config = DaemonConfig::new(prefix);
    config.service.wake = Some(match wake {
        WakeMode::Event => Wake::Event,
        WakeMode::BusyPoll => Wake::BusyPoll,
    });
    config.service.max_clients = Some(128);
    config.service.max_episodes = Some(512);
    config.tasks.dir = Some(PathBuf::new());
    config.tasks.calibration_dir = Some(PathBuf::new());
    config.recording.dir = Some(PathBuf::new());
    config.log.filter = Some("warn".into());
    config.vlm.config = Some(vlm_config.map_or_else(PathBuf::new, Path::to_path_buf));
    config
}

/// Starts `sentineld` with its own config file in `dir`; its log goes to `dir/sentineld.log`.
pub fn start_daemon(
    sentineld: &Path,
    dir: &Path,
    prefix: &str,
    wake: WakeMode,
    vlm_config: Option<&Path>,
) -> Result<Daemon> {
    Ok(Launch::new(daemon_config(prefix, wake, vlm_config), dir).binary(sentineld).spawn()?)
}

/// Fails if the daemon already exited.
pub fn ensure_running(daemon: &mut Daemon) -> Result<()> {
    if let Some(status) = daemon.child.try_wait()? {
        bail!("sentineld ({}) exited early ({status})", daemon.binary().display());
    }
    Ok(())
}

/// The daemon's log, for error messages.
pub fn daemon_log(dir: &Path) -> String {
    std::fs::read_to_string(dir.join(sentinel_launcher::LOG_FILE)).unwrap_or_default()
}

/// Starts this binary's echo server and waits for its `READY`.
pub fn start_echo(prefix: &str, wake: WakeMode, max_clients: usize) -> Result<Managed> {
    let exe = std::env::current_exe()?;
    let mut child = Command::new(exe)
        .args(["echo-server", "--prefix", prefix, "--wake", wake.config_value(), "--max-clients"])
        .arg(max_clients.to_string())
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .context("starting the echo server")?;
    let stdout = child.stdout.take().expect("piped");
    let mut managed = Managed { child, what: "echo server".into() };
    wait_ready(stdout, &mut managed)?;
    Ok(managed)
}

fn wait_ready(stdout: ChildStdout, process: &mut Managed) -> Result<()> {
    wait_line(&mut BufReader::new(stdout).lines(), process, "READY")
}

fn wait_line(lines: &mut Lines<BufReader<ChildStdout>>, process: &mut Managed, want: &str) -> Result<()> {
    for line in lines {
        if line?.trim() == want {
            return Ok(());
        }
    }
    process.ensure_running()?;
    bail!("{} closed its output before {want}", process.what)
}

/// A client process waiting for the start line.
pub struct ClientProcess {
    /// The process.
    pub process: Managed,
    stdin: Option<ChildStdin>,
    stdout: Option<Lines<BufReader<ChildStdout>>>,
}

impl ClientProcess {
    /// Starts `program args...` (a client: prints READY, then reads one line to start).
    pub fn spawn(program: &Path, args: &[&str], what: String) -> Result<ClientProcess> {
        let mut child = Command::new(program)
            .args(args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| format!("starting {what}"))?;
        let stdin = child.stdin.take();
        let stdout = child.stdout.take().map(|s| BufReader::new(s).lines());
        Ok(ClientProcess { process: Managed { child, what }, stdin, stdout })
    }

    /// Waits for READY (set up and warmed up).
    pub fn wait_ready(&mut self) -> Result<()> {
        let lines = self.stdout.as_mut().context("client output closed")?;
        wait_line(lines, &mut self.process, "READY")
    }

    /// Waits for DONE (measured part over, samples written).
    pub fn wait_done(&mut self) -> Result<()> {
        let lines = self.stdout.as_mut().context("client output closed")?;
        wait_line(lines, &mut self.process, "DONE")
    }

    /// Writes the start line.
    pub fn go(&mut self) -> Result<()> {
        let stdin = self.stdin.as_mut().context("client input closed")?;
        stdin.write_all(b"GO\n")?;
        stdin.flush()?;
        Ok(())
    }

    /// Waits for the exit; an error unless it succeeded.
    pub fn finish(&mut self, timeout: Duration) -> Result<()> {
        self.stdin = None;
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(status) = self.process.child.try_wait()? {
                if !status.success() {
                    bail!("{} failed ({status})", self.process.what);
                }
                return Ok(());
            }
            if Instant::now() >= deadline {
                bail!("{} did not finish within {timeout:?}", self.process.what);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

/// User + system CPU seconds of process `pid` so far (all its threads), from /proc.
pub fn cpu_seconds(pid: u32) -> Result<f64> {
    let path = PathBuf::from(format!("/proc/{pid}/stat"));
    let stat = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    // Fields after the parenthesised command name: state is field 3, utime 14, stime 15.
    let rest = stat.rsplit_once(')').map(|(_, r)| r).context("malformed /proc stat")?;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| -> Result<f64> {
        Ok(fields.get(i).context("short /proc stat")?.parse::<u64>().context("bad /proc stat field")? as f64)
    };
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    Ok((ticks(11)? + ticks(12)?) / hz)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn own_cpu_time_is_readable_and_grows() {
        let before = cpu_seconds(std::process::id()).unwrap();
        let start = Instant::now();
        let mut x = 0u64;
        while start.elapsed() < Duration::from_millis(60) {
            x = std::hint::black_box(x.wrapping_add(1));
        }
        assert!(cpu_seconds(std::process::id()).unwrap() >= before);
    }

    #[test]
    fn daemon_config_is_toml() {
        let text = daemon_config("a\"b", WakeMode::BusyPoll, None).to_toml().unwrap();
        let v: toml::Value = toml::from_str(&text).unwrap();
        assert_eq!(v["service"]["prefix"].as_str(), Some("a\"b"));
        assert_eq!(v["service"]["wake"].as_str(), Some("busy_poll"));
        assert_eq!(v["service"]["max_episodes"].as_integer(), Some(512));
        assert_eq!(v["tasks"]["calibration_dir"].as_str(), Some(""));
        assert_eq!(v["recording"]["dir"].as_str(), Some(""));
        assert_eq!(v["vlm"]["config"].as_str(), Some(""));
        let text = daemon_config("p", WakeMode::Event, Some(Path::new("/tmp/x \"y\".toml"))).to_toml().unwrap();
        let v: toml::Value = toml::from_str(&text).unwrap();
        assert_eq!(v["service"]["wake"].as_str(), Some("event"));
        assert_eq!(v["vlm"]["config"].as_str(), Some("/tmp/x \"y\".toml"));
    }
}
