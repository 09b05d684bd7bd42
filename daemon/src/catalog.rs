//! Per-task settings and calibration thresholds, as the daemon applies them to new episodes.
//!
//! Task settings come from `[tasks] dir` (`<task>.toml`, when configured: it adds tasks and
//! overrides presets), then the built-in presets (embedded in the binary, so they never depend
//! on the working directory), then the STAC defaults. Calibration files (`sentinel calibrate`) are read from
//! `[tasks] calibration_dir`; a task with one uses the STAC settings the thresholds were
//! computed with. The folder is re-read when a file changes (or on SIGHUP); episodes already
//! open keep the thresholds they began with, so one episode is judged by one calibration.
//!
//! Every file is judged on its own: a file that is not a complete, valid calibration
//! (`CalibrationFile::load`: cut short, half-written, edited, old format, a non-finite or
//! negative threshold, a missing alarm detector) is **rejected**, and the task it names (its
//! `task` key when that can still be read, else the file's stem) is left **uncalibrated**, even
//! if another file calibrates it, as is a task two valid files calibrate. Every other task is
//! served with its calibration. Rejected files are read again at every poll until they load.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};

use sentinel_core::calibration::{CalibrationFile, QuantileRule, ThresholdBand};
use sentinel_core::task::{TaskConfig, TaskError, TaskStac};

/// What a new episode of a task is scored with.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskPlan {
    /// Kernel rules, mask and alarm detectors.
    pub stac: TaskStac,
    /// The task's configured shape `(h, k, |A|)` when a task file or preset exists.
    pub shape: Option<(usize, usize, usize)>,
    /// The configured control rate, if any.
    pub rate_hz: Option<f64>,
    /// Thresholds and their comparison, when calibrated.
    pub calibration: Option<(QuantileRule, BTreeMap<String, f64>)>,
    /// Per-query threshold bands by detector name, when calibrated with `threshold = "band"`.
    pub bands: BTreeMap<String, Arc<ThresholdBand>>,
    /// Why the task is uncalibrated although a calibration file names it (rejected files).
    pub calibration_problem: Option<String>,
}

/// A calibration file in force.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadedCalibration {
    /// The file.
    pub path: PathBuf,
    /// Its content.
    pub file: CalibrationFile,
    /// When it was loaded (Unix seconds).
    pub loaded_unix_s: f64,
}

/// A calibration file that is not used.
#[derive(Debug, Clone, PartialEq)]
pub struct RejectedCalibration {
    /// The file.
    pub path: PathBuf,
    /// The task it leaves uncalibrated (its `task` key, else the file stem).
    pub task: String,
    /// Why (names the file and the problem).
    pub reason: String,
    /// Since when (Unix seconds) it is rejected for this reason.
    pub since_unix_s: f64,
}

/// What a reload found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReloadReport {
    /// Calibrated tasks now.
    pub calibrated: usize,
    /// Rejected files now.
    pub rejected: usize,
    /// Files rejected by this reload that were not rejected for the same reason before.
    pub newly_rejected: Vec<RejectedCalibration>,
    /// Whether the calibrations in force changed.
    pub changed: bool,
    /// The folder could not be listed (then no calibration is in force).
    pub folder_error: Option<String>,
}

