//! Facts about the host, read from /proc, for the report.

use std::time::{SystemTime, UNIX_EPOCH};

use crate::report::Machine;

/// `/proc/loadavg`'s 1, 5 and 15 minute averages (zeros if unreadable).
pub fn loadavg() -> [f64; 3] {
    let text = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let mut v = text.split_whitespace().map(|f| f.parse::<f64>().unwrap_or(0.0));
    [v.next().unwrap_or(0.0), v.next().unwrap_or(0.0), v.next().unwrap_or(0.0)]
}

fn cpu_model() -> String {
    let text = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    text.lines()
        .find_map(|l| l.strip_prefix("model name").and_then(|r| r.split_once(':')).map(|(_, m)| m.trim().to_owned()))
        .unwrap_or_else(|| "unknown".into())
}

fn memory_gib() -> f64 {
    let text = std::fs::read_to_string("/proc/meminfo").unwrap_or_default();
    let kib = text
        .lines()
        .find_map(|l| l.strip_prefix("MemTotal:"))
        .and_then(|r| r.split_whitespace().next())
        .and_then(|v| v.parse::<f64>().ok())
        .unwrap_or(0.0);
    (kib / 1024.0 / 1024.0 * 10.0).round() / 10.0
}

/// The host facts at the start of a run (`loadavg_end` and `wall_s` are filled in at the end).
pub fn describe(sentineld: &str, mode: &str) -> Machine {
    Machine {
        cpu_model: cpu_model(),
        logical_cpus: std::thread::available_parallelism().map_or(0, |n| n.get()),
        memory_gib: memory_gib(),
        kernel: std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default().trim().to_owned(),
        loadavg_start: loadavg(),
        loadavg_end: [0.0; 3],
        started_unix_s: SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs()),
        wall_s: 0.0,
        iceoryx2: "0.10.0".into(),
        sentineld: sentineld.into(),
        mode: mode.into(),
    }
}
