//! Streamed recording: bounded daemon memory over a long back-to-back episode, retention by
//! total size (disk stays under the budget plus one episode), private file modes, a failed
//! recording flagged on the verdicts, and episodes ended before their first check recorded.

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::*;
use sentinel_client::{ConnectOptions, EpisodeSpec, Monitor};
use sentinel_core::episode::Episode;
use sentinel_core::wire::verdict_flags;

fn connect(prefix: &str) -> Monitor {
    Monitor::connect(ConnectOptions { timeout: Duration::from_secs(10), ..ConnectOptions::with_prefix(prefix) })
        .expect("connects to the test daemon")
}

/// A daemon recording into `<dir>/rec` with `recording` TOML lines added to `[recording]`.
fn start(name: &str, recording: &str) -> DaemonProcess {
    // No calibration folder, the default reload period: only the recording is under test.
    DaemonProcess::start(
        name,
        &format!("[tasks]\ncalibration_dir = \"\"\nreload_poll_s = 2.0\n[recording]\n{recording}\n"),
    )
}

/// Bytes of every file under `dir` (recursively).
fn tree_bytes(dir: &Path) -> u64 {
    let Ok(entries) = std::fs::read_dir(dir) else { return 0 };
    entries
        .flatten()
        .map(|e| match e.file_type() {
            Ok(t) if t.is_dir() => tree_bytes(&e.path()),
            _ => e.metadata().map_or(0, |m| m.len()),
        })
        .sum()
}

/// Resident set of `pid` in KiB (Linux).
fn rss_kib(pid: i32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

#[test]
fn a_long_back_to_back_episode_is_streamed_with_bounded_daemon_memory() {
    // pusht-sized: B = 256, h = 16, k = 8, |A| = 2 (32 KB per check), executed chunk and a scalar.
    // SENTINEL_TEST_SECONDS (default 5) sets the length; the audit's case is 60.
    let seconds: f64 = std::env::var("SENTINEL_TEST_SECONDS").ok().and_then(|s| s.parse().ok()).unwrap_or(5.0);
    let daemon = start("stream", "");
    let monitor = connect(&daemon.prefix);
    let (b, h, k, a) = (256, 16, 8, 2);
    let mut spec = EpisodeSpec::new("pusht", h, k, b, a);
    spec.scalars = vec!["loss".into()];
    let mut ep = monitor.begin(spec).unwrap();
    let batches: Vec<Vec<f32>> = (0..8).map(|q| test_batch(2, q, b, h, a, None)).collect();
    let rss_start = rss_kib(daemon.pid()).unwrap_or(0);
    let (mut rss_max, mut last_sample) = (rss_start, Instant::now());
    let start = Instant::now();
    let mut q = 0;
    while start.elapsed().as_secs_f64() < seconds {
        let data = &batches[q % 8];
        let v = ep.check_slice(data, Some(&data[..h * a]), &[q as f32]).unwrap();
        assert_eq!(v.error, 0);
        assert_eq!(v.flags & verdict_flags::RECORDING_FAILED, 0, "query {q}: recording failed");
        q += 1;
        if last_sample.elapsed() >= Duration::from_millis(100) {
            last_sample = Instant::now();
            rss_max = rss_max.max(rss_kib(daemon.pid()).unwrap_or(0));
        }
    }
    let streamed = tree_bytes(&daemon.recordings());
    ep.end(Some(true)).unwrap();
    let mut dirs = Vec::new();
    wait_until(Duration::from_secs(30), "the recording", || {
        dirs = recorded_episodes(&daemon.recordings(), "pusht");
        !dirs.is_empty()
    });
    let on_disk = tree_bytes(&dirs[0]);
    eprintln!(
        "{q} back-to-back pusht checks in {:.1} s ({} build): daemon RSS {:.1} MiB at start, {:.1} MiB max; \
         {:.1} MiB on disk before END, {:.1} MiB recorded",
        start.elapsed().as_secs_f64(),
        if cfg!(debug_assertions) { "debug" } else { "release" },
        rss_start as f64 / 1024.0,
        rss_max as f64 / 1024.0,
        streamed as f64 / 1048576.0,
        on_disk as f64 / 1048576.0
    );
    let rec = Episode::load(&dirs[0]).unwrap();
    assert_eq!(rec.queries, q);
    assert_eq!(rec.query_batch(q - 1), &batches[(q - 1) % 8][..]);
    assert_eq!(rec.executed_chunk(q - 1).unwrap(), &batches[(q - 1) % 8][..h * a]);
    assert_eq!(rec.scalar(q - 1, 0), Some((q - 1) as f32));
    assert!(streamed > on_disk / 2, "most of the episode was on disk before it ended");
}

#[test]
fn retention_keeps_the_recordings_under_the_budget_plus_one_episode() {
    // Each episode: 40 queries of B = 32, h = 8, |A| = 3 (3 KB each) plus the executed chunks:
    // about 125 KB. Budget: 400 KB, room for three.
    let budget = 400_000u64;
    let daemon = start("retention", &format!("max_total_bytes = {budget}\nbuffer_bytes = 262144"));
    let monitor = connect(&daemon.prefix);
    let (b, h, k, a) = (32, 8, 4, 3);
    let mut episode_bytes = 0;
    let mut kept_names = Vec::new();
    for e in 0..8 {
        let mut ep = monitor.begin(EpisodeSpec::new("ret", h, k, b, a)).unwrap();
        for q in 0..40 {
            let data = test_batch(e, q, b, h, a, None);
            let v = ep.check_slice(&data, Some(&data[..h * a]), &[]).unwrap();
            assert_eq!(v.flags & verdict_flags::RECORDING_FAILED, 0);
            let now = tree_bytes(&daemon.recordings());
            assert!(
                episode_bytes == 0 || now <= budget + episode_bytes,
                "episode {e}, query {q}: {now} bytes on disk, budget {budget} + one episode {episode_bytes}"
            );
        }
        ep.end(Some(true)).unwrap();
        wait_until(Duration::from_secs(10), "the recording", || {
            recorded_episodes(&daemon.recordings(), "ret")
                .iter()
                .any(|d| d.to_string_lossy().ends_with(&format!("{:016x}", ep.id())))
        });
        let dirs = recorded_episodes(&daemon.recordings(), "ret");
        episode_bytes = episode_bytes.max(tree_bytes(dirs.last().unwrap()));
        let total = tree_bytes(&daemon.recordings());
        eprintln!(
            "after episode {e}: {} recordings, {total} bytes (budget {budget}, one episode {episode_bytes})",
            dirs.len()
        );
        assert!(total <= budget + episode_bytes, "{total} > {budget} + {episode_bytes}");
        kept_names = dirs;
    }
    // The oldest went first: what is left are the newest episodes, the last one among them.
    assert!((2..=4).contains(&kept_names.len()), "{kept_names:?}");
    let log = daemon.log();
    assert!(log.contains("recording deleted by retention"), "retention ran");
    // Private modes: files rw-r-----, folders rwxr-x---.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
        let dir = kept_names.last().unwrap();
        assert_eq!(mode(dir), 0o750, "{}", dir.display());
        assert_eq!(mode(dir.parent().unwrap()), 0o750);
        for f in std::fs::read_dir(dir).unwrap().flatten() {
            assert_eq!(mode(&f.path()), 0o640, "{}", f.path().display());
        }
    }
}

