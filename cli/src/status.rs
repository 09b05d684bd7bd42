//! `sentinel status`: what the running `sentineld` is doing (version, uptime, clients, open
//! episodes, checks served, compute-time percentiles, calibrations in force and rejected,
//! alarm counts, recording, limits), from one `STATUS_DETAIL` request on its `<prefix>/vlm`
//! service (JSON, `docs/wire.md`), sent by the Rust client. `--json` prints the daemon's JSON.

use std::process::ExitCode;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};
use serde_json::Value;

/// Arguments of `sentinel status`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The daemon's service prefix (`[service] prefix` of sentineld.toml).
    #[arg(long, default_value = "sentinel")]
    pub prefix: String,
    /// How long to wait for the answer, milliseconds.
    #[arg(long, default_value_t = 2000)]
    pub timeout_ms: u64,
    /// Print the daemon's JSON instead of a summary.
    #[arg(long)]
    pub json: bool,
}

/// A JSON number for people: `-` when missing or null.
fn num(v: &Value, digits: usize) -> String {
    match v.as_f64() {
        Some(x) if v.is_u64() || v.is_i64() => format!("{}", x as i64),
        Some(x) => format!("{x:.digits$}"),
        None => "-".into(),
    }
}

/// How long ago a Unix time was, for people.
fn ago(unix_s: &Value) -> String {
    let now = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0);
    match unix_s.as_f64() {
        Some(t) => format!("{:.0} s ago", (now - t).max(0.0)),
        None => "-".into(),
    }
}

/// The summary `sentinel status` prints.
pub fn render(s: &Value) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let w = &mut out;
    let _ = writeln!(
        w,
        "sentineld {} (protocol {}, prefix {}, pid {}), up {} s",
        s["version"].as_str().unwrap_or("?"),
        s["protocol_version"],
        s["prefix"].as_str().unwrap_or("?"),
        s["pid"],
        num(&s["uptime_s"], 0)
    );
    let _ = writeln!(w, "  clients          {}", num(&s["clients"], 0));
    let _ = writeln!(w, "  open episodes    {}", num(&s["open_episodes"], 0));
    let _ = writeln!(w, "  episodes begun   {}", num(&s["episodes_begun"], 0));
    let _ = writeln!(w, "  checks served    {}", num(&s["checks_served"], 0));
    let c = &s["compute_us"];
    let _ = writeln!(
        w,
        "  compute (us)     p50 {}  p99 {}  p99.9 {}  max {}  (last {} checks)",
        num(&c["p50"], 1),
        num(&c["p99"], 1),
        num(&c["p999"], 1),
        num(&c["max"], 1),
        num(&c["samples"], 0)
    );
    let l = &s["limits"];
    let _ = writeln!(
        w,
        "  limits           B <= {}, h <= {}, |A| <= {}, scalars <= {}, frame <= {} bytes",
        l["max_batch"], l["max_horizon"], l["max_action_dim"], l["max_scalars"], l["max_frame_bytes"]
    );
    let cal = &s["calibration"];
    let _ = writeln!(w, "\ncalibrations ({})", cal["dir"].as_str().unwrap_or("no calibration_dir"));
    if let Some(e) = cal["folder_error"].as_str() {
        let _ = writeln!(w, "  ERROR: {e}: every task is uncalibrated");
    }
    let calibrated = cal["calibrated"].as_array().cloned().unwrap_or_default();
    if calibrated.is_empty() {
        let _ = writeln!(w, "  (no task is calibrated)");
    }
    for t in &calibrated {
        let _ = writeln!(
            w,
            "  {}: {} rule, delta = {}, {} episodes, alarm on {}; loaded {} from {}",
            t["task"].as_str().unwrap_or("?"),
            t["quantile"].as_str().unwrap_or("?"),
            t["delta"],
            t["episodes"],
            t["alarm"]
                .as_array()
                .map(|a| a.iter().filter_map(Value::as_str).collect::<Vec<_>>().join(", "))
                .unwrap_or_default(),
            ago(&t["loaded_unix_s"]),
            t["file"].as_str().unwrap_or("?")
        );
        if let Some(th) = t["thresholds"].as_object() {
            let list: Vec<String> = th.iter().map(|(d, v)| format!("{d} {}", num(v, 4))).collect();
            let _ = writeln!(w, "      thresholds: {}", list.join(", "));
        }
    }
    for r in cal["rejected"].as_array().cloned().unwrap_or_default() {
        let _ = writeln!(
            w,
            "  REJECTED (task {} is UNCALIBRATED, since {}): {}",
            r["task"].as_str().unwrap_or("?"),
            ago(&r["since_unix_s"]),
            r["reason"].as_str().unwrap_or("?")
        );
    }
    if let Some(tasks) = s["alarms"].as_object().filter(|t| !t.is_empty()) {
        let _ = writeln!(w, "\nalarms (episodes)");
        for (task, a) in tasks {
            let crossed: Vec<String> = a["detectors"]
                .as_object()
                .map(|d| d.iter().filter(|(_, n)| n.as_u64() != Some(0)).map(|(d, n)| format!("{d} {n}")).collect())
                .unwrap_or_default();
            let _ = writeln!(
                w,
                "  {task}: {} begun ({} uncalibrated), {} alarmed; crossed: {}",
                a["episodes"],
                a["uncalibrated_episodes"],
                a["alarmed_episodes"],
                if crossed.is_empty() { "none".to_string() } else { crossed.join(", ") }
            );
        }
    }
    match s["recording"].as_object() {
        Some(r) => {
            let _ = writeln!(w, "\nrecording");
            for (k, v) in r {
                let _ = writeln!(
                    w,
                    "  {k:<22} {}",
                    match v {
                        Value::String(t) => t.clone(),
                        Value::Null => "-".into(),
                        other => other.to_string(),
                    }
                );
            }
        }
        None => {
            let _ = writeln!(w, "\nrecording        off");
        }
    }
    match s["vlm"].as_object() {
        Some(v) => {
            let _ = writeln!(
                w,
                "vlm              {} model {}",
                v.get("provider").and_then(Value::as_str).unwrap_or("?"),
                v.get("model").and_then(Value::as_str).unwrap_or("?")
            );
        }
        None => {
            let _ = writeln!(w, "vlm              off");
        }
    }
    out
}

