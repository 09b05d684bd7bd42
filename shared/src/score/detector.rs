//! The detectors whose per-query values are cumulated and thresholded, and their names and
//! verdict slots (one list: the wire format's, `crate::wire::detector`).

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// A detector whose per-query value is cumulated and thresholded.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Detector {
    /// STAC, MMD^2.
    StacMmd,
    /// STAC, forward KL `KL(curr || prev)`.
    StacKlForward,
    /// STAC, reverse KL `KL(prev || curr)`.
    StacKlReverse,
    /// Temporal non-distributional min (needs `executed.npy`).
    TemporalMin,
    /// Variance of the sampled chunks.
    OutputVariance,
    /// A per-query scalar of `scalars.npy`, by name.
    Scalar(String),
}

/// A name that is not a detector.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown detector {0:?}; expected one of {names}, or scalar_<name>", names = Detector::FIXED_NAMES.join(", "))]
pub struct UnknownDetector(pub String);

impl Detector {
    /// The names of the detectors other than scalars, in verdict-slot order (the list is the
    /// wire format's, [`crate::wire::detector::FIXED_NAMES`]).
    pub const FIXED_NAMES: [&'static str; 5] = crate::wire::detector::FIXED_NAMES;

    /// Each verdict slot's detector name for an episode sending `scalars` (the inverse of
    /// [`Detector::slot`]): the fixed detectors, then `scalar_<name>` per scalar.
    pub fn slot_names(scalars: &[String]) -> Vec<Option<String>> {
        Self::FIXED_NAMES
            .iter()
            .map(|n| Some((*n).to_owned()))
            .chain(scalars.iter().map(|n| Some(format!("scalar_{n}"))))
            .collect()
    }

    /// This detector's slot in a verdict's arrays (docs/wire.md): the fixed detectors first,
    /// then the episode's scalars from [`crate::wire::detector::SCALAR_BASE`] in the order
    /// given at BEGIN; `None` for a scalar the episode does not send.
    pub fn slot(&self, scalars: &[String]) -> Option<usize> {
        use crate::wire::detector as slot;
        Some(match self {
            Detector::StacMmd => slot::STAC_MMD,
            Detector::StacKlForward => slot::STAC_KL_FORWARD,
            Detector::StacKlReverse => slot::STAC_KL_REVERSE,
            Detector::TemporalMin => slot::TEMPORAL_MIN,
            Detector::OutputVariance => slot::OUTPUT_VARIANCE,
            Detector::Scalar(name) => slot::SCALAR_BASE + scalars.iter().position(|n| n == name)?,
        })
    }

    /// The three STAC detectors.
    pub const STAC: [Detector; 3] = [Detector::StacMmd, Detector::StacKlForward, Detector::StacKlReverse];

    /// Whether this is one of the STAC distances.
    pub fn is_stac(&self) -> bool {
        matches!(self, Detector::StacMmd | Detector::StacKlForward | Detector::StacKlReverse)
    }

    /// The key of a STAC distance in `sentinel score --json` (`mmd`, `kl_forward`, `kl_reverse`);
    /// the detector name for the others.
    pub fn score_key(&self) -> String {
        match self {
            Detector::StacMmd => "mmd".into(),
            Detector::StacKlForward => "kl_forward".into(),
            Detector::StacKlReverse => "kl_reverse".into(),
            other => other.to_string(),
        }
    }
}

impl fmt::Display for Detector {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Detector::StacMmd => f.write_str("stac_mmd"),
            Detector::StacKlForward => f.write_str("stac_kl_forward"),
            Detector::StacKlReverse => f.write_str("stac_kl_reverse"),
            Detector::TemporalMin => f.write_str("temporal_min"),
            Detector::OutputVariance => f.write_str("output_variance"),
            Detector::Scalar(name) => write!(f, "scalar_{name}"),
        }
    }
}

impl FromStr for Detector {
    type Err = UnknownDetector;
    fn from_str(s: &str) -> Result<Self, UnknownDetector> {
        match s {
            "stac_mmd" => Ok(Detector::StacMmd),
            "stac_kl_forward" => Ok(Detector::StacKlForward),
            "stac_kl_reverse" => Ok(Detector::StacKlReverse),
            "temporal_min" => Ok(Detector::TemporalMin),
            "output_variance" => Ok(Detector::OutputVariance),
            other => match other.strip_prefix("scalar_") {
                Some(name) if !name.is_empty() => Ok(Detector::Scalar(name.to_string())),
                _ => Err(UnknownDetector(other.to_string())),
            },
        }
    }
}

impl Serialize for Detector {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for Detector {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_name_parses_to_the_detector_in_its_slot() {
        for (slot, name) in Detector::FIXED_NAMES.iter().enumerate() {
            assert_eq!(name.parse::<Detector>().unwrap().slot(&[]), Some(slot), "{name}");
        }
        let scalars = ["entropy".to_string(), "ddpm_loss".to_string()];
        let ddpm: Detector = "scalar_ddpm_loss".parse().unwrap();
        assert_eq!(ddpm.slot(&scalars), Some(crate::wire::detector::SCALAR_BASE + 1));
        assert_eq!(ddpm.slot(&scalars[..1]), None);
        let names = Detector::slot_names(&scalars);
        for (slot, name) in names.iter().enumerate() {
            let name = name.as_deref().unwrap();
            assert_eq!(name.parse::<Detector>().unwrap().slot(&scalars), Some(slot), "{name}");
        }
    }

    #[test]
    fn detector_names_round_trip() {
        for name in Detector::FIXED_NAMES.iter().copied().chain(["scalar_ddpm_loss"]) {
            assert_eq!(name.parse::<Detector>().unwrap().to_string(), name);
        }
        assert!("scalar_".parse::<Detector>().is_err());
        assert!("stac".parse::<Detector>().is_err());
    }
}
