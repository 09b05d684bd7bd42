//! File descriptors: every client costs the daemon a few (the shared-memory segments and event
//! sockets of its ports, mapped or connected by the daemon's ports), so `service.max_clients`
//! is only real if `RLIMIT_NOFILE` allows it; so is `max_episodes` when episodes are recorded
//! (each streams its arrays to open files). At start the daemon raises its soft limit to the
//! hard one and lowers `max_clients` (and, recording, `max_episodes`) to what the limit allows
//! (logged as an error), so a client past capacity gets a clear refusal (`CAPACITY`) instead of
//! no answer.

use std::io;

/// File descriptors the daemon holds per connected client, with a margin: measured 18 for a
/// client using every port (15 before it asks for VLM answers): the connections and request
/// data segments of its ports, the daemon's notifier on its wake-up service
/// (`daemon/tests/fds.rs` prints the figure); rounded up for a request buffer that grew (a new
/// segment while the old one is still mapped).
pub const FDS_PER_CLIENT: u64 = 20;
/// File descriptors the recorder holds per episode being recorded (the streamed arrays:
/// actions, executed chunks, scalars, frames and their steps).
pub const FDS_PER_RECORDED_EPISODE: u64 = 5;
/// File descriptors the daemon needs with no client: its own services and ports, the WaitSet,
/// the recorder, the VLM worker, the liveness watcher's listing and its reserve, plus headroom
/// for recordings being finished and calibration reloads.
pub const FDS_BASE: u64 = 96;
/// Clients iceoryx2's services admit beyond `max_clients` (`ports.rs`: their HELLO gets the
/// `CAPACITY` refusal, which needs their connections to work).
pub const EXTRA_CONNECTIONS: u64 = 8;
/// Where the soft limit is raised to when the hard limit is unlimited.
const UNLIMITED_TARGET: u64 = 1 << 20;

/// The `RLIMIT_NOFILE` limits around [`raise_nofile`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NofileLimit {
    /// The soft limit found at start.
    pub before: u64,
    /// The soft limit now.
    pub soft: u64,
    /// The hard limit.
    pub hard: u64,
}

// `rlim_t` is u64 on 64-bit Linux, narrower elsewhere.
#[allow(clippy::unnecessary_cast)]
fn as_u64(v: libc::rlim_t) -> u64 {
    if v == libc::RLIM_INFINITY { u64::MAX } else { v as u64 }
}

/// Raises the soft `RLIMIT_NOFILE` to the hard limit (to 2^20, or the kernel's `nr_open`, when
/// the hard limit is unlimited). A refused raise keeps the old limit.
#[allow(clippy::unnecessary_cast)]
pub fn raise_nofile() -> io::Result<NofileLimit> {
    let mut r = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit writes into the struct we pass.
    if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut r) } != 0 {
        return Err(io::Error::last_os_error());
    }
    let before = as_u64(r.rlim_cur);
    let hard = as_u64(r.rlim_max);
    let target = if hard == u64::MAX {
        std::fs::read_to_string("/proc/sys/fs/nr_open")
            .ok()
            .and_then(|s| s.trim().parse::<u64>().ok())
            .unwrap_or(UNLIMITED_TARGET)
            .min(UNLIMITED_TARGET)
    } else {
        hard
    };
    if target <= before {
        return Ok(NofileLimit { before, soft: before, hard });
    }
    let raised = libc::rlimit { rlim_cur: target as libc::rlim_t, rlim_max: r.rlim_max };
    // SAFETY: setrlimit reads the struct we pass.
    if unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &raised) } != 0 {
        tracing::warn!(error = %io::Error::last_os_error(), before, target, "cannot raise RLIMIT_NOFILE");
        return Ok(NofileLimit { before, soft: before, hard });
    }
    Ok(NofileLimit { before, soft: target, hard })
}

/// File descriptors the daemon needs for `max_clients` clients and `recorded_episodes`
/// episodes being recorded at once.
pub fn fds_needed(max_clients: usize, recorded_episodes: usize) -> u64 {
    FDS_BASE
        + FDS_PER_CLIENT * (max_clients as u64 + EXTRA_CONNECTIONS)
        + FDS_PER_RECORDED_EPISODE * recorded_episodes as u64
}

/// What a soft limit of file descriptors allows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Capacity {
    /// Clients (`service.max_clients`), 0 when not even one fits.
    pub clients: usize,
    /// Open episodes (`service.max_episodes`).
    pub episodes: usize,
}

/// The capacity `soft` file descriptors allow for the wanted `max_clients` and `max_episodes`
/// (never more than wanted). With `recording`, every open episode may hold
/// [`FDS_PER_RECORDED_EPISODE`] files: when they would take more than half of what the clients
/// and episodes share, the episodes are lowered to that half first.
pub fn fit(soft: u64, max_clients: usize, max_episodes: usize, recording: bool) -> Capacity {
    let available = soft.saturating_sub(FDS_BASE);
    let per_episode = if recording { FDS_PER_RECORDED_EPISODE } else { 0 };
    let mut episodes = max_episodes;
    if per_episode > 0 && per_episode * episodes as u64 > available / 2 && fds_needed(max_clients, episodes) > soft {
        episodes = ((available / 2) / per_episode).max(1) as usize;
    }
    let left = available.saturating_sub(per_episode * episodes as u64);
    let clients = (left / FDS_PER_CLIENT).saturating_sub(EXTRA_CONNECTIONS).min(max_clients as u64) as usize;
    Capacity { clients, episodes }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn capacity_follows_the_limit() {
        let clients = |soft| fit(soft, 4096, 256, false).clients;
        assert_eq!(clients(0), 0);
        assert_eq!(clients(FDS_BASE + FDS_PER_CLIENT * EXTRA_CONNECTIONS), 0);
        assert_eq!(clients(FDS_BASE + FDS_PER_CLIENT * (EXTRA_CONNECTIONS + 1)), 1);
        for n in [1, 60, 128, 4096] {
            assert_eq!(clients(fds_needed(n, 0)), n);
            assert!(clients(fds_needed(n, 0) - 1) < n);
        }
        // Never more than wanted; the default 128 clients need more than a soft limit of 1024.
        assert_eq!(fit(1 << 20, 128, 256, true), Capacity { clients: 128, episodes: 256 });
        assert!(fit(1024, 128, 256, false).clients < 128 && fit(65536, 128, 256, true).clients == 128);
        // Recording: episodes give way first, down to half of what is available.
        let low = fit(1024, 128, 256, true);
        assert!(low.episodes < 256 && low.clients >= 1, "{low:?}");
        assert!(fds_needed(low.clients, low.episodes) <= 1024, "{low:?}");
        assert_eq!(fit(fds_needed(128, 256), 128, 256, true), Capacity { clients: 128, episodes: 256 });
    }

    #[test]
    fn raise_never_lowers() {
        let limit = raise_nofile().unwrap();
        assert!(limit.soft >= limit.before);
        assert!(limit.soft <= limit.hard);
    }
}
