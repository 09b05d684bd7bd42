//! The benchmarked shapes: the paper's three tasks (from the shipped presets) and a VLA-sized
//! stress case, with the STAC settings the daemon applies to each.

use anyhow::{Context, Result, bail};
use sentinel_core::stac::{OverlapGeometry, StacSettings};
use sentinel_core::task::TaskConfig;
use serde::{Deserialize, Serialize};

/// Name of the stress case: B = 64, h = 50, k = 25, |A| = 32 (a VLA's action chunk), no preset,
/// so the daemon scores it with the STAC defaults (median gamma, max-eig bandwidth, all dims).
pub const VLA_STRESS: &str = "vla_stress";

/// Every config name, in report order.
pub const ALL: [&str; 4] = ["pusht", "close_box", "push_chair", VLA_STRESS];

/// One benchmarked shape and its STAC settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchConfig {
    /// Config name; also the task name sent to the daemon (selecting its preset).
    pub name: String,
    /// Samples per query B.
    pub batch: usize,
    /// Chunk horizon h.
    pub horizon: usize,
    /// Executed steps k.
    pub exec: usize,
    /// Action dim |A|.
    pub action_dim: usize,
    /// Kept dims (`None`: all).
    pub mask: Option<Vec<usize>>,
    /// Kernel rules, as the daemon resolves them for the task.
    pub settings: StacSettings,
}

impl BenchConfig {
    /// The config called `name` (one of [`ALL`]).
    pub fn by_name(name: &str) -> Result<BenchConfig> {
        if name == VLA_STRESS {
            return Ok(BenchConfig {
                name: VLA_STRESS.into(),
                batch: 64,
                horizon: 50,
                exec: 25,
                action_dim: 32,
                mask: None,
                settings: StacSettings::default(),
            });
        }
        if !ALL.contains(&name) {
            bail!("unknown config {name:?}; expected one of {}", ALL.join(", "));
        }
        let task = TaskConfig::preset(name).with_context(|| format!("task preset {name}"))?;
        Ok(BenchConfig {
            name: task.name.clone(),
            batch: task.batch,
            horizon: task.h,
            exec: task.k,
            action_dim: task.action_dim,
            mask: task.stac.mask.clone(),
            settings: task.stac.settings(),
        })
    }

    /// The overlap geometry (h, k, |A|, mask).
    pub fn geometry(&self) -> Result<OverlapGeometry> {
        OverlapGeometry::new(self.horizon, self.exec, self.action_dim, self.mask.as_deref())
            .with_context(|| format!("geometry of config {}", self.name))
    }

    /// Floats of one query's batch, B x h x |A| (the check payload without extras).
    pub fn payload_len(&self) -> usize {
        self.batch * self.horizon * self.action_dim
    }

    /// The kept dims, all of them when there is no mask.
    pub fn kept_dims(&self) -> Vec<usize> {
        self.mask.clone().unwrap_or_else(|| (0..self.action_dim).collect())
    }

    /// The rules as the strings `shared/benches/stac_sklearn.py` takes (`median`, `1.0`, ...).
    pub fn rule_args(&self) -> Result<(String, String)> {
        let text = |v: serde_json::Value| match v {
            serde_json::Value::String(s) => s,
            other => other.to_string(),
        };
        Ok((
            text(serde_json::to_value(self.settings.mmd_gamma)?),
            text(serde_json::to_value(self.settings.kde_bandwidth)?),
        ))
    }

    /// `B=256 h=16 k=8 |A|=2` (with `kept` when masked).
    pub fn shape_text(&self) -> String {
        let kept = match &self.mask {
            Some(m) => format!(" ({} kept)", m.len()),
            None => String::new(),
        };
        format!("B={} h={} k={} |A|={}{kept}", self.batch, self.horizon, self.exec, self.action_dim)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn configs_have_the_issue_shapes() {
        let shape = |n: &str| {
            let c = BenchConfig::by_name(n).unwrap();
            (c.batch, c.horizon, c.exec, c.action_dim, c.kept_dims().len())
        };
        assert_eq!(shape("pusht"), (256, 16, 8, 2, 2));
        assert_eq!(shape("close_box"), (32, 16, 4, 14, 12));
        assert_eq!(shape("push_chair"), (256, 16, 4, 7, 6));
        assert_eq!(shape(VLA_STRESS), (64, 50, 25, 32, 32));
        assert!(BenchConfig::by_name("nope").is_err());
        let (g, b) = BenchConfig::by_name("close_box").unwrap().rule_args().unwrap();
        assert_eq!((g.as_str(), b.as_str()), ("inverse_dim", "1.0"));
    }
}
