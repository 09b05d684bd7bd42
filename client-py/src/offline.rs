//! The offline API: STAC of one pair of batches, and the scores of a recorded episode, computed
//! by the same `sentinel-core` code the daemon runs.

use std::path::PathBuf;

use numpy::{IntoPyArray, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use sentinel_core::episode::Episode;
use sentinel_core::score::{EpisodeScorer, ScoreOptions};
use sentinel_core::stac::{BandwidthRule, ChunkBatch, GammaRule, OverlapGeometry, StacSettings, StacWorkspace};

use crate::errors::invalid;

/// A rule given as a name or a number, in the TOML spelling (`"median"`, `0.5`).
fn rule_text(rule: &Bound<'_, PyAny>, what: &str) -> PyResult<String> {
    if let Ok(s) = rule.extract::<String>() {
        return Ok(s);
    }
    if let Ok(v) = rule.extract::<f64>() {
        return Ok(format!("{v:?}"));
    }
    Err(invalid(format!("{what} must be a rule name or a positive number, got {}", rule.repr()?)))
}

/// The STAC settings of the optional Python arguments (default: median gamma, max_eig bandwidth).
fn settings(mmd_gamma: Option<&Bound<'_, PyAny>>, kde_bandwidth: Option<&Bound<'_, PyAny>>) -> PyResult<StacSettings> {
    let mut s = StacSettings::default();
    if let Some(g) = mmd_gamma {
        s.mmd_gamma = rule_text(g, "mmd_gamma")?.parse::<GammaRule>().map_err(|e| invalid(e.to_string()))?;
    }
    if let Some(b) = kde_bandwidth {
        s.kde_bandwidth =
            rule_text(b, "kde_bandwidth")?.parse::<BandwidthRule>().map_err(|e| invalid(e.to_string()))?;
    }
    Ok(s)
}

/// STAC distances between `prev` `[B1, h, A]` and `curr` `[B2, h, A]` (C-contiguous float32).
#[pyfunction]
#[pyo3(signature = (prev, curr, k, mmd_gamma = None, kde_bandwidth = None, mask = None))]
pub fn stac<'py>(
    py: Python<'py>,
    prev: PyReadonlyArray3<'py, f32>,
    curr: PyReadonlyArray3<'py, f32>,
    k: usize,
    mmd_gamma: Option<&Bound<'py, PyAny>>,
    kde_bandwidth: Option<&Bound<'py, PyAny>>,
    mask: Option<Vec<usize>>,
) -> PyResult<Bound<'py, PyDict>> {
    let settings = settings(mmd_gamma, kde_bandwidth)?;
    let (ps, cs) = (prev.shape().to_vec(), curr.shape().to_vec());
    if ps[1..] != cs[1..] {
        return Err(invalid(format!(
            "prev and curr must share (h, A): prev is {ps:?}, curr is {cs:?} (expected [B, h, A] each)"
        )));
    }
    let geometry = OverlapGeometry::new(ps[1], k, ps[2], mask.as_deref()).map_err(|e| invalid(e.to_string()))?;
    let p = prev.as_slice().map_err(|_| invalid("prev must be C-contiguous"))?;
    let c = curr.as_slice().map_err(|_| invalid("curr must be C-contiguous"))?;
    let pb = ChunkBatch::new(p, ps[0], &geometry).map_err(|e| invalid(format!("prev: {e}")))?;
    let cb = ChunkBatch::new(c, cs[0], &geometry).map_err(|e| invalid(format!("curr: {e}")))?;
    let d = py
        .detach(|| StacWorkspace::new(geometry.clone(), ps[0].max(cs[0])).distances(pb, cb, &settings))
        .map_err(|e| invalid(e.to_string()))?;
    let out = PyDict::new(py);
    out.set_item("mmd", d.mmd)?;
    out.set_item("kl_forward", d.kl_forward)?;
    out.set_item("kl_reverse", d.kl_reverse)?;
    out.set_item("gamma", d.gamma)?;
    out.set_item("bandwidth", d.bandwidth)?;
    Ok(out)
}

