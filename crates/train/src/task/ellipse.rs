//! The ellipse of Appendix E: an unconditioned arc, validated on its own training points, and
//! measured by the analytic residual of the ellipse it lies on.

use msfm_data::{EllipseConfig, Normalization, TargetSet};
use msfm_geometry::ellipse_residual;

use super::{
    ActionFormat, Deployment, ObservationKey, PlanView, SplitRows, Task, TaskMetrics, TaskSection,
};
use crate::config::{ExperimentConfig, Split};
use crate::error::TrainError;
use crate::samples::Samples;

impl TaskSection for EllipseConfig {
    fn state_dim(&self) -> usize {
        2
    }

    fn cond_dim(&self) -> usize {
        0
    }

    fn validate(&self, _config: &ExperimentConfig) -> Result<(), TrainError> {
        Ok(())
    }

    fn load(&self, _config: &ExperimentConfig) -> Result<Box<dyn Task>, TrainError> {
        Ok(Box::new(Ellipse { points: self.generate()? }))
    }

    fn deployment(
        &self,
        _config: &ExperimentConfig,
        _normalization: Option<&Normalization>,
    ) -> Result<Box<dyn Deployment>, TrainError> {
        Ok(Box::new(EllipseDeployment))
    }
}

/// The ellipse plans unconditioned points: nothing to observe, a plan is its point.
struct EllipseDeployment;

impl Deployment for EllipseDeployment {
    fn observation(&self) -> Vec<ObservationKey> {
        Vec::new()
    }

    fn condition(&self, _current: &[f64], _previous: Option<&[f64]>) -> Vec<f64> {
        Vec::new()
    }

    fn normalize_conditions(&self, raw: &[f64]) -> Vec<f64> {
        raw.to_vec()
    }

    fn decode_observed(
        &self,
        plans: &[f64],
        _raw_conditions: &[f64],
    ) -> Result<Vec<Vec<f64>>, TrainError> {
        Ok(plans.chunks(2).map(<[f64]>::to_vec).collect())
    }

    fn actions(&self) -> ActionFormat {
        ActionFormat {
            width: 2,
            count: 1,
            execute: 1,
            layout: "a point [z1, z2] of the ellipse (z1/2)² + z2² = 1".into(),
        }
    }
}

/// The arc's points.
pub struct Ellipse {
    points: TargetSet,
}

impl Task for Ellipse {
    fn training(&self) -> &TargetSet {
        &self.points
    }

    // The paper validates the ellipse on its training points.
    fn validation(&self) -> &TargetSet {
        &self.points
    }

    fn split(&self, _split: Split) -> Result<Option<&SplitRows>, TrainError> {
        Ok(None)
    }

    fn decode(&self, _plans: &[f64], _split: Split) -> Result<Vec<Vec<f64>>, TrainError> {
        Ok(Vec::new())
    }

    fn metrics(&self, samples: &Samples) -> Result<TaskMetrics, TrainError> {
        let residual = samples.points.iter().map(|z| ellipse_residual(z)).sum::<f64>()
            / samples.points.len() as f64;
        Ok(TaskMetrics { analytic_residual_mean: Some(residual), ..TaskMetrics::default() })
    }

    fn summary(&self) -> serde_json::Value {
        serde_json::json!({})
    }

    fn plan_view(&self) -> PlanView {
        PlanView::Points
    }
}
