//! systemd's service notifications (`sd_notify(3)`) without libsystemd: `READY=1` once every
//! service is up (`Type=notify`), `WATCHDOG=1` from the event loop (`WatchdogSec=`), so a hung
//! loop is killed and restarted, and `STOPPING=1` at shutdown. Without `$NOTIFY_SOCKET` (not
//! started by systemd) every call does nothing.

use std::os::unix::net::UnixDatagram;
use std::time::{Duration, Instant};

/// The daemon's connection to systemd's notification socket.
#[derive(Debug)]
pub struct SystemdNotifier {
    socket: Option<UnixDatagram>,
    /// Half the watchdog timeout (`$WATCHDOG_USEC`), when the watchdog is on for this process.
    ping_every: Option<Duration>,
    last_ping: Instant,
}

/// The socket `$NOTIFY_SOCKET` names (a path, or `@name` in the abstract namespace).
fn connect(target: &str) -> std::io::Result<UnixDatagram> {
    let socket = UnixDatagram::unbound()?;
    if let Some(name) = target.strip_prefix('@') {
        use std::os::linux::net::SocketAddrExt;
        let addr = std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes())?;
        socket.connect_addr(&addr)?;
    } else {
        socket.connect(target)?;
    }
    socket.set_nonblocking(true)?;
    Ok(socket)
}

/// The watchdog period systemd asks this process for (`$WATCHDOG_USEC`, when `$WATCHDOG_PID`
/// is unset or is this process).
fn watchdog_period(usec: Option<&str>, pid: Option<&str>) -> Option<Duration> {
    if pid.is_some_and(|p| p.trim().parse::<u32>().ok() != Some(std::process::id())) {
        return None;
    }
    let usec: u64 = usec?.trim().parse().ok().filter(|&u| u > 0)?;
    Some(Duration::from_micros(usec))
}

impl SystemdNotifier {
    /// Reads `$NOTIFY_SOCKET`, `$WATCHDOG_USEC` and `$WATCHDOG_PID`.
    pub fn from_env() -> SystemdNotifier {
        let socket = std::env::var("NOTIFY_SOCKET").ok().filter(|s| !s.is_empty()).and_then(|target| {
            connect(&target)
                .map_err(|e| tracing::warn!(socket = target, error = %e, "cannot reach systemd's notification socket"))
                .ok()
        });
        let usec = std::env::var("WATCHDOG_USEC").ok();
        let pid = std::env::var("WATCHDOG_PID").ok();
        let ping_every = socket.as_ref().and(watchdog_period(usec.as_deref(), pid.as_deref())).map(|p| p / 2);
        if let Some(every) = ping_every {
            tracing::info!(ping_every_ms = every.as_millis() as u64, "systemd watchdog on");
        }
        SystemdNotifier { socket, ping_every, last_ping: Instant::now() }
    }

    /// Whether systemd listens.
    pub fn enabled(&self) -> bool {
        self.socket.is_some()
    }

    fn send(&self, message: &str) {
        if let Some(socket) = &self.socket
            && let Err(e) = socket.send(message.as_bytes())
        {
            tracing::debug!(error = %e, message, "systemd notification not sent");
        }
    }

    /// `READY=1`: the services are up and clients can connect.
    pub fn ready(&mut self, status: &str) {
        self.send(&format!("READY=1\nSTATUS={status}\n"));
        self.last_ping = Instant::now();
    }

    /// `WATCHDOG=1` when half the watchdog period has passed since the last one. Called from
    /// the event loop's housekeeping tick: if the loop hangs, the pings stop and systemd
    /// restarts the daemon.
    pub fn watchdog(&mut self) {
        if let Some(every) = self.ping_every
            && self.last_ping.elapsed() >= every
        {
            self.send("WATCHDOG=1");
            self.last_ping = Instant::now();
        }
    }

    /// `STOPPING=1`: shutdown has begun.
    pub fn stopping(&self) {
        self.send("STOPPING=1\nSTATUS=finalising open episodes\n");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn watchdog_period_only_for_this_process() {
        let me = std::process::id().to_string();
        assert_eq!(watchdog_period(Some("2000000"), None), Some(Duration::from_secs(2)));
        assert_eq!(watchdog_period(Some("2000000"), Some(&me)), Some(Duration::from_secs(2)));
        assert_eq!(watchdog_period(Some("2000000"), Some("1")), None);
        assert_eq!(watchdog_period(Some("0"), None), None);
        assert_eq!(watchdog_period(None, None), None);
        assert_eq!(watchdog_period(Some("soon"), None), None);
    }

    #[test]
    fn ready_watchdog_and_stopping_reach_the_socket() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify");
        let listener = UnixDatagram::bind(&path).unwrap();
        let mut n = SystemdNotifier {
            socket: Some(connect(path.to_str().unwrap()).unwrap()),
            ping_every: Some(Duration::ZERO),
            last_ping: Instant::now(),
        };
        let mut buf = [0u8; 256];
        n.ready("serving");
        let len = listener.recv(&mut buf).unwrap();
        assert_eq!(std::str::from_utf8(&buf[..len]).unwrap(), "READY=1\nSTATUS=serving\n");
        n.watchdog();
        let len = listener.recv(&mut buf).unwrap();
        assert_eq!(&buf[..len], b"WATCHDOG=1");
        n.stopping();
        let len = listener.recv(&mut buf).unwrap();
        assert!(buf[..len].starts_with(b"STOPPING=1\n"));
    }
}