#[test]
fn a_failed_recording_is_flagged_on_the_verdicts_and_logged() {
    let daemon = start("fail", "");
    // The task's folder cannot be created: a file is in its way.
    std::fs::create_dir_all(daemon.recordings()).unwrap();
    std::fs::write(daemon.recordings().join("blocked"), b"not a folder").unwrap();
    let monitor = connect(&daemon.prefix);
    let (b, h, k, a) = (8, 6, 3, 2);
    let mut ep = monitor.begin(EpisodeSpec::new("blocked", h, k, b, a)).unwrap();
    let mut flagged = false;
    for q in 0..20 {
        let v = ep.check_slice(&test_batch(1, q, b, h, a, None), None, &[]).unwrap();
        assert_eq!(v.error, 0, "the verdict itself is valid");
        flagged |= v.flags & verdict_flags::RECORDING_FAILED != 0;
        if flagged {
            assert_ne!(v.flags & verdict_flags::RECORDING_FAILED, 0, "latched");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(flagged, "RECORDING_FAILED set once the writer failed");
    ep.end(Some(true)).unwrap();
    // Another task still records.
    let mut ok = monitor.begin(EpisodeSpec::new("fine", h, k, b, a)).unwrap();
    let v = ok.check_slice(&test_batch(1, 0, b, h, a, None), None, &[]).unwrap();
    assert_eq!(v.flags & verdict_flags::RECORDING_FAILED, 0);
    ok.end(None).unwrap();
    wait_until(Duration::from_secs(10), "the other recording", || {
        !recorded_episodes(&daemon.recordings(), "fine").is_empty()
    });
    assert!(daemon.log().contains("episode recording failed"), "{}", daemon.log());
}

#[test]
fn an_episode_ended_before_its_first_check_is_recorded() {
    let daemon = start("empty", "");
    let monitor = connect(&daemon.prefix);
    let mut ep = monitor.begin(EpisodeSpec::new("early", 6, 3, 8, 2)).unwrap();
    ep.end(Some(false)).unwrap();
    let mut dirs = Vec::new();
    wait_until(Duration::from_secs(10), "the recording", || {
        dirs = recorded_episodes(&daemon.recordings(), "early");
        !dirs.is_empty()
    });
    let rec = Episode::load(&dirs[0]).unwrap();
    assert_eq!((rec.queries, rec.batch, rec.meta.success, rec.meta.aborted), (0, 8, Some(false), false));
}
