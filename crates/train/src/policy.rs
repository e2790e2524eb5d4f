//! A trained policy: a checkpoint's evaluation weights with the sampler of its method, and the
//! geometric metrics of its samples.

use std::path::Path;

use burn::tensor::Device;
use msfm_data::TargetSet;
use msfm_flow::Solver;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::bundle::Deployed;
use crate::checkpoint::{self, Which};
use crate::config::Split;
use crate::error::TrainError;
use crate::samples::{Evaluation, Samples, Summary, source_retention};
use crate::task::{ExperimentGeometry, Task};
use msfm_run::NORMALIZATION_FILE;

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
        crate::bundle::check_data(
            &checkpoint::existing_dir(run_dir, which),
            &deployed.manifest,
            &deployed.config,
        )?;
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
    pub fn sample(
        &self,
        count: usize,
        seed: u64,
        solver: &Solver,
        keep: usize,
        split: Option<Split>,
    ) -> Result<Samples, TrainError> {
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
        let source_retention =
            source_retention(&sources, &end, n, |i| self.task.coordinate_group(i));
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
                    .map(|i| {
                        training.target(i).iter().zip(z).map(|(a, b)| (a - b).powi(2)).sum::<f64>()
                    })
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
            rotation_deviation: (!samples.rotation_deviation.is_empty())
                .then(|| Summary::of(&samples.rotation_deviation)),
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
        let x1: Vec<f64> = x0
            .chunks(2)
            .flat_map(|s| [0.25 * s[0] + 3.0 + 0.5 * normal(), 1.0 + normal()])
            .collect();
        let retention =
            source_retention(&x0, &x1, 2, |i| if i == 0 { "kept" } else { "cancelled" });
        assert_eq!(retention.len(), 2);
        assert!((retention["kept"] - 0.25).abs() < 0.04, "{retention:?}");
        assert!(retention["cancelled"].abs() < 0.04, "{retention:?}");
    }
}
