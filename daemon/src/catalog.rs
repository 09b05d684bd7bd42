//! Per-task settings and calibration thresholds, as the daemon applies them to new episodes.
//!
//! Task settings come from `[tasks] dir` (`<task>.toml`), then the built-in presets, then
//! the STAC defaults. Calibration files (`sentinel calibrate`) are read from
//! `[tasks] calibration_dir`; a task with one uses the STAC settings the thresholds were
//! computed with. The folder is re-read when a file changes (or on SIGHUP); episodes already
//! open keep the thresholds they began with, so one episode is judged by one calibration.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use sentinel_core::calibration::{CalibrationFile, QuantileRule};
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
}

/// Why the catalog could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum CatalogError {
    /// A calibration folder that cannot be listed.
    #[error("cannot list calibration folder {path}: {source}")]
    List {
        /// The folder.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A bad calibration file.
    #[error(transparent)]
    Calibration(#[from] sentinel_core::calibration::CalibrationError),
    /// Two files calibrate the same task.
    #[error("calibration files {first} and {second} both calibrate task {task:?}")]
    Duplicate {
        /// The task.
        task: String,
        /// One file.
        first: PathBuf,
        /// The other.
        second: PathBuf,
    },
}

/// The task settings folder and the loaded calibrations.
#[derive(Debug)]
pub struct TaskCatalog {
    tasks_dir: Option<PathBuf>,
    calibration_dir: Option<PathBuf>,
    calibrations: HashMap<String, (PathBuf, CalibrationFile)>,
    stamps: BTreeMap<PathBuf, Option<SystemTime>>,
}

impl TaskCatalog {
    /// Loads every calibration file of `calibration_dir` (a missing folder holds none).
    pub fn load(tasks_dir: Option<&Path>, calibration_dir: Option<&Path>) -> Result<TaskCatalog, CatalogError> {
        let mut catalog = TaskCatalog {
            tasks_dir: tasks_dir.map(Path::to_path_buf),
            calibration_dir: calibration_dir.map(Path::to_path_buf),
            calibrations: HashMap::new(),
            stamps: BTreeMap::new(),
        };
        catalog.reload()?;
        Ok(catalog)
    }

    fn scan(&self) -> Result<BTreeMap<PathBuf, Option<SystemTime>>, CatalogError> {
        let mut stamps = BTreeMap::new();
        let Some(dir) = &self.calibration_dir else { return Ok(stamps) };
        let entries = match std::fs::read_dir(dir) {
            Ok(e) => e,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(stamps),
            Err(source) => return Err(CatalogError::List { path: dir.clone(), source }),
        };
        for entry in entries.flatten() {
            let path = entry.path();
            if path.extension().is_some_and(|e| e == "toml") {
                stamps.insert(path, entry.metadata().and_then(|m| m.modified()).ok());
            }
        }
        Ok(stamps)
    }

    /// Whether a calibration file was added, removed or modified since the last load.
    pub fn changed(&self) -> bool {
        self.scan().map(|s| s != self.stamps).unwrap_or(false)
    }

    /// Re-reads the calibration folder. On error the previous calibrations stay in force.
    pub fn reload(&mut self) -> Result<usize, CatalogError> {
        let stamps = self.scan()?;
        let mut calibrations: HashMap<String, (PathBuf, CalibrationFile)> = HashMap::new();
        for path in stamps.keys() {
            let file = CalibrationFile::load(path)?;
            if let Some((first, _)) = calibrations.get(&file.task) {
                return Err(CatalogError::Duplicate { task: file.task, first: first.clone(), second: path.clone() });
            }
            calibrations.insert(file.task.clone(), (path.clone(), file));
        }
        self.calibrations = calibrations;
        self.stamps = stamps;
        Ok(self.calibrations.len())
    }

    /// Remembers the current stamps without reloading (after a failed reload, so the same
    /// broken file is reported once, not at every scan).
    pub fn accept_current_stamps(&mut self) {
        if let Ok(s) = self.scan() {
            self.stamps = s;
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
        let calibration = self.calibrations.get(task).map(|(_, f)| f);
        let stac = match (calibration, &config) {
            // Thresholds only hold for the settings they were computed with.
            (Some(f), _) => f.stac.clone(),
            (None, Some(c)) => c.stac.clone(),
            (None, None) => TaskStac::default(),
        };
        Ok(TaskPlan { stac, shape, rate_hz, calibration: calibration.map(|f| (f.quantile, f.thresholds.clone())) })
    }

    /// Number of calibrated tasks.
    pub fn calibrated_tasks(&self) -> usize {
        self.calibrations.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CAL: &str = r#"format = "sentinel.calibration.v1"
task = "pusht"
delta = 0.05
quantile = "conformal"
episodes = 50
[stac]
mmd_gamma = "median"
kde_bandwidth = "max_eig"
alarm = ["stac_mmd"]
[thresholds]
stac_mmd = 1.5
"#;

    #[test]
    fn presets_defaults_calibrations_and_reload() {
        let dir = tempfile::tempdir().unwrap();
        let mut c = TaskCatalog::load(None, Some(dir.path())).unwrap();
        let p = c.plan("pusht").unwrap();
        assert_eq!(p.shape, Some((16, 8, 2)));
        assert!(p.calibration.is_none());
        let unknown = c.plan("my_robot").unwrap();
        assert_eq!((unknown.shape, unknown.stac.alarm.clone()), (None, vec!["stac_mmd".to_string()]));
        assert!(!c.changed());
        std::fs::write(dir.path().join("pusht.toml"), CAL).unwrap();
        assert!(c.changed());
        assert_eq!(c.reload().unwrap(), 1);
        let (rule, thresholds) = c.plan("pusht").unwrap().calibration.unwrap();
        assert_eq!((rule, thresholds["stac_mmd"]), (QuantileRule::Conformal, 1.5));
        std::fs::write(dir.path().join("broken.toml"), "format = 3").unwrap();
        let err = c.reload().unwrap_err().to_string();
        assert!(err.contains("broken.toml"), "{err}");
        assert!(c.plan("pusht").unwrap().calibration.is_some(), "a failed reload keeps the old calibrations");
    }

    #[test]
    fn task_files_override_presets() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("pusht.toml"),
            "name = \"pusht\"\nh = 10\nk = 5\naction_dim = 3\nrate_hz = 5.0\nbatch = 8\n",
        )
        .unwrap();
        let c = TaskCatalog::load(Some(dir.path()), None).unwrap();
        assert_eq!(c.plan("pusht").unwrap().shape, Some((10, 5, 3)));
        assert_eq!(c.plan("close_box").unwrap().shape, Some((16, 4, 14)));
    }
}