/// Per-query values and cumulative scores of the recorded episode in `path`.
#[pyfunction]
#[pyo3(signature = (path, mmd_gamma = None, kde_bandwidth = None, mask = None, samples = None, seed = 0))]
pub fn score_episode<'py>(
    py: Python<'py>,
    path: PathBuf,
    mmd_gamma: Option<&Bound<'py, PyAny>>,
    kde_bandwidth: Option<&Bound<'py, PyAny>>,
    mask: Option<Vec<usize>>,
    samples: Option<usize>,
    seed: u64,
) -> PyResult<Bound<'py, PyDict>> {
    let options = ScoreOptions { settings: settings(mmd_gamma, kde_bandwidth)?, mask, samples, seed };
    let (episode, scores) = py
        .detach(|| {
            let episode = Episode::load(&path).map_err(|e| e.to_string())?;
            let scores = EpisodeScorer::new().score(&episode, &options).map_err(|e| e.to_string())?;
            Ok::<_, String>((episode, scores))
        })
        .map_err(invalid)?;
    let out = PyDict::new(py);
    out.set_item("task", &episode.meta.task)?;
    out.set_item("success", episode.meta.success)?;
    out.set_item("queries", scores.queries)?;
    out.set_item("samples", scores.samples)?;
    out.set_item("gamma", scores.gamma.into_pyarray(py))?;
    out.set_item("bandwidth", scores.bandwidth.into_pyarray(py))?;
    let values = PyDict::new(py);
    for (det, v) in scores.values {
        values.set_item(det.to_string(), v.into_pyarray(py))?;
    }
    let cumulative = PyDict::new(py);
    for (det, v) in scores.scores {
        cumulative.set_item(det.to_string(), v.into_pyarray(py))?;
    }
    out.set_item("values", values)?;
    out.set_item("scores", cumulative)?;
    Ok(out)
}

/// The shape and STAC settings of a built-in task preset (`pusht`, `close_box`, `push_chair`), or `None`.
#[pyfunction]
pub fn task_preset<'py>(py: Python<'py>, name: &str) -> PyResult<Option<Bound<'py, PyDict>>> {
    let Ok(task) = sentinel_core::task::TaskConfig::preset(name) else { return Ok(None) };
    let out = PyDict::new(py);
    out.set_item("h", task.h)?;
    out.set_item("k", task.k)?;
    out.set_item("action_dim", task.action_dim)?;
    out.set_item("batch", task.batch)?;
    out.set_item("rate_hz", task.rate_hz)?;
    // The preset's STAC settings (what the daemon scores the task's episodes with).
    out.set_item("mmd_gamma", task.stac.mmd_gamma.to_string())?;
    out.set_item("kde_bandwidth", task.stac.kde_bandwidth.to_string())?;
    out.set_item("mask", task.stac.mask.clone())?;
    out.set_item("alarm", task.stac.alarm.clone())?;
    Ok(Some(out))
}

/// A calibration file read and checked by the code the daemon runs: its task, STAC settings,
/// alarm detectors, alarm rule (`strict`: alarm on `score > threshold`, else `>=`) and, per
/// calibrated detector, its threshold at each of `queries` queries (a band's value there, or
/// the constant).
#[pyfunction]
pub fn calibration<'py>(py: Python<'py>, path: PathBuf, queries: usize) -> PyResult<Bound<'py, PyDict>> {
    use sentinel_core::calibration::{CalibrationFile, QuantileRule};
    let file = CalibrationFile::load(&path).map_err(|e| invalid(e.to_string()))?;
    let out = PyDict::new(py);
    out.set_item("task", &file.task)?;
    out.set_item("alarm", file.stac.alarm.clone())?;
    out.set_item("mmd_gamma", file.stac.mmd_gamma.to_string())?;
    out.set_item("kde_bandwidth", file.stac.kde_bandwidth.to_string())?;
    out.set_item("mask", file.stac.mask.clone())?;
    out.set_item("strict", file.quantile == QuantileRule::Conformal)?;
    let thresholds = PyDict::new(py);
    for name in file.thresholds.keys() {
        let curve: Vec<f64> = (0..queries).map(|q| file.threshold_at(name, q).unwrap_or(f64::INFINITY)).collect();
        thresholds.set_item(name, curve.into_pyarray(py))?;
    }
    out.set_item("thresholds", thresholds)?;
    Ok(out)
}
