//! STAC settings from flags, a task file or a preset, resolved once per run.

use std::path::PathBuf;

use anyhow::{Result, bail};
use sentinel_core::episode::EpisodeMeta;
use sentinel_core::score::ScoreOptions;
use sentinel_core::stac::{BandwidthRule, GammaRule};
use sentinel_core::task::{TaskConfig, TaskError, TaskStac};

/// Flags that choose how episodes are scored. Flags override the task file's values.
#[derive(Debug, Clone, clap::Args)]
pub struct StacArgs {
    /// Task preset: pusht, close_box or push_chair (the paper's settings).
    #[arg(long, value_name = "NAME", conflicts_with = "config")]
    pub task: Option<String>,
    /// Task file (TOML, see config/tasks/).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// MMD kernel scale: inverse_dim, median, max_eig or a number [default: median].
    #[arg(long, value_name = "RULE")]
    pub mmd_gamma: Option<GammaRule>,
    /// KDE bandwidth: max_eig or a number [default: max_eig].
    #[arg(long, value_name = "RULE")]
    pub kde_bandwidth: Option<BandwidthRule>,
    /// Kept action dims, e.g. 1,2,3 [default: all].
    #[arg(long, value_name = "DIMS", value_delimiter = ',', num_args = 1..)]
    pub mask: Option<Vec<usize>>,
    /// Compare B of the stored samples per query, drawn without replacement
    /// [default: the task's batch with a task, else all stored samples].
    #[arg(long, value_name = "B")]
    pub samples: Option<usize>,
    /// Seed of the sub-sampling.
    #[arg(long, value_name = "S", default_value_t = 0)]
    pub seed: u64,
}

/// What the flags resolve to.
#[derive(Debug, Clone)]
pub struct Setup {
    /// The task file or preset, if one was named.
    pub task: Option<TaskConfig>,
    /// Whether the task is the preset named by the scored episode (no `--task`/`--config`).
    pub from_episode: bool,
    /// The STAC settings written to calibration files.
    pub stac: TaskStac,
    /// Samples compared per query, when fixed.
    pub samples: Option<usize>,
    /// Seed of the sub-sampling.
    pub seed: u64,
}

impl StacArgs {
    /// Resolves presets, files and flags.
    pub fn resolve(&self) -> Result<Setup> {
        let task = match (&self.task, &self.config) {
            (Some(name), _) => Some(TaskConfig::preset(name)?),
            (None, Some(path)) => Some(TaskConfig::load(path)?),
            (None, None) => None,
        };
        self.resolve_with(task, false)
    }

    /// Resolves the settings for scoring one episode: `--task` or `--config` when given, else
    /// the preset named by the episode's `task` when there is one and it has the episode's
    /// (h, k, action_dim), else the built-in defaults; flags override either way. An episode's
    /// preset whose `batch` exceeds the `stored` samples per query compares all of them (unless
    /// `--samples` says otherwise). The note says what of the episode's preset was not used.
    pub fn resolve_for_episode(&self, meta: &EpisodeMeta, stored: usize) -> Result<(Setup, Option<String>)> {
        if self.task.is_some() || self.config.is_some() {
            return Ok((self.resolve()?, None));
        }
        let preset = match TaskConfig::preset(&meta.task) {
            Ok(preset) => preset,
            Err(TaskError::UnknownPreset { .. }) => return Ok((self.resolve_with(None, false)?, None)),
            Err(e) => return Err(e.into()),
        };
        let (want, got) = ((preset.h, preset.k, preset.action_dim), (meta.h, meta.k, meta.action_dim));
        if want != got {
            let note = format!(
                "episode.json names task {:?}, but its (h, k, action_dim) = {got:?} are not the preset's {want:?}: \
                 using the built-in defaults",
                meta.task
            );
            return Ok((self.resolve_with(None, false)?, Some(note)));
        }
        let mut note = None;
        let mut setup = self.resolve_with(Some(preset), true)?;
        if self.samples.is_none()
            && let Some(b) = setup.samples.filter(|&b| b > stored)
        {
            note = Some(format!(
                "task {:?} compares {b} samples per query, the episode stores {stored}: comparing all of them",
                meta.task
            ));
            setup.samples = None;
        }
        Ok((setup, note))
    }

    fn resolve_with(&self, task: Option<TaskConfig>, from_episode: bool) -> Result<Setup> {
        let mut stac = task.as_ref().map(|t| t.stac.clone()).unwrap_or_default();
        if let Some(g) = self.mmd_gamma {
            stac.mmd_gamma = g;
        }
        if let Some(b) = self.kde_bandwidth {
            stac.kde_bandwidth = b;
        }
        if let Some(mask) = &self.mask {
            stac.mask = Some(mask.clone());
        }
        if let Some(t) = &task {
            // Re-check the geometry with an overriding mask.
            let mut checked = t.clone();
            checked.stac = stac.clone();
            checked.validate().map_err(|(key, problem)| anyhow::anyhow!("--mask / task key `{key}`: {problem}"))?;
        }
        let samples = self.samples.or(task.as_ref().map(|t| t.batch));
        if samples == Some(0) {
            bail!("--samples must be at least 1");
        }
        Ok(Setup { task, from_episode, stac, samples, seed: self.seed })
    }
}

impl Setup {
    /// A setup from a calibration file's recorded settings.
    pub fn from_calibration(file: &sentinel_core::calibration::CalibrationFile) -> Self {
        Setup {
            task: None,
            from_episode: false,
            stac: file.stac.clone(),
            samples: file.samples,
            seed: file.seed.unwrap_or(0),
        }
    }

    /// The scoring options.
    pub fn options(&self) -> ScoreOptions {
        ScoreOptions {
            settings: self.stac.settings(),
            mask: self.stac.mask.clone(),
            samples: self.samples,
            seed: self.seed,
        }
    }

    /// Checks that an episode has the task's shape.
    pub fn check_episode(&self, meta: &EpisodeMeta) -> Result<()> {
        if let Some(t) = &self.task {
            let (want, got) = ((t.h, t.k, t.action_dim), (meta.h, meta.k, meta.action_dim));
            if want != got {
                bail!("episode.json: (h, k, action_dim) = {got:?}, but task {:?} has {want:?}", t.name);
            }
        }
        Ok(())
    }

    /// A one-line description of the settings.
    pub fn describe(&self) -> String {
        let mask = match &self.stac.mask {
            Some(m) => format!("{m:?}"),
            None => "all dims".into(),
        };
        let samples = match self.samples {
            Some(b) => format!("{b} samples per query (seed {})", self.seed),
            None => "all stored samples".into(),
        };
        let task = match &self.task {
            Some(t) if self.from_episode => format!("task {} (the preset named by episode.json), ", t.name),
            Some(t) => format!("task {}, ", t.name),
            None => String::new(),
        };
        format!(
            "{task}mmd_gamma = {}, kde_bandwidth = {}, mask = {mask}, {samples}",
            self.stac.mmd_gamma, self.stac.kde_bandwidth
        )
    }
}
