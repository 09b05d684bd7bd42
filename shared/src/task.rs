//! Per-task settings as TOML data (`config/tasks/*.toml`), validated once at load.
//!
//! ```toml
//! name = "pusht"
//! h = 16
//! k = 8
//! action_dim = 2
//! rate_hz = 10.0
//! batch = 256
//! [stac]
//! mmd_gamma = "median"
//! kde_bandwidth = "max_eig"
//! mask = [0, 1]          # optional; kept action dims
//! alarm = ["stac_mmd"]   # detectors that raise the alarm (default: stac_mmd)
//! ```
//!
//! The paper's three domains ship as presets ([`TaskConfig::preset`]).

use std::fs;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::config_file::ConfigFileError;
use crate::score::Detector;
use crate::stac::{BandwidthRule, GammaRule, GeometryError, OverlapGeometry, StacSettings};

/// The presets shipped in `config/tasks/`, embedded in the binary.
pub const PRESETS: [(&str, &str); 3] = [
    ("pusht", include_str!("../../config/tasks/pusht.toml")),
    ("close_box", include_str!("../../config/tasks/close_box.toml")),
    ("push_chair", include_str!("../../config/tasks/push_chair.toml")),
];

/// The alarm name of the VLM task-progress monitor (run by the daemon, not offline).
pub const VLM_ALARM: &str = "vlm";

/// One task's shapes, rate and STAC settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskConfig {
    /// Task name, matched against episodes' `task`.
    pub name: String,
    /// Prediction horizon `h`.
    pub h: usize,
    /// Execution horizon `k`, `1 <= k < h`.
    pub k: usize,
    /// Dims per action `|A|`, before the mask.
    pub action_dim: usize,
    /// Control rate in Hz.
    pub rate_hz: f64,
    /// Samples per query `B` STAC compares.
    pub batch: usize,
    /// STAC settings.
    #[serde(default)]
    pub stac: TaskStac,
}

/// The STAC part of a task: kernel rules, mask and which detectors raise the alarm. Every key
/// has a default ([`TaskStac::default`]), as in every config file of the project: serde
/// data whose defaults live in `impl Default`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TaskStac {
    /// MMD kernel scale rule.
    pub mmd_gamma: GammaRule,
    /// KDE bandwidth rule.
    pub kde_bandwidth: BandwidthRule,
    /// Kept action dims (`None`: all).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mask: Option<Vec<usize>>,
    /// Detector names whose alarm is the task's alarm.
    pub alarm: Vec<String>,
}

impl Default for TaskStac {
    /// The STAC defaults' rules, every dim kept, the MMD detector's alarm.
    fn default() -> Self {
        let stac = StacSettings::default();
        Self {
            mmd_gamma: stac.mmd_gamma,
            kde_bandwidth: stac.kde_bandwidth,
            mask: None,
            alarm: vec![Detector::StacMmd.to_string()],
        }
    }
}

impl TaskStac {
    /// The kernel settings for [`crate::stac::StacWorkspace`].
    pub fn settings(&self) -> StacSettings {
        StacSettings { mmd_gamma: self.mmd_gamma, kde_bandwidth: self.kde_bandwidth }
    }

