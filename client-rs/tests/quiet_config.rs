//! A client process without an iceoryx2 config file says nothing about it on stderr (iceoryx2
//! warns "No config file was loaded" by default), while a config file iceoryx2 cannot read is
//! still reported. The client runs as this test binary re-run in client mode, at iceoryx2's
//! default log level, in a folder of its own; no daemon is started (the connect fails, after
//! the node is created).

use std::path::Path;
use std::process::Command;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

const CLIENT_MODE: &str = "SENTINEL_QUIET_CONFIG_CLIENT";
const NO_FILE_WARNING: &str = "No config file was loaded";

/// Runs `client_mode` in a fresh process in `dir` (also its `$HOME`) and returns its stderr.
fn client_stderr(dir: &Path) -> String {
    let out = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "client_mode", "--nocapture", "--test-threads", "1"])
        .current_dir(dir)
        .env(CLIENT_MODE, "1")
        .env("HOME", dir)
        .env_remove("IOX2_LOG_LEVEL")
        .env_remove("SENTINEL_RUNTIME_DIR")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success() && stdout.contains("CLIENT_RAN"), "client failed:\n{stdout}\n{stderr}");
    stderr
}

/// The client side: one connect attempt to a prefix nobody serves.
#[test]
fn client_mode() {
    if std::env::var_os(CLIENT_MODE).is_none() {
        return;
    }
    let nanos = SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_nanos() % 1_000_000_000;
    let prefix = format!("sentinel-test/quiet-{}-{nanos}", std::process::id());
    let options = sentinel_client::ConnectOptions {
        timeout: Duration::ZERO,
        ..sentinel_client::ConnectOptions::with_prefix(prefix)
    };
    let refused = sentinel_client::Monitor::connect(options);
    assert!(refused.is_err(), "no daemon serves this prefix");
    println!("CLIENT_RAN");
}

#[test]
fn a_client_without_an_iceoryx2_config_file_is_quiet_about_it() {
    let dir = tempfile::tempdir().unwrap();
    let stderr = client_stderr(dir.path());
    assert!(!stderr.contains(NO_FILE_WARNING), "{stderr}");
    assert!(!stderr.contains("Config::global_config()"), "{stderr}");
}

#[test]
fn an_unreadable_iceoryx2_config_file_is_still_reported() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("config")).unwrap();
    std::fs::write(dir.path().join("config/iceoryx2.toml"), "this is [not toml").unwrap();
    let stderr = client_stderr(dir.path());
    assert!(stderr.contains("config/iceoryx2.toml"), "the broken file is named: {stderr}");
}
