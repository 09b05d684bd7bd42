//! How the kernel scale of each distance is chosen: data, read from TOML or flags.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// How the RBF scale `gamma` of the MMD kernel `exp(-gamma ||x - y||^2)` is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RuleRepr", into = "RuleRepr")]
pub enum GammaRule {
    /// `1 / D`, D the flattened overlap dimension (the reference's default for Close Box).
    InverseDim,
    /// `1 / (2 median)` of the pooled nonzero squared pairwise distances (PushT, real robot).
    Median,
    /// `1 / lambda_max(cov(pooled))`, covariance with ddof = 1.
    MaxEig,
    /// A fixed value.
    Fixed(f64),
}

/// How the Gaussian KDE bandwidth `bw` (kernel `exp(-||x - y||^2 / (2 bw^2))`) is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RuleRepr", into = "RuleRepr")]
pub enum BandwidthRule {
    /// `sqrt(lambda_max(cov(pooled)))`, covariance with ddof = 1.
    MaxEig,
    /// A fixed value (the paper uses 1.0 on Close Box).
    Fixed(f64),
}

/// The kernel settings of one STAC evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StacSettings {
    /// MMD kernel scale.
    pub mmd_gamma: GammaRule,
    /// KDE bandwidth shared by both densities of the KL estimates.
    pub kde_bandwidth: BandwidthRule,
}

impl Default for StacSettings {
    /// The PushT settings of the paper: MMD with the median rule, KDE with `max_eig`.
    fn default() -> Self {
        Self { mmd_gamma: GammaRule::Median, kde_bandwidth: BandwidthRule::MaxEig }
    }
}

impl StacSettings {
    /// Whether either rule needs the top eigenvalue of the pooled covariance.
    pub fn needs_max_eig(&self) -> bool {
        matches!(self.mmd_gamma, GammaRule::MaxEig) || matches!(self.kde_bandwidth, BandwidthRule::MaxEig)
    }
}

/// A rule that was neither a known name nor a positive finite number.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid {kind} rule {value:?}: expected {expected}")]
pub struct RuleError {
    kind: &'static str,
    value: String,
    expected: &'static str,
}

#[derive(Serialize, Deserialize)]
#[serde(untagged)]
enum RuleRepr {
    Name(String),
    Value(f64),
}

fn positive(kind: &'static str, expected: &'static str, v: f64) -> Result<f64, RuleError> {
    if v.is_finite() && v > 0.0 { Ok(v) } else { Err(RuleError { kind, value: v.to_string(), expected }) }
}

const GAMMA_EXPECTED: &str = "\"inverse_dim\", \"median\", \"max_eig\" or a positive number";
const BANDWIDTH_EXPECTED: &str = "\"max_eig\" or a positive number";

impl TryFrom<RuleRepr> for GammaRule {
    type Error = RuleError;
    fn try_from(r: RuleRepr) -> Result<Self, RuleError> {
        match r {
            RuleRepr::Value(v) => positive("mmd_gamma", GAMMA_EXPECTED, v).map(GammaRule::Fixed),
            RuleRepr::Name(s) => s.parse(),
        }
    }
}

impl From<GammaRule> for RuleRepr {
    fn from(r: GammaRule) -> Self {
        match r {
            GammaRule::Fixed(v) => RuleRepr::Value(v),
            other => RuleRepr::Name(other.to_string()),
        }
    }
}

impl TryFrom<RuleRepr> for BandwidthRule {
    type Error = RuleError;
    fn try_from(r: RuleRepr) -> Result<Self, RuleError> {
        match r {
            RuleRepr::Value(v) => positive("kde_bandwidth", BANDWIDTH_EXPECTED, v).map(BandwidthRule::Fixed),
            RuleRepr::Name(s) => s.parse(),
        }
    }
}

impl From<BandwidthRule> for RuleRepr {
    fn from(r: BandwidthRule) -> Self {
        match r {
            BandwidthRule::Fixed(v) => RuleRepr::Value(v),
            other => RuleRepr::Name(other.to_string()),
        }
    }
}

impl FromStr for GammaRule {
    type Err = RuleError;
    fn from_str(s: &str) -> Result<Self, RuleError> {
        match s.trim() {
            "inverse_dim" => Ok(GammaRule::InverseDim),
            "median" => Ok(GammaRule::Median),
            "max_eig" => Ok(GammaRule::MaxEig),
            other => match other.parse::<f64>() {
                Ok(v) => positive("mmd_gamma", GAMMA_EXPECTED, v).map(GammaRule::Fixed),
                Err(_) => Err(RuleError { kind: "mmd_gamma", value: other.into(), expected: GAMMA_EXPECTED }),
            },
        }
    }
}

impl FromStr for BandwidthRule {
    type Err = RuleError;
    fn from_str(s: &str) -> Result<Self, RuleError> {
        match s.trim() {
            "max_eig" => Ok(BandwidthRule::MaxEig),
            other => match other.parse::<f64>() {
                Ok(v) => positive("kde_bandwidth", BANDWIDTH_EXPECTED, v).map(BandwidthRule::Fixed),
                Err(_) => Err(RuleError { kind: "kde_bandwidth", value: other.into(), expected: BANDWIDTH_EXPECTED }),
            },
        }
    }
}

impl fmt::Display for GammaRule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            GammaRule::InverseDim => f.write_str("inverse_dim"),
            GammaRule::Median => f.write_str("median"),
            GammaRule::MaxEig => f.write_str("max_eig"),
            GammaRule::Fixed(v) => write!(f, "{v}"),
        }
    }
}

impl fmt::Display for BandwidthRule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BandwidthRule::MaxEig => f.write_str("max_eig"),
            BandwidthRule::Fixed(v) => write!(f, "{v}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rules_round_trip_through_toml() {
        let s = StacSettings { mmd_gamma: GammaRule::Fixed(0.25), kde_bandwidth: BandwidthRule::MaxEig };
        let text = toml::to_string(&s).unwrap();
        assert_eq!(toml::from_str::<StacSettings>(&text).unwrap(), s);
        let s: StacSettings = toml::from_str("mmd_gamma = \"median\"\nkde_bandwidth = 1.0").unwrap();
        assert_eq!(s.mmd_gamma, GammaRule::Median);
        assert_eq!(s.kde_bandwidth, BandwidthRule::Fixed(1.0));
    }

    #[test]
    fn bad_rules_name_the_key() {
        let err = toml::from_str::<StacSettings>("mmd_gamma = \"mean\"\nkde_bandwidth = 1.0").unwrap_err();
        assert!(err.to_string().contains("mmd_gamma"), "{err}");
        assert!("-1".parse::<BandwidthRule>().is_err());
        assert_eq!("0.5".parse::<GammaRule>().unwrap(), GammaRule::Fixed(0.5));
    }
}