    /// Checks the alarm names (mask is checked against a geometry by [`TaskConfig::validate`]).
    pub fn validate_alarm(&self) -> Result<(), (String, String)> {
        for name in &self.alarm {
            if name != VLM_ALARM && name.parse::<Detector>().is_err() {
                return Err((
                    "stac.alarm".into(),
                    format!(
                        "unknown detector {name:?}; expected one of {}, scalar_<name> or vlm",
                        Detector::FIXED_NAMES.join(", ")
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// Why a task file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum TaskError {
    /// The file cannot be read, is not valid TOML, or a key has an invalid value.
    #[error(transparent)]
    File(#[from] ConfigFileError),
    /// No preset of that name.
    #[error("no task preset named {name:?}; presets: {}", PRESETS.map(|p| p.0).join(", "))]
    UnknownPreset { name: String },
}

impl TaskConfig {
    /// Reads and validates a task file.
    pub fn load(path: &Path) -> Result<Self, TaskError> {
        let text = fs::read_to_string(path).map_err(|cause| ConfigFileError::read(path, cause))?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// One of the presets shipped in `config/tasks/` (`pusht`, `close_box`, `push_chair`).
    pub fn preset(name: &str) -> Result<Self, TaskError> {
        let (_, text) =
            PRESETS.iter().find(|(n, _)| *n == name).ok_or_else(|| TaskError::UnknownPreset { name: name.into() })?;
        Self::from_toml(text, &format!("preset {name}"))
    }

    /// Parses and validates TOML text; `source_name` names it in errors.
    pub fn from_toml(text: &str, source_name: &str) -> Result<Self, TaskError> {
        let config: TaskConfig = toml::from_str(text).map_err(|e| ConfigFileError::toml(source_name, e))?;
        config.validate().map_err(|(key, problem)| ConfigFileError::invalid(source_name, key, problem))?;
        Ok(config)
    }

    /// Checks every value; the error is `(key, problem)`.
    pub fn validate(&self) -> Result<(), (String, String)> {
        if self.name.trim().is_empty() {
            return Err(("name".into(), "must not be empty".into()));
        }
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0) {
            return Err(("rate_hz".into(), format!("{} is not a positive number", self.rate_hz)));
        }
        if self.batch < 2 {
            return Err(("batch".into(), format!("{} samples per query; STAC needs at least 2", self.batch)));
        }
        self.try_geometry().map_err(|e| {
            let key = match e {
                GeometryError::Horizons { .. } => "k",
                GeometryError::NoActionDims => "action_dim",
                GeometryError::Mask { .. } => "stac.mask",
            };
            (key.to_string(), e.to_string())
        })?;
        self.stac.validate_alarm()
    }

    fn try_geometry(&self) -> Result<OverlapGeometry, GeometryError> {
        OverlapGeometry::new(self.h, self.k, self.action_dim, self.stac.mask.as_deref())
    }

    /// The overlap geometry of this task.
    ///
    /// # Panics
    /// If the fields were changed after loading into an invalid geometry (loading validates it).
    pub fn geometry(&self) -> OverlapGeometry {
        self.try_geometry().expect("task geometry is validated at load")
    }

    /// The TOML text of this configuration.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a task config always serialises")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_match_the_paper() {
        let p = TaskConfig::preset("pusht").unwrap();
        assert_eq!((p.batch, p.h, p.k, p.action_dim, p.geometry().dim()), (256, 16, 8, 2, 16));
        assert_eq!(
            p.stac.settings(),
            StacSettings { mmd_gamma: GammaRule::Median, kde_bandwidth: BandwidthRule::MaxEig }
        );
        let c = TaskConfig::preset("close_box").unwrap();
        assert_eq!((c.batch, c.h, c.k, c.action_dim, c.geometry().dim()), (32, 16, 4, 14, 144));
        assert_eq!(c.stac.mmd_gamma, GammaRule::InverseDim);
        assert_eq!(c.stac.kde_bandwidth, BandwidthRule::Fixed(1.0));
        assert!(!c.geometry().kept().contains(&0) && !c.geometry().kept().contains(&7));
        let r = TaskConfig::preset("push_chair").unwrap();
        assert_eq!((r.batch, r.h, r.k, r.action_dim, r.geometry().dim(), r.rate_hz), (256, 16, 4, 7, 72, 3.0));
        assert_eq!(r.stac.alarm, vec!["stac_kl_reverse".to_string()]);
        assert!(TaskConfig::preset("pushT").is_err());
    }

    #[test]
    fn round_trips_through_toml() {
        let c = TaskConfig::preset("close_box").unwrap();
        assert_eq!(TaskConfig::from_toml(&c.to_toml(), "x").unwrap(), c);
    }

    #[test]
    fn errors_name_the_key() {
        let base = TaskConfig::preset("pusht").unwrap().to_toml();
        let cases = [
            (base.replace("k = 8", "k = 16"), "`k`"),
            (base.replace("batch = 256", "batch = 256\nbatchsize = 3"), "batchsize"),
            (base.replace("mmd_gamma = \"median\"", "mmd_gamma = \"mean\""), "mmd_gamma"),
            (base.replace("kde_bandwidth = \"max_eig\"", "kde_bandwidth = \"max_eig\"\nmask = [0, 2]"), "stac.mask"),
            (base.replace("[\"stac_mmd\"]", "[\"stac_mdm\"]"), "stac.alarm"),
            (base.replace("rate_hz = 10.0", "rate_hz = -1.0"), "rate_hz"),
            (base.replace("h = 16", "h = \"16\""), "h"),
        ];
        for (text, needle) in cases {
            let msg = TaskConfig::from_toml(&text, "t.toml").unwrap_err().to_string();
            assert!(msg.contains(needle) && msg.contains("t.toml"), "{needle}: {msg}");
        }
    }
}