fn unix_s(t: SystemTime) -> f64 {
    t.duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// Modification time and length of a file, to notice changes (also of a copy being written).
type Stamp = Option<(SystemTime, u64)>;

/// The task settings folder and the loaded calibrations.
#[derive(Debug)]
pub struct TaskCatalog {
    tasks_dir: Option<PathBuf>,
    calibration_dir: Option<PathBuf>,
    calibrations: HashMap<String, LoadedCalibration>,
    rejected: BTreeMap<PathBuf, RejectedCalibration>,
    /// Task -> why it is uncalibrated although a file names it.
    rejected_tasks: HashMap<String, String>,
    stamps: BTreeMap<PathBuf, Stamp>,
    folder_error: Option<String>,
}

/// The task a calibration file means to calibrate, read as leniently as possible.
fn task_named_by(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let from_table = toml::from_str::<toml::Table>(&text)
        .ok()
        .and_then(|t| t.get("task").and_then(toml::Value::as_str).map(str::to_owned));
    let from_line = || {
        text.lines().find_map(|l| {
            let rest = l.trim().strip_prefix("task")?.trim_start().strip_prefix('=')?.trim();
            let name = rest.strip_prefix('"')?.split('"').next()?;
            (!name.is_empty()).then(|| name.to_owned())
        })
    };
    from_table
        .or_else(from_line)
        .unwrap_or_else(|| path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default())
}

impl TaskCatalog {
    /// Loads every calibration file of `calibration_dir` (a missing folder holds none). Never
    /// fails: bad files are rejected one by one ([`TaskCatalog::rejected`]), the report says which.
    pub fn load(tasks_dir: Option<&Path>, calibration_dir: Option<&Path>) -> (TaskCatalog, ReloadReport) {
        let mut catalog = TaskCatalog {
            tasks_dir: tasks_dir.map(Path::to_path_buf),
            calibration_dir: calibration_dir.map(Path::to_path_buf),
            calibrations: HashMap::new(),
            rejected: BTreeMap::new(),
            rejected_tasks: HashMap::new(),
            stamps: BTreeMap::new(),
            folder_error: None,
        };
        let report = catalog.reload();
        (catalog, report)
    }

    fn scan(&self) -> Result<BTreeMap<PathBuf, Stamp>, String> {
        let mut stamps = BTreeMap::new();
        let Some(dir) = &self.calibration_dir else { return Ok(stamps) };
        let entries = match std::fs::read_dir(dir) {
            Ok(e) => e,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(stamps),
            Err(e) => return Err(format!("cannot list calibration folder {}: {e}", dir.display())),
        };
        for entry in entries.flatten() {
            let path = entry.path();
            if path.extension().is_some_and(|e| e == "toml") {
                let stamp = entry.metadata().ok().and_then(|m| Some((m.modified().ok()?, m.len())));
                stamps.insert(path, stamp);
            }
        }
        Ok(stamps)
    }

    /// Whether the folder should be read again: a calibration file was added, removed or
    /// modified since the last load, or a file is rejected (retried until it loads: a copy
    /// still being written is complete later).
    pub fn changed(&self) -> bool {
        !self.rejected.is_empty()
            || self.folder_error.is_some()
            || self.scan().map(|s| s != self.stamps).unwrap_or(false)
    }

    /// Re-reads the calibration folder: every valid file is in force, every other one rejected.
    pub fn reload(&mut self) -> ReloadReport {
        let now = unix_s(SystemTime::now());
        let stamps = match self.scan() {
            Ok(s) => s,
            Err(e) => {
                let changed = !self.calibrations.is_empty() || self.folder_error.as_ref() != Some(&e);
                self.calibrations.clear();
                self.rejected.clear();
                self.rejected_tasks.clear();
                self.stamps.clear();
                self.folder_error = Some(e.clone());
                return ReloadReport { changed, folder_error: Some(e), ..ReloadReport::default() };
            }
        };
        let mut valid: HashMap<String, Vec<(PathBuf, CalibrationFile)>> = HashMap::new();
        let mut rejected: BTreeMap<PathBuf, (String, String)> = BTreeMap::new();
        for path in stamps.keys() {
            match CalibrationFile::load(path) {
                Ok(file) => valid.entry(file.task.clone()).or_default().push((path.clone(), file)),
                Err(e) => {
                    rejected.insert(path.clone(), (task_named_by(path), e.to_string()));
                }
            }
        }
        for (task, files) in &valid {
            if files.len() > 1 {
                let names: Vec<String> = files.iter().map(|(p, _)| p.display().to_string()).collect();
                let reason = format!("calibration files {} all calibrate task {task:?}", names.join(", "));
                for (p, _) in files {
                    rejected.insert(p.clone(), (task.clone(), reason.clone()));
                }
            }
        }
        let mut rejected_tasks = HashMap::new();
        for (task, reason) in rejected.values() {
            rejected_tasks.entry(task.clone()).or_insert_with(|| reason.clone());
        }
        let mut calibrations = HashMap::new();
        for (task, mut files) in valid {
            if files.len() != 1 || rejected_tasks.contains_key(&task) {
                continue;
            }
            let (path, file) = files.pop().expect("one");
            let loaded_unix_s = match self.calibrations.get(&task) {
                Some(old) if old.path == path && old.file == file => old.loaded_unix_s,
                _ => now,
            };
            calibrations.insert(task, LoadedCalibration { path, file, loaded_unix_s });
        }
        let mut newly_rejected = Vec::new();
        let rejected: BTreeMap<PathBuf, RejectedCalibration> = rejected
            .into_iter()
            .map(|(path, (task, reason))| {
                let r = match self.rejected.get(&path) {
                    Some(old) if old.reason == reason && old.task == task => old.clone(),
                    _ => {
                        let r = RejectedCalibration { path: path.clone(), task, reason, since_unix_s: now };
                        newly_rejected.push(r.clone());
                        r
                    }
                };
                (path, r)
            })
            .collect();
        let changed = calibrations != self.calibrations || self.folder_error.is_some();
        self.calibrations = calibrations;
        self.rejected = rejected;
        self.rejected_tasks = rejected_tasks;
        self.stamps = stamps;
        self.folder_error = None;
        ReloadReport {
            calibrated: self.calibrations.len(),
            rejected: self.rejected.len(),
            newly_rejected,
            changed,
            folder_error: None,
        }
    }

    /// The task's settings file or preset, if any.
    fn task_config(&self, task: &str) -> Result<Option<TaskConfig>, TaskError> {
        if let Some(dir) = &self.tasks_dir {
            let path = dir.join(format!("{task}.toml"));
            if path.is_file() {
                return TaskConfig::load(&path).map(Some);
            }
        }
        match TaskConfig::preset(task) {
            Ok(c) => Ok(Some(c)),
            Err(TaskError::UnknownPreset { .. }) => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// How a new episode of `task` is scored.
    pub fn plan(&self, task: &str) -> Result<TaskPlan, TaskError> {
        let config = self.task_config(task)?;
        let shape = config.as_ref().map(|c| (c.h, c.k, c.action_dim));
        let rate_hz = config.as_ref().map(|c| c.rate_hz);
        let calibration = self.calibrations.get(task).map(|c| &c.file);
        let stac = match (calibration, &config) {
            // Thresholds only hold for the settings they were computed with.
            (Some(f), _) => f.stac.clone(),
            (None, Some(c)) => c.stac.clone(),
            (None, None) => TaskStac::default(),
        };
        Ok(TaskPlan {
            stac,
            shape,
            rate_hz,
            calibration: calibration.map(|f| (f.quantile, f.thresholds.clone())),
            bands: calibration
                .map(|f| f.bands.iter().map(|(d, b)| (d.clone(), Arc::new(b.clone()))).collect())
                .unwrap_or_default(),
            calibration_problem: self.rejected_tasks.get(task).cloned(),
        })
    }

    /// Number of calibrated tasks.
    pub fn calibrated_tasks(&self) -> usize {
        self.calibrations.len()
    }

    /// The calibrations in force, by task name.
    pub fn calibrations(&self) -> impl Iterator<Item = (&str, &LoadedCalibration)> {
        let mut all: Vec<_> = self.calibrations.iter().map(|(t, c)| (t.as_str(), c)).collect();
        all.sort_by(|a, b| a.0.cmp(b.0));
        all.into_iter()
    }

    /// The rejected calibration files.
    pub fn rejected(&self) -> impl Iterator<Item = &RejectedCalibration> {
        self.rejected.values()
    }

    /// The calibration folder, when configured.
    pub fn calibration_dir(&self) -> Option<&Path> {
        self.calibration_dir.as_deref()
    }

    /// Why the calibration folder could not be listed, if it could not.
    pub fn folder_error(&self) -> Option<&str> {
        self.folder_error.as_deref()
    }

    /// The calibrations for `STATUS_DETAIL` (`docs/wire.md`): the folder, the tasks in force
    /// and the rejected files.
    pub fn status_json(&self) -> serde_json::Value {
        let calibrated: Vec<serde_json::Value> = self
            .calibrations()
            .map(|(task, c)| {
                serde_json::json!({
                    "task": task,
                    "file": c.path.display().to_string(),
                    "quantile": c.file.quantile.to_string(),
                    "delta": c.file.delta,
                    "episodes": c.file.episodes,
                    "alarm": c.file.stac.alarm,
                    "thresholds": c.file.thresholds,
                    "threshold": c.file.threshold.to_string(),
                    "loaded_unix_s": c.loaded_unix_s,
                })
            })
            .collect();
        let rejected: Vec<serde_json::Value> = self
            .rejected()
            .map(|r| {
                serde_json::json!({
                    "task": r.task,
                    "file": r.path.display().to_string(),
                    "reason": r.reason,
                    "since_unix_s": r.since_unix_s,
                })
            })
            .collect();
        serde_json::json!({
            "dir": self.calibration_dir.as_ref().map(|d| d.display().to_string()),
            "folder_error": self.folder_error,
            "calibrated": calibrated,
            "rejected": rejected,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn calibration(task: &str, threshold: f64) -> CalibrationFile {
        CalibrationFile::constant(task, [("stac_mmd", threshold), ("output_variance", 0.25)])
    }

    fn calibrated(c: &TaskCatalog, task: &str) -> Option<f64> {
        c.plan(task).unwrap().calibration.map(|(_, t)| t["stac_mmd"])
    }

    #[test]
    fn presets_defaults_calibrations_and_reload() {
        let dir = tempfile::tempdir().unwrap();
        let (mut c, report) = TaskCatalog::load(None, Some(dir.path()));
        assert_eq!((report.calibrated, report.rejected), (0, 0));
        let p = c.plan("pusht").unwrap();
        assert_eq!(p.shape, Some((16, 8, 2)));
        assert!(p.calibration.is_none() && p.calibration_problem.is_none());
        let unknown = c.plan("my_robot").unwrap();
        assert_eq!((unknown.shape, unknown.stac.alarm.clone()), (None, vec!["stac_mmd".to_string()]));
        assert!(!c.changed());
        calibration("pusht", 1.5).save(&dir.path().join("pusht.toml")).unwrap();
        assert!(c.changed());
        let report = c.reload();
        assert!(report.changed && report.calibrated == 1);
        let (rule, thresholds) = c.plan("pusht").unwrap().calibration.unwrap();
        assert_eq!((rule, thresholds["stac_mmd"]), (QuantileRule::Conformal, 1.5));
        assert!(!c.changed());
        // A second valid file for the same task: neither is used, both are reported.
        calibration("pusht", 2.5).save(&dir.path().join("pusht-2.toml")).unwrap();
        let report = c.reload();
        assert_eq!((report.calibrated, report.rejected, report.newly_rejected.len()), (0, 2, 2));
        assert!(calibrated(&c, "pusht").is_none());
        assert!(c.plan("pusht").unwrap().calibration_problem.unwrap().contains("all calibrate task \"pusht\""));
        std::fs::remove_file(dir.path().join("pusht-2.toml")).unwrap();
        assert_eq!(c.reload().calibrated, 1);
        let status = c.status_json();
        assert_eq!(status["calibrated"][0]["thresholds"]["stac_mmd"], 1.5);
        assert_eq!(status["rejected"].as_array().unwrap().len(), 0);
    }

    /// Every way a file can be incomplete or wrong, at start and at reload: the task it names
    /// is uncalibrated and says why, the other task stays calibrated.
    #[test]
    fn bad_files_leave_their_task_uncalibrated_and_others_served() {
        let good = calibration("pusht", 1.5).to_toml();
        let mut bad: Vec<(String, String)> = Vec::new();
        // Cut at every line boundary (the final newline alone may go).
        let mut at = 0;
        for line in good.split_inclusive('\n') {
            if at + line.len() < good.len() {
                bad.push((format!("cut after {at} bytes"), good[..at + line.len()].to_string()));
            }
            at += line.len();
        }
        bad.push(("empty".into(), String::new()));
        let body = |f: &CalibrationFile| toml::to_string(f).unwrap();
        let mut negative = calibration("pusht", -1.0);
        negative.thresholds.insert("output_variance".into(), 0.1);
        bad.push(("negative".into(), sentinel_core::calibration::seal(&body(&negative))));
        for v in [f64::INFINITY, f64::NAN] {
            bad.push((format!("{v}"), sentinel_core::calibration::seal(&body(&calibration("pusht", v)))));
        }
        let mut missing = calibration("pusht", 1.0);
        missing.thresholds.remove("stac_mmd");
        bad.push(("missing alarm detector".into(), sentinel_core::calibration::seal(&body(&missing))));
        bad.push(("edited".into(), good.replace("1.5", "0.1")));
        bad.push(("old format".into(), body(&calibration("pusht", 1.5)).replace(".v2", ".v1")));
        assert!(bad.len() > 15, "{}", bad.len());

        for (what, text) in &bad {
            // At start.
            let dir = tempfile::tempdir().unwrap();
            calibration("close_box", 0.75).save(&dir.path().join("close_box.toml")).unwrap();
            std::fs::write(dir.path().join("pusht.toml"), text).unwrap();
            let (mut c, report) = TaskCatalog::load(None, Some(dir.path()));
            assert_eq!((report.calibrated, report.rejected), (1, 1), "{what}");
            assert!(report.newly_rejected[0].reason.contains("pusht.toml"), "{what}");
            assert_eq!(report.newly_rejected[0].task, "pusht", "{what}");
            assert_eq!(calibrated(&c, "pusht"), None, "{what}: accepted at start");
            assert!(c.plan("pusht").unwrap().calibration_problem.is_some(), "{what}");
            assert_eq!(calibrated(&c, "close_box"), Some(0.75), "{what}");
            // Fixed: loaded at the next poll (rejected files are retried).
            std::fs::write(dir.path().join("pusht.toml"), &good).unwrap();
            assert!(c.changed());
            assert_eq!(c.reload().calibrated, 2, "{what}");
            assert_eq!(calibrated(&c, "pusht"), Some(1.5), "{what}");
            // Broken again at reload: uncalibrated again, the other task still served.
            std::fs::write(dir.path().join("pusht.toml"), text).unwrap();
            let report = c.reload();
            assert_eq!((report.calibrated, report.newly_rejected.len()), (1, 1), "{what}");
            assert_eq!(calibrated(&c, "pusht"), None, "{what}: accepted at reload");
            assert_eq!(calibrated(&c, "close_box"), Some(0.75), "{what}");
            // Reported once, not at every retry.
            assert!(c.changed());
            assert!(c.reload().newly_rejected.is_empty(), "{what}");
            assert_eq!(c.status_json()["rejected"][0]["task"], "pusht", "{what}");
        }
    }

    /// A copy written in pieces by a non-atomic writer is never loaded half-way.
    #[test]
    fn half_written_copy_is_never_loaded() {
        let dir = tempfile::tempdir().unwrap();
        let text = calibration("pusht", 1.5).to_toml();
        let path = dir.path().join("pusht.toml");
        std::fs::write(&path, "").unwrap();
        let (mut c, _) = TaskCatalog::load(None, Some(dir.path()));
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new().append(true).open(&path).unwrap();
        for chunk in text.as_bytes().chunks(7) {
            assert!(c.changed());
            c.reload();
            assert_eq!(calibrated(&c, "pusht"), None);
            f.write_all(chunk).unwrap();
            f.flush().unwrap();
        }
        assert!(c.changed());
        c.reload();
        assert_eq!(calibrated(&c, "pusht"), Some(1.5));
        assert_eq!(c.rejected().count(), 0);
    }

    #[test]
    fn task_files_override_presets() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("pusht.toml"),
            "name = \"pusht\"\nh = 10\nk = 5\naction_dim = 3\nrate_hz = 5.0\nbatch = 8\n",
        )
        .unwrap();
        let (c, _) = TaskCatalog::load(Some(dir.path()), None);
        assert_eq!(c.plan("pusht").unwrap().shape, Some((10, 5, 3)));
        assert_eq!(c.plan("close_box").unwrap().shape, Some((16, 4, 14)));
    }
}
