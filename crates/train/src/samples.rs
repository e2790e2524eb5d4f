//! What sampling a policy produces: the samples of a split with what the figures need, and the
//! evaluation `metrics.json` holds. A leaf beside the tasks, which decode and measure samples,
//! and the policy, which makes them.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::config::{Method, Split};
use crate::error::TrainError;
use crate::score::ScoreTerms;

/// Generated samples with what the figures need.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Samples {
    /// `count × n` terminal states.
    #[serde(deserialize_with = "crate::metrics::nullable::vec2")]
    pub points: Vec<Vec<f64>>,
    /// Trajectories of the first few draws, each a list of states.
    #[serde(deserialize_with = "crate::metrics::nullable::vec3")]
    pub trajectories: Vec<Vec<Vec<f64>>>,
    /// Terminal off-proxy error `‖Q_{i(z)}(z − x*_{i(z)})‖` of each sample.
    #[serde(deserialize_with = "crate::metrics::nullable::vec")]
    pub off_proxy: Vec<f64>,
    /// Conditioned data: the split whose conditions were planned for.
    pub split: Option<Split>,
    /// Conditioned data: each plan decoded, in the order of the split's horizons: Push-T
    /// denormalised and clipped to the workspace; Square its leading tokens as absolute
    /// OSC_POSE commands `[p, axis-angle, g]` (7 per action).
    #[serde(deserialize_with = "crate::metrics::nullable::vec2")]
    pub decoded: Vec<Vec<f64>>,
    /// Known manifold: `‖M − Π(M)‖_F` of every rotation block of every plan before any
    /// projection.
    #[serde(deserialize_with = "crate::metrics::nullable::vec")]
    pub rotation_deviation: Vec<f64>,
    /// [`source_retention`] of the plans, per coordinate group of the task.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub source_retention: BTreeMap<String, f64>,
}

/// How much of its Gaussian source a sample keeps, per coordinate group:
/// `Σ x₀ᵢ x₁ᵢ / Σ x₀ᵢ²` over the group's coordinates of every plan. A field that turns the
/// source into data cancels it (≈ 0, since the source is independent of the condition and
/// centred); a field that carries part `c` of it through to `t = 1` leaves `c`.
pub fn source_retention(
    x0: &[f64],
    x1: &[f64],
    n: usize,
    group: impl Fn(usize) -> &'static str,
) -> BTreeMap<String, f64> {
    let mut sums: BTreeMap<&str, (f64, f64)> = BTreeMap::new();
    for (start, end) in x0.chunks(n).zip(x1.chunks(n)) {
        for (i, (a, b)) in start.iter().zip(end).enumerate() {
            let sum = sums.entry(group(i)).or_default();
            sum.0 += a * b;
            sum.1 += a * a;
        }
    }
    sums.into_iter().map(|(name, (cross, square))| (name.to_string(), cross / square)).collect()
}

/// Summary statistics of a set of errors.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Summary {
    /// Mean.
    #[serde(deserialize_with = "crate::metrics::nullable::f64")]
    pub mean: f64,
    /// Median.
    #[serde(deserialize_with = "crate::metrics::nullable::f64")]
    pub median: f64,
    /// Maximum.
    #[serde(deserialize_with = "crate::metrics::nullable::f64")]
    pub max: f64,
}

impl Summary {
    /// Summarises `values` (NaN for an empty set).
    pub fn of(values: &[f64]) -> Self {
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        let len = sorted.len();
        if len == 0 {
            return Self { mean: f64::NAN, median: f64::NAN, max: f64::NAN };
        }
        let median = if len % 2 == 1 {
            sorted[len / 2]
        } else {
            0.5 * (sorted[len / 2 - 1] + sorted[len / 2])
        };
        Self { mean: sorted.iter().sum::<f64>() / len as f64, median, max: sorted[len - 1] }
    }
}

/// The evaluation written to `metrics.json`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Evaluation {
    /// `fm` or `msfm`.
    pub method: Method,
    /// Which checkpoint was sampled.
    pub checkpoint: String,
    /// Its training step.
    pub checkpoint_step: usize,
    /// With epoch batches: the epoch that step completes (`step / ceil(rows / batch)`).
    pub checkpoint_epoch: Option<usize>,
    /// The selection metric's name and value at that step.
    pub select_metric: String,
    /// Value of the selection metric.
    pub select_value: Option<f64>,
    /// Number of samples.
    pub samples: usize,
    /// Terminal off-proxy error.
    pub off_proxy: Summary,
    /// Mean distance to the nearest training point.
    #[serde(deserialize_with = "crate::metrics::nullable::f64")]
    pub nearest_data_mean: f64,
    /// Mean analytic ellipse residual `|(z₁/2)² + z₂² − 1|` (ellipse data only).
    pub analytic_residual_mean: Option<f64>,
    /// Field evaluations per sample.
    pub field_evaluations: usize,
    /// Conditioned data: the split planned for.
    pub split: Option<Split>,
    /// Conditioned data: mean squared error of the decoded plans against the demonstrated
    /// horizons, per coordinate, in raw units (Push-T: px²).
    pub action_mse: Option<f64>,
    /// The same in normalised units.
    pub action_mse_normalized: Option<f64>,
    /// Square: the integrated score of the plans (one draw per horizon) against the split's
    /// demonstrations, over the decoded leading actions.
    pub integrated_score: Option<f64>,
    /// Square: the integrated score's position, rotation and gripper terms.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score_terms: Option<ScoreTerms>,
    /// Known manifold: the pre-projection rotation deviation `‖M − Π(M)‖_F` over every token
    /// of every plan.
    pub rotation_deviation: Option<Summary>,
    /// How much of the Gaussian source the plans keep, per coordinate group ([`source_retention`]).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub source_retention: BTreeMap<String, f64>,
    /// Its mean over the valid tokens.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rotation_deviation_valid: Option<f64>,
    /// Its mean over the padded tokens, which no loss trains.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rotation_deviation_padded: Option<f64>,
    /// Wall time of the sampling, kept apart from the metrics above, which do not depend on
    /// the machine.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sampling_seconds: Option<f64>,
}

impl Samples {
    /// Reads samples (`samples-<checkpoint>.json`) back; errors name the file.
    pub fn read(path: &Path) -> Result<Self, TrainError> {
        crate::metrics::read_json(path)
    }
}
