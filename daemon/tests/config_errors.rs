//! How `sentineld` reports a bad configuration: one clean message naming the key and the file,
//! exit status 2, no backtrace even with `RUST_BACKTRACE=1` (none of these daemons gets as far
//! as creating a service; a bad VLM config is refused as the VLM monitor starts, before the
//! services); and how it reads relative paths of its config file.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn sentineld_with(config: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_sentineld"))
        .arg("--config")
        .arg(config)
        .env("RUST_BACKTRACE", "1")
        .env("RUST_LIB_BACKTRACE", "1")
        .output()
        .expect("sentineld runs")
}

fn assert_one_clean_error(out: &Output, key: &str, file: &Path) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(2), "configuration errors exit with 2: {err}");
    assert!(err.starts_with("sentineld: "), "{err}");
    assert_eq!(err.matches(key).count(), 1, "the key is named once: {err}");
    assert!(err.contains(&file.display().to_string()), "the file is named: {err}");
    assert!(!err.contains("backtrace") && !err.contains("Caused by") && !err.contains(" at "), "{err}");
    assert!(err.trim_end().lines().count() <= 2, "one message, not a report: {err}");
    err
}

#[test]
fn an_unknown_key_is_named_once_without_a_backtrace() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sentineld.toml");
    std::fs::write(&path, "[service]\nmax_clientz = 3\n").unwrap();
    let err = assert_one_clean_error(&sentineld_with(&path), "max_clientz", &path);
    assert!(err.contains("unknown field"), "{err}");
}

#[test]
fn an_out_of_range_value_is_named_without_a_backtrace() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sentineld.toml");
    std::fs::write(&path, "[limits]\nmax_batch = 0\n").unwrap();
    assert_one_clean_error(&sentineld_with(&path), "limits.max_batch", &path);
}

#[test]
fn a_missing_file_is_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("absent.toml");
    let out = sentineld_with(&path);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("cannot read") && err.contains(&path.display().to_string()), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
}

#[test]
fn a_bad_vlm_config_names_its_file_and_key_once() {
    // Refused when the daemon starts its VLM monitor: a configuration error (exit 2) like a
    // bad sentineld.toml, one line whose causes are each said once.
    let dir = tempfile::tempdir().unwrap();
    let vlm = dir.path().join("vlm.toml");
    std::fs::write(&vlm, "[provider]\nkind = \"openai\"\nmodel = \"m\"\napi_key_env = \"K\"\n[task]\nnu = 0\n")
        .unwrap();
    let path = dir.path().join("sentineld.toml");
    let prefix = common::unique_prefix("badvlm");
    let text = format!(
        "[service]\nprefix = \"{prefix}\"\n[tasks]\ndir = \"\"\ncalibration_dir = \"\"\n[vlm]\nconfig = \"vlm.toml\"\n"
    );
    std::fs::write(&path, text).unwrap();
    let out = sentineld_with(&path);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    let line = err.lines().find(|l| l.starts_with("sentineld: ")).unwrap_or_else(|| panic!("{err}"));
    let want = format!("sentineld: vlm.config: {}: key `task.nu`: must be at least 1", vlm.display());
    assert_eq!(line, want, "{err}");
    assert_eq!(line.matches(&vlm.display().to_string()).count(), 1, "the file is named once: {line}");
    assert_eq!(line.matches("task.nu").count(), 1, "the key is named once: {line}");
    assert!(!err.contains("backtrace") && !err.contains("Caused by"), "{err}");
}

