//! systemd's `Type=notify` protocol, as systemd sees it: a datagram socket in
//! `$NOTIFY_SOCKET` receives `READY=1` once the daemon serves, `WATCHDOG=1` while its event
//! loop runs, and `STOPPING=1` at SIGTERM.

mod common;

use std::os::unix::net::UnixDatagram;
use std::time::{Duration, Instant};

use common::*;
use sentinel_client::{ConnectOptions, Monitor};

#[test]
fn ready_watchdog_and_stopping_reach_systemd() {
    let dir = tempfile::tempdir().unwrap();
    let socket_path = dir.path().join("notify");
    let socket = UnixDatagram::bind(&socket_path).unwrap();
    socket.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let notify = socket_path.clone();
    let mut daemon = DaemonProcess::start_with("sd-notify", "", move |command| {
        command.env("NOTIFY_SOCKET", &notify).env("WATCHDOG_USEC", "200000");
    });
    let prefix = daemon.prefix.clone();
    let mut buf = [0u8; 512];
    let mut next = || {
        let len = socket.recv(&mut buf).expect("a notification within 10 s");
        String::from_utf8_lossy(&buf[..len]).into_owned()
    };
    let ready = next();
    assert!(ready.starts_with("READY=1\n"), "{ready}");
    // READY means served: a client connects at once.
    let monitor = Monitor::connect(ConnectOptions {
        timeout: Duration::from_millis(500),
        ..ConnectOptions::with_prefix(&prefix)
    })
    .expect("connects right after READY=1");
    drop(monitor);
    let start = Instant::now();
    let mut pings = 0;
    while pings < 3 {
        let message = next();
        assert_eq!(message, "WATCHDOG=1");
        pings += 1;
    }
    println!("3 watchdog pings in {:?} (WATCHDOG_USEC 200 ms: one per 100 ms expected)", start.elapsed());
    daemon.signal(libc::SIGTERM);
    let stopping = loop {
        let message = next();
        if message != "WATCHDOG=1" {
            break message;
        }
    };
    assert!(stopping.starts_with("STOPPING=1\n"), "{stopping}");
    assert!(daemon.child.wait().unwrap().success(), "{}", daemon.log());
}
