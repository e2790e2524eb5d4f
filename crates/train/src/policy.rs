//! A trained policy: a checkpoint's evaluation weights with the sampler of its method, and the
//! geometric metrics of its samples.

use std::collections::BTreeMap;
use std::path::Path;

use burn::tensor::Device;
use msfm_data::TargetSet;
use msfm_flow::Solver;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::bundle::Deployed;
use crate::checkpoint::{self, Which};
use crate::config::{Method, Split};
use crate::error::TrainError;
use crate::score::ScoreTerms;
use crate::task::{ExperimentGeometry, Task};
use msfm_run::NORMALIZATION_FILE;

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
pub fn source_retention(x0: &[f64], x1: &[f64], n: usize, group: impl Fn(usize) -> &'static str) -> BTreeMap<String, f64> {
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
        let median = if len % 2 == 1 { sorted[len / 2] } else { 0.5 * (sorted[len / 2 - 1] + sorted[len / 2]) };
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

/// A checkpoint with the data it was trained on: samples for a split's conditions and measures
/// them against the demonstrations. Planning alone needs only the checkpoint ([`Deployed`]).
pub struct Policy {
    /// The checkpoint as a self-contained policy.
    pub deployed: Deployed,
    task: Box<dyn Task>,
    which: Which,
}

impl Policy {
    /// Loads `which` checkpoint of the run in `run_dir` onto `device`, and its data.
    pub fn load(run_dir: &Path, which: Which, device: &Device) -> Result<Self, TrainError> {
        let deployed = Deployed::open_checkpoint(run_dir, which, device)?;
        crate::bundle::check_data(&checkpoint::existing_dir(run_dir, which), &deployed.manifest, &deployed.config)?;
        let task = deployed.config.data.section().load(&deployed.config)?;
        if task.normalization() != deployed.normalization.as_ref() {
            // Sampling must measure with the normalisation the network was trained under.
            return Err(TrainError::Checkpoint {
                path: checkpoint::checkpoint_dir(run_dir, which).join(NORMALIZATION_FILE),
                message: "differs from the normalisation of the data now under the data root: the data changed since training".into(),
            });
        }
        Ok(Self { deployed, task, which })
    }

    /// Draws `count` sources with `seed` and integrates them; keeps `keep` trajectories. For
    /// conditioned data the plans are for the first `count` horizons of `sample.split`, each
    /// with its own observed condition (the default split, unless `split` overrides it).
    pub fn sample(&self, count: usize, seed: u64, solver: &Solver, keep: usize, split: Option<Split>) -> Result<Samples, TrainError> {
        let deployed = &self.deployed;
        let n = deployed.dim();
        let split = split.unwrap_or(deployed.config.sample.split);
        let (count, conditions, split) = match self.split_rows(split)? {
            Some(rows) => {
                let count = count.min(rows.len());
                (count, Some(rows.conditions[..count * rows.cond_dim].to_vec()), Some(split))
            }
            None => (count, None, None),
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let x0 = deployed.prior.sample(&mut rng, count);
        let sources = x0.clone();
        let keep = keep.min(count);
        let mut trajectories = vec![Vec::new(); keep];
        let end = deployed.integrate(x0, conditions.clone(), solver, |_, _, x| {
            for (k, traj) in trajectories.iter_mut().enumerate() {
                traj.push(x[k * n..(k + 1) * n].to_vec());
            }
        })?;
        let off_proxy = deployed.geometry.as_dyn().distances(&end, conditions.as_deref())?;
        let rotation_deviation = match &deployed.geometry {
            ExperimentGeometry::Rotations(blocks) => blocks.block_deviations(&end)?,
            ExperimentGeometry::Proxies(_) => Vec::new(),
        };
        let decoded = match split {
            Some(split) => self.task.decode(&end, split)?,
            None => Vec::new(),
        };
        let source_retention = source_retention(&sources, &end, n, |i| self.task.coordinate_group(i));
        Ok(Samples {
            points: end.chunks(n).map(<[f64]>::to_vec).collect(),
            trajectories,
            off_proxy,
            split,
            decoded,
            rotation_deviation,
            source_retention,
        })
    }

    /// The horizons of `split` in normalised units (targets and conditions); `None` for data
    /// without splits.
    pub fn split_rows(&self, split: Split) -> Result<Option<&TargetSet>, TrainError> {
        Ok(self.task.split(split)?.map(|rows| &rows.normalized))
    }

    /// Geometric metrics of `samples`.
    pub fn evaluate(&self, samples: &Samples, solver: &Solver) -> Result<Evaluation, TrainError> {
        let config = &self.deployed.config;
        let state = &self.deployed.state;
        let training = self.task.training();
        let nearest: Vec<f64> = samples
            .points
            .iter()
            .map(|z| {
                (0..training.len())
                    .map(|i| training.target(i).iter().zip(z).map(|(a, b)| (a - b).powi(2)).sum::<f64>())
                    .fold(f64::INFINITY, f64::min)
                    .sqrt()
            })
            .collect();
        let task = self.task.metrics(samples)?;
        Ok(Evaluation {
            method: config.experiment.method,
            checkpoint: self.which.name().into(),
            checkpoint_step: state.step,
            checkpoint_epoch: self.deployed.manifest.epoch,
            select_metric: state.select_metric.clone(),
            select_value: state.best_metric,
            samples: samples.points.len(),
            off_proxy: Summary::of(&samples.off_proxy),
            nearest_data_mean: nearest.iter().sum::<f64>() / nearest.len().max(1) as f64,
            analytic_residual_mean: task.analytic_residual_mean,
            field_evaluations: solver.steps * solver.method.evaluations(),
            split: samples.split,
            action_mse: task.action_mse,
            action_mse_normalized: task.action_mse_normalized,
            integrated_score: task.integrated_score,
            score_terms: task.score_terms,
            rotation_deviation: (!samples.rotation_deviation.is_empty()).then(|| Summary::of(&samples.rotation_deviation)),
            source_retention: samples.source_retention.clone(),
            rotation_deviation_valid: task.rotation_deviation_valid,
            rotation_deviation_padded: task.rotation_deviation_padded,
            sampling_seconds: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    use super::*;

    #[test]
    fn retention_is_the_share_of_the_source_a_sample_keeps() {
        // Coordinate 0 keeps a quarter of its source beside data of its own; coordinate 1 is
        // data alone, as a field that cancels its source leaves it.
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let plans = 100_000;
        let mut normal = || -> f64 { rng.sample(StandardNormal) };
        let x0: Vec<f64> = (0..2 * plans).map(|_| normal()).collect();
        let x1: Vec<f64> = x0.chunks(2).flat_map(|s| [0.25 * s[0] + 3.0 + 0.5 * normal(), 1.0 + normal()]).collect();
        let retention = source_retention(&x0, &x1, 2, |i| if i == 0 { "kept" } else { "cancelled" });
        assert_eq!(retention.len(), 2);
        assert!((retention["kept"] - 0.25).abs() < 0.04, "{retention:?}");
        assert!(retention["cancelled"].abs() < 0.04, "{retention:?}");
    }
}
