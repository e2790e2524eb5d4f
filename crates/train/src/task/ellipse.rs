//! The ellipse of Appendix E: an unconditioned arc, validated on its own training points, and
//! measured by the analytic residual of the ellipse it lies on.

use msfm_data::{EllipseConfig, TargetSet};
use msfm_geometry::ellipse_residual;

use super::{PlanView, SplitRows, Task, TaskMetrics, TaskSection};
use crate::config::{ExperimentConfig, Split};
use crate::error::TrainError;
use crate::policy::Samples;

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
        let residual = samples.points.iter().map(|z| ellipse_residual(z)).sum::<f64>() / samples.points.len() as f64;
        Ok(TaskMetrics { analytic_residual_mean: Some(residual), ..TaskMetrics::default() })
    }

    fn summary(&self) -> serde_json::Value {
        serde_json::json!({})
    }

    fn decode_observed(&self, plans: &[f64], _raw_conditions: &[f64]) -> Result<Vec<Vec<f64>>, TrainError> {
        Ok(plans.chunks(self.points.dim).map(<[f64]>::to_vec).collect())
    }

    fn plan_view(&self) -> PlanView {
        PlanView::Points
    }
}
