//! File descriptors: what a client costs the daemon, and a daemon under a low `RLIMIT_NOFILE`
//! that refuses clients past its capacity (instead of leaving them unanswered) and still
//! notices killed clients.

mod common;

use std::os::unix::process::CommandExt;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use common::*;
use sentinel_client::{ClientError, ConnectOptions, EpisodeSpec, Monitor};
use sentinel_core::wire::ErrorCode;
use sentineld::fds::{FDS_PER_CLIENT, fit};

fn options(prefix: &str) -> ConnectOptions {
    ConnectOptions { timeout: Duration::from_secs(10), ..ConnectOptions::with_prefix(prefix) }
}

/// Raises this process's soft limit to its hard one (many clients live in this process);
/// false when even that is below `needed`.
fn raise_own_limit(needed: u64) -> bool {
    let limit = sentineld::fds::raise_nofile().unwrap();
    if limit.soft < needed {
        println!("skipped: this process may open only {} file descriptors, needs {needed}", limit.soft);
        return false;
    }
    true
}

/// Starts a daemon whose `RLIMIT_NOFILE` is `soft`/`hard` from the start.
fn start_limited(name: &str, soft: u64, hard: u64, extra: &str) -> DaemonProcess {
    // No recording, the default reload period: only descriptors are under test.
    let extra = format!("{extra}\n[tasks]\nreload_poll_s = 2.0\n[recording]\ndir = \"\"\n");
    DaemonProcess::start_with(name, &extra, move |command| {
        // SAFETY: setrlimit is async-signal-safe; nothing else runs between fork and exec.
        unsafe {
            command.pre_exec(move || {
                let r = libc::rlimit { rlim_cur: soft as libc::rlim_t, rlim_max: hard as libc::rlim_t };
                if libc::setrlimit(libc::RLIMIT_NOFILE, &r) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
    })
}

fn open_fds(pid: i32) -> usize {
    std::fs::read_dir(format!("/proc/{pid}/fd")).map(|d| d.count()).unwrap_or(0)
}

/// What the descriptors of `pid` point at, by kind (`/dev/shm`, `socket`, ...), counted.
fn fd_kinds(pid: i32) -> std::collections::BTreeMap<String, usize> {
    let mut kinds = std::collections::BTreeMap::new();
    for entry in std::fs::read_dir(format!("/proc/{pid}/fd")).into_iter().flatten().flatten() {
        let target = std::fs::read_link(entry.path()).map(|t| t.display().to_string()).unwrap_or_default();
        let kind = if let Some(name) = target.strip_prefix("/dev/shm/") {
            // iceoryx2 names end with the kind of segment (.connection, .data, .dynamic, ...).
            format!("/dev/shm *{}", name.rsplit('.').next().unwrap_or(""))
        } else if let Some((k, _)) = target.split_once(':') {
            k.to_owned()
        } else {
            target
        };
        *kinds.entry(kind).or_insert(0) += 1;
    }
    kinds
}

/// A client using every port: an episode, a few checks, a frame, a request for VLM answers.
fn busy_client(prefix: &str) -> (Monitor, sentinel_client::Episode) {
    let monitor = Monitor::connect(options(prefix)).expect("connects");
    let (b, h, k, a) = (8, 8, 4, 2);
    let mut episode = monitor.begin(EpisodeSpec::new("fds", h, k, b, a)).expect("begin");
    for q in 0..3 {
        let mut buffer = episode.loan(false).unwrap();
        buffer.batch_mut().copy_from_slice(&test_batch(7, q, b, h, a, None));
        episode.check(buffer).expect("check");
    }
    episode.frame(0, 4, 4, 3, &[7u8; 48]).expect("frame");
    // Opens the `<prefix>/vlm` client too (this daemon has no VLM monitor: an error answer).
    assert!(episode.vlm_answers().is_err());
    (monitor, episode)
}

fn is_capacity(e: &ClientError) -> bool {
    e.code() == Some(ErrorCode::Capacity)
}

/// Client mode of this binary: connects, begins an episode, prints READY, sleeps (killed).
#[test]
#[ignore = "run as a client process by the other tests"]
fn fds_client_process() {
    let Ok(prefix) = std::env::var("SENTINEL_FDS_CLIENT") else { return };
    let (_monitor, _episode) = busy_client(&prefix);
    println!("READY");
    std::thread::sleep(Duration::from_secs(120));
}

fn spawn_client(prefix: &str) -> Child {
    Command::new(std::env::current_exe().unwrap())
        .args(["--ignored", "--exact", "fds_client_process", "--nocapture", "--test-threads=1"])
        .env("SENTINEL_FDS_CLIENT", prefix)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("client process starts")
}

#[test]
fn file_descriptors_per_client_stay_within_the_budget() {
    // No recording: an episode being recorded holds files of its own (counted per episode).
    let daemon = start_limited("fds-per-client", 8192, 8192, "");
    let first = Monitor::connect(options(&daemon.prefix)).expect("connects");
    drop(first);
    std::thread::sleep(Duration::from_millis(300));
    let before = open_fds(daemon.pid());
    let kinds_before = fd_kinds(daemon.pid());
    let n = 8;
    let clients: Vec<_> = (0..n).map(|_| busy_client(&daemon.prefix)).collect();
    std::thread::sleep(Duration::from_millis(300));
    let after = open_fds(daemon.pid());
    for (kind, n_after) in fd_kinds(daemon.pid()) {
        let n_before = kinds_before.get(&kind).copied().unwrap_or(0);
        if n_after != n_before {
            println!("  {kind}: {n_before} -> {n_after}");
        }
    }
    let per_client = (after.saturating_sub(before)) as f64 / n as f64;
    println!(
        "sentineld file descriptors: {before} with no client, {after} with {n} clients: {per_client:.1} per client \
         (budget {FDS_PER_CLIENT})"
    );
    assert!(per_client <= FDS_PER_CLIENT as f64, "{per_client} fds per client exceed the budget {FDS_PER_CLIENT}");
    drop(clients);
}

#[test]
fn soft_limit_is_raised_to_the_hard_one_and_128_clients_are_served() {
    if !raise_own_limit(128 * 40 + 256) {
        return;
    }
    let daemon = start_limited("fds-raise", 1024, 4096, "max_clients = 128");
    let mut clients = Vec::new();
    for i in 0..128 {
        match Monitor::connect(options(&daemon.prefix)) {
            Ok(m) => clients.push(m),
            Err(e) => panic!("client {i} of 128 refused under soft 1024 / hard 4096: {e}\n{}", daemon.log()),
        }
    }
    let refused = Monitor::connect(options(&daemon.prefix)).err().expect("client 129 is refused");
    assert!(is_capacity(&refused), "{refused}");
    println!("128 clients served with RLIMIT_NOFILE 1024/4096 (raised to 4096); client 129: {refused}");
    assert!(!daemon.log().contains("RLIMIT_NOFILE too low"), "{}", daemon.log());
}

#[test]
fn a_low_limit_lowers_max_clients_refuses_the_rest_and_killed_clients_are_still_detected() {
    if !raise_own_limit(128 * 40 + 256) {
        return;
    }
    let daemon = start_limited("fds-low", 1024, 1024, "max_clients = 128");
    let capacity = fit(1024, 128, 256, false).clients;
    assert!((1..128).contains(&capacity));
    let mut clients = Vec::new();
    for i in 0..capacity - 1 {
        match Monitor::connect(options(&daemon.prefix)) {
            Ok(m) => clients.push(m),
            Err(e) => panic!("client {i} of {capacity} refused: {e}\n{}", daemon.log()),
        }
    }
    // The last slot goes to a client process, busy, then killed.
    let mut child = spawn_client(&daemon.prefix);
    {
        use std::io::BufRead;
        let stdout = child.stdout.take().unwrap();
        let ready = std::io::BufReader::new(stdout).lines().map_while(Result::ok).any(|l| l.contains("READY"));
        assert!(ready, "client process ended before READY\n{}", daemon.log());
    }
    let mut refusals = 0;
    for _ in 0..12 {
        match Monitor::connect(options(&daemon.prefix)) {
            Ok(_) => panic!("a client past capacity {capacity} was served\n{}", daemon.log()),
            Err(e) if is_capacity(&e) => refusals += 1,
            Err(e) => panic!("a client past capacity got {e} instead of a capacity refusal\n{}", daemon.log()),
        }
    }
    let log = daemon.log();
    assert!(log.contains("RLIMIT_NOFILE too low for service.max_clients"), "{log}");
    println!(
        "RLIMIT_NOFILE 1024/1024, max_clients 128: served {capacity}, then {refusals} of 12 refused with `capacity`"
    );

    child.kill().unwrap();
    child.wait().unwrap();
    wait_until(Duration::from_secs(10), "the killed client to be detected", || daemon.log().contains("client died"));
    let replacement = Monitor::connect(options(&daemon.prefix)).expect("the dead client's slot is free again");
    let log = daemon.log();
    assert!(!log.contains("cannot list iceoryx2 nodes"), "{log}");
    drop(replacement);
    drop(clients);
}
