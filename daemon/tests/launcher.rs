//! The test-support launcher (`sentinel-launcher`) writes configs sentineld accepts: every key
//! of its typed overlay exists in the daemon's configuration and lands where it is meant to.

use std::path::PathBuf;

use sentinel_launcher::{DaemonConfig, Wake};

#[test]
fn every_typed_key_of_the_launcher_is_a_sentineld_key() {
    let mut config = DaemonConfig::new("sentinel-test/launcher-keys");
    config.service.wake = Some(Wake::BusyPoll);
    config.service.max_clients = Some(7);
    config.service.max_episodes = Some(9);
    config.service.tick_ms = Some(21);
    config.service.liveness_ms = Some(101);
    config.tasks.dir = Some(PathBuf::from("/tmp/launcher-tasks"));
    config.tasks.calibration_dir = Some(PathBuf::from("/tmp/launcher-cal"));
    config.tasks.reload_poll_s = Some(0.3);
    config.recording.dir = Some(PathBuf::from("/tmp/launcher-rec"));
    config.recording.tasks = Some(vec!["pusher".into()]);
    config.recording.frames = Some(false);
    config.vlm.answer_wait_s = Some(7.5);
    config.log.filter = Some("warn".into());
    config.merge_toml("[limits]\nmax_batch = 4\n").unwrap();
    let text = config.to_toml().unwrap();
    let parsed = sentineld::config::DaemonConfig::parse(&text, "launcher").unwrap_or_else(|e| panic!("{e}\n{text}"));
    assert_eq!(parsed.service.prefix, "sentinel-test/launcher-keys");
    assert_eq!(parsed.service.wake, sentineld::config::WakeMode::BusyPoll);
    assert_eq!((parsed.service.max_clients, parsed.service.max_episodes), (7, 9));
    assert_eq!((parsed.service.tick_ms, parsed.service.liveness_ms), (21, 101));
    assert_eq!(parsed.tasks.dir, PathBuf::from("/tmp/launcher-tasks"));
    assert_eq!(parsed.tasks.calibration_dir, PathBuf::from("/tmp/launcher-cal"));
    assert_eq!(parsed.tasks.reload_poll_s, 0.3);
    assert_eq!(parsed.recording.dir, PathBuf::from("/tmp/launcher-rec"));
    assert_eq!(parsed.recording.tasks, vec!["pusher".to_string()]);
    assert!(!parsed.recording.frames);
    assert_eq!(parsed.vlm.answer_wait_s, 7.5);
    assert_eq!(parsed.log.filter, "warn");
    assert_eq!(parsed.limits.max_batch, 4);
}

#[test]
fn keys_left_unset_keep_the_daemon_default() {
    let text = DaemonConfig::new("sentinel-test/launcher-defaults").to_toml().unwrap();
    let parsed = sentineld::config::DaemonConfig::parse(&text, "launcher").unwrap();
    let builtin = sentineld::config::DaemonConfig::default();
    assert_eq!(parsed.limits, builtin.limits);
    assert_eq!(parsed.tasks, builtin.tasks);
    assert_eq!(parsed.service.tick_ms, builtin.service.tick_ms);
}
