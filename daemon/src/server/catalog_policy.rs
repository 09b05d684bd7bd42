//! What BEGIN decides from the task catalog: the task's settings and calibration
//! ([`TaskCatalog::plan`]), the shape the task is configured for, the overlap geometry with the
//! task's mask, and how the episode is scored (threshold and band per verdict slot, the slots
//! that raise the combined alarm, the comparison rule).

use std::sync::Arc;

use sentinel_core::calibration::ThresholdBand;
use sentinel_core::score::Detector;
use sentinel_core::stac::OverlapGeometry;
use sentinel_core::wire::{ErrorCode, MAX_DETECTORS};

use super::begin::BeginRequest;
use crate::catalog::{TaskCatalog, TaskPlan};
use crate::episode_state::EpisodeScoring;
use crate::refusal::Refusal;

/// The catalog's plan for a BEGIN's task and the overlap geometry it gives the episode.
pub(super) struct CatalogPolicy {
    /// The task's settings and calibration.
    pub plan: TaskPlan,
    /// `(h, k, |A|)` with the task's mask.
    pub geometry: OverlapGeometry,
}

impl CatalogPolicy {
    /// The plan of `request.task`: refused when the task settings cannot be read
    /// (`bad_request`), or when the task is configured for another shape or its mask does not
    /// fit this one (`dims_mismatch`).
    pub fn resolve(catalog: &TaskCatalog, request: &BeginRequest) -> Result<CatalogPolicy, Refusal> {
        let BeginRequest { h, k, a, .. } = *request;
        let task = &request.task;
        let plan = catalog.plan(task).map_err(|e| Refusal::bad_request(e.to_string()))?;
        if let Some((th, tk, ta)) = plan.shape
            && (th, tk, ta) != (h, k, a)
        {
            return Err(Refusal::new(
                ErrorCode::DimsMismatch,
                format!("task {task} is configured for h={th} k={tk} |A|={ta}; got h={h} k={k} |A|={a}"),
            ));
        }
        let geometry = OverlapGeometry::new(h, k, a, plan.stac.mask.as_deref())
            .map_err(|e| Refusal::new(ErrorCode::DimsMismatch, e.to_string()))?;
        Ok(CatalogPolicy { plan, geometry })
    }

    /// How the episode is scored: each calibrated detector's threshold (and band) in its verdict
    /// slot, `+inf` elsewhere; the slots of the task's alarm detectors (a detector this episode
    /// does not compute is logged and left out; the VLM's own alarm is not a slot).
    pub fn scoring(&self, request: &BeginRequest) -> EpisodeScoring {
        let (plan, task, scalars) = (&self.plan, &request.task, &request.scalars);
        let slot_of = |name: &str| name.parse::<Detector>().ok()?.slot(scalars);
        let mut thresholds = [f64::INFINITY; MAX_DETECTORS];
        let mut bands: [Option<Arc<ThresholdBand>>; MAX_DETECTORS] = Default::default();
        if let Some((_, map)) = &plan.calibration {
            for (name, &t) in map {
                if let Some(slot) = slot_of(name) {
                    thresholds[slot] = t;
                    bands[slot] = plan.bands.get(name).cloned();
                }
            }
        }
        let mut alarm_detectors = 0u32;
        for name in &plan.stac.alarm {
            match slot_of(name) {
                Some(slot) => alarm_detectors |= 1 << slot,
                None if name == sentinel_core::task::VLM_ALARM => {} // the VLM monitor's own alarm
                None => tracing::warn!(task, detector = name, "alarm detector not computed in this episode"),
            }
        }
        EpisodeScoring {
            settings: plan.stac.settings(),
            thresholds,
            bands,
            alarm_detectors,
            rule: plan.calibration.as_ref().map(|(rule, _)| *rule),
        }
    }
}
