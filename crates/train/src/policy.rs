//! A trained policy: a checkpoint's evaluation weights with the sampler of its method, and the
//! geometric metrics of its samples.

use std::path::Path;

use burn::module::Module;
use burn::tensor::Device;
use msfm_flow::{Solver, StepRule};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::checkpoint::{self, TrainerState, Which};
use crate::config::{BatchOrder, ExperimentConfig, Method, Split};
use crate::error::TrainError;
use crate::experiment::Experiment;
use crate::network::VelocityNet;
use crate::task::ExperimentGeometry;
use crate::trainer::NORMALIZATION_FILE;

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
    /// Known manifold: the pre-projection rotation deviation `‖M − Π(M)‖_F` over every token
    /// of every plan.
    pub rotation_deviation: Option<Summary>,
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

/// A checkpoint ready to sample.
pub struct Policy {
    /// The run's experiment.
    pub experiment: Experiment,
    network: VelocityNet,
    state: TrainerState,
    which: Which,
    device: Device,
}

impl Policy {
    /// Loads `which` checkpoint of the run in `run_dir` onto `device`.
    pub fn load(run_dir: &Path, which: Which, device: &Device) -> Result<Self, TrainError> {
        let config_path = checkpoint::checkpoint_dir(run_dir, which).join("config.toml");
        let config = ExperimentConfig::load_resolved(&config_path)?;
        let experiment = Experiment::build(&config, Some(run_dir))?;
        if let Some(normalization) = experiment.task.normalization() {
            // Sampling must decode with the normalisation the network was trained under.
            let path = checkpoint::checkpoint_dir(run_dir, which).join(NORMALIZATION_FILE);
            let saved: msfm_data::Normalization = crate::metrics::read_json(&path)?;
            if &saved != normalization {
                return Err(TrainError::Checkpoint {
                    path,
                    message: "differs from the normalisation of the data now under the data root: the data changed since training".into(),
                });
            }
        }
        let template = experiment.init_network(device, config.experiment.seed)?;
        let loaded = checkpoint::load(run_dir, which, template, None)?;
        // The best checkpoint stores the evaluation weights as its model; `last` keeps the EMA
        // beside the live weights.
        let network = loaded.ema.unwrap_or(loaded.model).valid();
        Ok(Self { experiment, network, state: loaded.state, which, device: device.clone() })
    }

    /// The solver the method prescribes (see [`Experiment::solver`]).
    pub fn solver(&self, steps: usize, rule: StepRule, delta: f64) -> Result<Solver, TrainError> {
        self.experiment.solver(steps, rule, delta)
    }

    /// The config's own sampler (`[sample]`).
    pub fn default_solver(&self) -> Result<Solver, TrainError> {
        let s = &self.experiment.config.sample;
        self.solver(s.steps, s.method, s.delta)
    }

    /// Draws `count` sources with `seed` and integrates them; keeps `keep` trajectories. For
    /// conditioned data the plans are for the first `count` horizons of `sample.split`, each
    /// with its own observed condition (the default split, unless `split` overrides it).
    pub fn sample(&self, count: usize, seed: u64, solver: &Solver, keep: usize, split: Option<Split>) -> Result<Samples, TrainError> {
        let exp = &self.experiment;
        let n = exp.dim();
        let split = split.unwrap_or(exp.config.sample.split);
        let (count, conditions, split) = match exp.task.split(split)? {
            Some(rows) => {
                let rows = &rows.normalized;
                let count = count.min(rows.len());
                (count, Some(rows.conditions[..count * rows.cond_dim].to_vec()), Some(split))
            }
            None => (count, None, None),
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let x0 = exp.prior.sample(&mut rng, count);
        let keep = keep.min(count);
        let mut trajectories = vec![Vec::new(); keep];
        let end = exp.plan(&self.network, x0, conditions.clone(), solver, &self.device, |_, _, x| {
            for (k, traj) in trajectories.iter_mut().enumerate() {
                traj.push(x[k * n..(k + 1) * n].to_vec());
            }
        })?;
        let off_proxy = exp.geometry.as_dyn().distances(&end, conditions.as_deref())?;
        let rotation_deviation = match &exp.geometry {
            ExperimentGeometry::Rotations(blocks) => blocks.block_deviations(&end)?,
            ExperimentGeometry::Proxies(_) => Vec::new(),
        };
        let decoded = match split {
            Some(split) => exp.task.decode(&end, split)?,
            None => Vec::new(),
        };
        Ok(Samples { points: end.chunks(n).map(<[f64]>::to_vec).collect(), trajectories, off_proxy, split, decoded, rotation_deviation })
    }

    /// The closed-loop planner: one plan per row of raw (unnormalised) `conditions` from the
    /// sources `x0`, with the method's sampler. Returns the plans decoded by the task (Push-T:
    /// pixels, clipped to the workspace; Square: absolute OSC_POSE commands against each row's
    /// current grip-site pose) and each plan's terminal off-manifold error.
    pub fn plan(&self, conditions: &[f64], x0: Vec<f64>, solver: &Solver) -> Result<(Vec<Vec<f64>>, Vec<f64>), TrainError> {
        let exp = &self.experiment;
        let (n, width) = (exp.dim(), exp.training().cond_dim);
        let rows = x0.len() / n;
        if x0.len() != rows * n || conditions.len() != rows * width {
            return Err(TrainError::Config {
                key: "observation".into(),
                value: format!("{} condition values for {rows} plans", conditions.len()),
                reason: format!("this policy plans from {width} condition values per plan"),
            });
        }
        let normalized = (width > 0).then(|| exp.task.normalize_conditions(conditions));
        let end = exp.plan(&self.network, x0, normalized.clone(), solver, &self.device, |_, _, _| {})?;
        let off_manifold = exp.geometry.as_dyn().distances(&end, normalized.as_deref())?;
        Ok((exp.task.decode_observed(&end, conditions)?, off_manifold))
    }

    /// Geometric metrics of `samples`.
    pub fn evaluate(&self, samples: &Samples, solver: &Solver) -> Result<Evaluation, TrainError> {
        let exp = &self.experiment;
        let training = exp.training();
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
        let task = exp.task.metrics(samples)?;
        Ok(Evaluation {
            method: exp.config.experiment.method,
            checkpoint: self.which.name().into(),
            checkpoint_step: self.state.step,
            checkpoint_epoch: (exp.config.train.batches == BatchOrder::Epochs)
                .then(|| self.state.step / training.len().div_ceil(exp.config.train.batch_size)),
            select_metric: self.state.select_metric.clone(),
            select_value: self.state.best_metric,
            samples: samples.points.len(),
            off_proxy: Summary::of(&samples.off_proxy),
            nearest_data_mean: nearest.iter().sum::<f64>() / nearest.len().max(1) as f64,
            analytic_residual_mean: task.analytic_residual_mean,
            field_evaluations: solver.steps * solver.method.evaluations(),
            split: samples.split,
            action_mse: task.action_mse,
            action_mse_normalized: task.action_mse_normalized,
            integrated_score: task.integrated_score,
            rotation_deviation: (!samples.rotation_deviation.is_empty()).then(|| Summary::of(&samples.rotation_deviation)),
            sampling_seconds: None,
        })
    }
}
