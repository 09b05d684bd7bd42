//! The Python side: `bench/latency_python.py` run with the repository's `.venv` interpreter,
//! for the two Python alternatives of STAC (the authors' NumPy + scikit-learn way and
//! vectorised NumPy float32, timed per query) and the Python client's checks.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, Result, bail};
use serde::Serialize;

use crate::configs::BenchConfig;

/// The repository root (the crate is built in place).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from("."))
}

/// `bench/latency_python.py`.
pub fn script() -> PathBuf {
    repo_root().join("bench").join("latency_python.py")
}

/// The interpreter to use: `explicit`, else `<repo>/.venv/bin/python`; `Err(note)` if none.
pub fn interpreter(explicit: Option<&Path>) -> Result<PathBuf, String> {
    let path = explicit.map(Path::to_path_buf).unwrap_or_else(|| repo_root().join(".venv").join("bin").join("python"));
    if path.exists() {
        Ok(path)
    } else {
        Err(format!(
            "no Python interpreter at {} (create it with scripts/python-env.sh); Python runs skipped",
            path.display()
        ))
    }
}

/// `Ok(())` if the Python client imports, else the skip note.
pub fn probe_client(python: &Path) -> Result<(), String> {
    let out = Command::new(python)
        .arg(script())
        .arg("--probe")
        .output()
        .map_err(|e| format!("cannot run {}: {e}", python.display()))?;
    let text = String::from_utf8_lossy(&out.stdout).trim().to_owned();
    if out.status.success() && text == "ok" {
        Ok(())
    } else if text.is_empty() {
        Err(format!("latency_python.py --probe failed: {}", String::from_utf8_lossy(&out.stderr).trim()))
    } else {
        Err(text)
    }
}

#[derive(Serialize)]
struct Job {
    name: String,
    pool: PathBuf,
    batch: usize,
    horizon: usize,
    exec: usize,
    action_dim: usize,
    kept: Vec<usize>,
    gamma: serde_json::Value,
    bw: serde_json::Value,
    queries: usize,
    budget_s: f64,
    warmup: bool,
}

/// Per config, the microseconds of each timed query of each Python alternative.
#[derive(Debug, Clone, Default, serde::Deserialize)]
pub struct PythonInProcess {
    /// The authors' way: NumPy + scikit-learn (`shared/benches/stac_sklearn.py`).
    pub sklearn: BTreeMap<String, Vec<f64>>,
    /// Vectorised NumPy float32 (`shared/benches/stac_numpy.py`).
    pub numpy: BTreeMap<String, Vec<f64>>,
}

/// Times the authors' STAC (NumPy + scikit-learn) and the vectorised NumPy float32 one on each
/// config's pool, back to back and interleaved (both on the same pair, query after query):
/// `queries` per config, or fewer (at least one) once `budget_s` seconds are spent on it.
/// One unrecorded warm-up call of each per config first if `warmup`.
/// `Err(note)` when NumPy, SciPy or scikit-learn is missing.
pub fn python_in_process(
    python: &Path,
    dir: &Path,
    configs: &[(BenchConfig, PathBuf)],
    queries: usize,
    budget_s: f64,
    warmup: bool,
) -> Result<Result<PythonInProcess, String>> {
    let mut jobs = Vec::new();
    for (config, pool) in configs {
        let (gamma, bw) = config.rule_args()?;
        // Numbers go as numbers: stac_sklearn.py calls float() on anything but a rule name.
        let value = |s: String| s.parse::<f64>().map(serde_json::Value::from).unwrap_or(serde_json::Value::String(s));
        jobs.push(Job {
            name: config.name.clone(),
            pool: pool.clone(),
            batch: config.batch,
            horizon: config.horizon,
            exec: config.exec,
            action_dim: config.action_dim,
            kept: config.kept_dims(),
            gamma: value(gamma),
            bw: value(bw),
            queries,
            budget_s,
            warmup,
        });
    }
    let jobs_path = dir.join("sklearn-jobs.json");
    let out_path = dir.join("sklearn-times.json");
    std::fs::write(&jobs_path, serde_json::to_string(&jobs)?)?;
    let status = Command::new(python)
        .arg(script())
        .arg("--in-process")
        .arg(&jobs_path)
        .arg("--out")
        .arg(&out_path)
        .status()
        .with_context(|| format!("running {}", script().display()))?;
    if !status.success() {
        bail!("latency_python.py --in-process failed ({status})");
    }
    let text = std::fs::read_to_string(&out_path).with_context(|| format!("reading {}", out_path.display()))?;
    let value: serde_json::Value = serde_json::from_str(&text)?;
    if let Some(skip) = value.get("skip").and_then(|v| v.as_str()) {
        return Ok(Err(skip.to_owned()));
    }
    Ok(Ok(serde_json::from_value(value)?))
}