/// Runs `sentinel status`.
pub fn run(args: Args) -> Result<ExitCode> {
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let detail = sentinel_client::query_status_detail(&args.prefix, Duration::from_millis(args.timeout_ms))
        .with_context(|| format!("sentinel status (prefix {:?})", args.prefix))?;
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&detail.json)?);
    } else {
        out!("{}", render(&detail.json));
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn render_shows_calibrations_rejections_and_alarms() {
        let s = serde_json::json!({
            "error": 0, "version": "0.1.0", "protocol_version": 1, "prefix": "p", "pid": 7, "uptime_s": 3.2,
            "clients": 1, "open_episodes": 0, "episodes_begun": 2, "checks_served": 9,
            "compute_us": {"p50": 10.0, "p99": null, "p999": null, "max": 12.5, "samples": 9},
            "limits": {"max_batch": 1024, "max_horizon": 256, "max_action_dim": 64, "max_scalars": 8, "max_frame_bytes": 1},
            "calibration": {"dir": "/cal", "folder_error": null,
                "calibrated": [{"task": "a", "file": "/cal/a.toml", "quantile": "conformal", "delta": 0.05, "episodes": 50,
                                "alarm": ["stac_mmd"], "thresholds": {"stac_mmd": 0.4364}, "loaded_unix_s": 0.0}],
                "rejected": [{"task": "b", "file": "/cal/b.toml", "reason": "/cal/b.toml: no [end] table", "since_unix_s": 0.0}]},
            "alarms": {"a": {"episodes": 2, "uncalibrated_episodes": 0, "alarmed_episodes": 1, "detectors": {"stac_mmd": 1, "output_variance": 0}}},
            "recording": null, "vlm": null,
        });
        let text = render(&s);
        for needle in [
            "sentineld 0.1.0 (protocol 1, prefix p, pid 7)",
            "p50 10.0  p99 -",
            "a: conformal rule, delta = 0.05, 50 episodes, alarm on stac_mmd",
            "thresholds: stac_mmd 0.4364",
            "REJECTED (task b is UNCALIBRATED",
            "a: 2 begun (0 uncalibrated), 1 alarmed; crossed: stac_mmd 1",
            "recording        off",
        ] {
            assert!(text.contains(needle), "{needle:?} not in\n{text}");
        }
    }
}