#[test]
fn a_missing_tasks_dir_is_resolved_against_the_config_file_and_warned_about() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = sentinel_launcher::DaemonConfig::new(common::unique_prefix("tasksdir"));
    config.service.tick_ms = Some(20);
    config.tasks.dir = Some("no-such-tasks".into());
    config.tasks.calibration_dir = Some(PathBuf::new());
    config.log.filter = Some("sentineld=info".into());
    // Started from another working directory: the path is the config file's folder's.
    let mut daemon = sentinel_launcher::Launch::new(config, dir.path())
        .binary(env!("CARGO_BIN_EXE_sentineld"))
        .configure(|command| {
            command.current_dir(std::env::temp_dir());
        })
        .spawn()
        .expect("sentineld starts");
    let deadline = Instant::now() + Duration::from_secs(20);
    let log = loop {
        let log = daemon.log();
        if log.contains("sentineld ready") || !daemon.running() || Instant::now() > deadline {
            break log;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    daemon.signal(libc::SIGTERM);
    let status = daemon.child.wait().unwrap();
    assert!(log.contains("sentineld ready"), "{log}");
    let warning = log.lines().find(|l| l.contains("tasks.dir does not exist")).unwrap_or_else(|| panic!("{log}"));
    assert!(warning.contains("WARN"), "{warning}");
    let expected = dir.path().join("no-such-tasks");
    assert!(warning.contains(&expected.display().to_string()), "names the resolved path: {warning}");
    assert!(status.success(), "{status}");
}

#[test]
fn the_built_in_presets_need_no_task_folder_nor_working_directory() {
    use sentinel_client::{ConnectOptions, EpisodeSpec, Monitor};
    use sentinel_core::wire::ErrorCode;
    // A config file holding only the keys a user changes (no `[tasks] dir`), the daemon started
    // outside the checkout: no warning about a task folder, and the presets still apply.
    let dir = tempfile::tempdir().unwrap();
    let mut config = sentinel_launcher::DaemonConfig::new(common::unique_prefix("presets"));
    config.service.tick_ms = Some(20);
    config.tasks.calibration_dir = Some(PathBuf::new());
    config.log.filter = Some("sentineld=info".into());
    let mut daemon = sentinel_launcher::Launch::new(config, dir.path())
        .binary(env!("CARGO_BIN_EXE_sentineld"))
        .configure(|command| {
            command.current_dir(std::env::temp_dir());
        })
        .spawn()
        .expect("sentineld starts");
    let monitor = Monitor::connect(ConnectOptions {
        timeout: Duration::from_secs(20),
        ..ConnectOptions::with_prefix(&daemon.prefix)
    })
    .expect("connects");
    let code = |r: Result<sentinel_client::Episode, sentinel_client::ClientError>| r.err().and_then(|e| e.code());
    // pusht is h = 16, k = 8, |A| = 2 (the embedded preset): another shape is refused.
    assert_eq!(code(monitor.begin(EpisodeSpec::new("pusht", 10, 5, 8, 2))), Some(ErrorCode::DimsMismatch));
    monitor.begin(EpisodeSpec::new("pusht", 16, 8, 8, 2)).expect("the preset's shape is served").end(None).unwrap();
    drop(monitor);
    daemon.signal(libc::SIGTERM);
    assert!(daemon.child.wait().unwrap().success());
    let log = daemon.log();
    assert!(log.contains("sentineld ready"), "{log}");
    assert!(!log.contains("tasks.dir"), "nothing to warn about without a task folder: {log}");
}

#[test]
fn a_task_folder_adds_tasks_and_overrides_presets() {
    use sentinel_client::{ConnectOptions, EpisodeSpec, Monitor};
    use sentinel_core::wire::ErrorCode;
    let dir = tempfile::tempdir().unwrap();
    let tasks = dir.path().join("tasks");
    std::fs::create_dir(&tasks).unwrap();
    let preset = sentinel_core::task::TaskConfig::preset("pusht").unwrap();
    let mut changed = preset.clone();
    (changed.h, changed.k) = (10, 5);
    std::fs::write(tasks.join("pusht.toml"), changed.to_toml()).unwrap();
    let mut added = preset;
    (added.name, added.h, added.k, added.action_dim) = ("wipe".into(), 6, 3, 3);
    std::fs::write(tasks.join("wipe.toml"), added.to_toml()).unwrap();
    let mut config = sentinel_launcher::DaemonConfig::new(common::unique_prefix("taskdir"));
    config.service.tick_ms = Some(20);
    // Relative to the config file's folder (the launcher writes it into `dir`).
    config.tasks.dir = Some("tasks".into());
    config.tasks.calibration_dir = Some(PathBuf::new());
    let daemon = sentinel_launcher::Launch::new(config, dir.path())
        .binary(env!("CARGO_BIN_EXE_sentineld"))
        .configure(|command| {
            command.current_dir(std::env::temp_dir());
        })
        .spawn()
        .expect("sentineld starts");
    let monitor = Monitor::connect(ConnectOptions {
        timeout: Duration::from_secs(20),
        ..ConnectOptions::with_prefix(&daemon.prefix)
    })
    .expect("connects");
    let code = |r: Result<sentinel_client::Episode, sentinel_client::ClientError>| r.err().and_then(|e| e.code());
    assert_eq!(code(monitor.begin(EpisodeSpec::new("pusht", 16, 8, 8, 2))), Some(ErrorCode::DimsMismatch));
    monitor.begin(EpisodeSpec::new("pusht", 10, 5, 8, 2)).expect("the folder's pusht").end(None).unwrap();
    assert_eq!(code(monitor.begin(EpisodeSpec::new("wipe", 6, 3, 8, 2))), Some(ErrorCode::DimsMismatch));
    monitor.begin(EpisodeSpec::new("wipe", 6, 3, 8, 3)).expect("the folder's added task").end(None).unwrap();
    // The other presets are still there.
    assert_eq!(code(monitor.begin(EpisodeSpec::new("close_box", 10, 5, 8, 2))), Some(ErrorCode::DimsMismatch));
    let log = daemon.log();
    assert!(!log.contains("tasks.dir does not exist"), "{log}");
}

#[test]
fn a_recording_dir_that_is_a_file_stops_the_start_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("not-a-folder");
    std::fs::write(&file, "x").unwrap();
    let path = dir.path().join("sentineld.toml");
    std::fs::write(&path, format!("[recording]\ndir = {:?}\n", file.display().to_string())).unwrap();
    let err = assert_one_clean_error(&sentineld_with(&path), "recording.dir", &path);
    assert!(err.contains("is not a directory"), "{err}");
}

#[test]
fn an_out_of_range_niceness_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sentineld.toml");
    std::fs::write(&path, "[service]\nnice = 20\n").unwrap();
    let err = assert_one_clean_error(&sentineld_with(&path), "service.nice", &path);
    assert!(err.contains("-20..=19"), "{err}");
}
