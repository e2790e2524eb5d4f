//! A trained policy: a checkpoint's evaluation weights with the sampler of its method, and the
//! geometric metrics of its samples.

use std::path::Path;

use burn::module::Module;
use burn::tensor::Device;
use msfm_flow::{FlowMatchingField, ManifoldStableField, Method as StepRule, Solver, TimeGrid, VelocityField};
use msfm_geometry::{Geometry, ellipse_residual};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::checkpoint::{self, TrainerState, Which};
use crate::config::{DataKind, ExperimentConfig, Method, SolverMethod};
use crate::error::TrainError;
use crate::experiment::Experiment;
use crate::network::VelocityNet;

/// Generated samples with what the figures need.
#[derive(Clone, Debug, Serialize)]
pub struct Samples {
    /// `count × n` terminal states.
    pub points: Vec<Vec<f64>>,
    /// Trajectories of the first few draws, each a list of states.
    pub trajectories: Vec<Vec<Vec<f64>>>,
    /// Terminal off-proxy error `‖Q_{i(z)}(z − x*_{i(z)})‖` of each sample.
    pub off_proxy: Vec<f64>,
}

/// Summary statistics of a set of errors.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Summary {
    /// Mean.
    pub mean: f64,
    /// Median.
    pub median: f64,
    /// Maximum.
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
#[derive(Clone, Debug, Serialize)]
pub struct Evaluation {
    /// `fm` or `msfm`.
    pub method: Method,
    /// Which checkpoint was sampled.
    pub checkpoint: String,
    /// Its training step.
    pub checkpoint_step: usize,
    /// The selection metric's name and value at that step.
    pub select_metric: String,
    /// Value of the selection metric.
    pub select_value: Option<f64>,
    /// Number of samples.
    pub samples: usize,
    /// Terminal off-proxy error.
    pub off_proxy: Summary,
    /// Mean distance to the nearest training point.
    pub nearest_data_mean: f64,
    /// Mean analytic ellipse residual `|(z₁/2)² + z₂² − 1|` (ellipse data only).
    pub analytic_residual_mean: Option<f64>,
    /// Field evaluations per sample.
    pub field_evaluations: usize,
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
        let config = ExperimentConfig::load(&config_path, &[])?;
        let experiment = Experiment::build(&config)?;
        let template = experiment.init_network(device, config.experiment.seed)?;
        let loaded = checkpoint::load(run_dir, which, template, None)?;
        // The best checkpoint stores the evaluation weights as its model; `last` keeps the EMA
        // beside the live weights.
        let network = loaded.ema.unwrap_or(loaded.model).valid();
        Ok(Self { experiment, network, state: loaded.state, which, device: device.clone() })
    }

    /// The solver the method prescribes: MSFM in log time to `1 − δ`, FM in `t` to `1 − δ`.
    pub fn solver(&self, steps: usize, method: SolverMethod, delta: f64) -> Result<Solver, TrainError> {
        let rule = match method {
            SolverMethod::Euler => StepRule::Euler,
            SolverMethod::Midpoint => StepRule::Midpoint,
            SolverMethod::Rk4 => StepRule::Rk4,
        };
        let grid = match self.experiment.config.experiment.method {
            Method::Msfm => TimeGrid::Log { delta },
            Method::Fm => TimeGrid::Flow { end: 1.0 - delta },
        };
        Ok(Solver::new(rule, steps, grid)?)
    }

    /// Draws `count` sources with `seed` and integrates them; keeps `keep` trajectories.
    pub fn sample(&self, count: usize, seed: u64, solver: &Solver, keep: usize) -> Result<Samples, TrainError> {
        let exp = &self.experiment;
        let n = exp.dim();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let x0 = exp.prior.sample(&mut rng, count);
        let network = self.network.planner(n, None, &self.device);
        let field: Box<dyn VelocityField + '_> = match exp.config.experiment.method {
            Method::Msfm => Box::new(ManifoldStableField::new(network, &exp.geometry, exp.schedule, None)),
            Method::Fm => Box::new(FlowMatchingField::new(network)),
        };
        let keep = keep.min(count);
        let mut trajectories = vec![Vec::new(); keep];
        let end = solver.integrate(field.as_ref(), x0, |_, _, x| {
            for (k, traj) in trajectories.iter_mut().enumerate() {
                traj.push(x[k * n..(k + 1) * n].to_vec());
            }
        })?;
        let off_proxy = exp.geometry.frames(&end, None)?.residual_norms();
        Ok(Samples { points: end.chunks(n).map(<[f64]>::to_vec).collect(), trajectories, off_proxy })
    }

    /// Geometric metrics of `samples`.
    pub fn evaluate(&self, samples: &Samples, solver: &Solver) -> Evaluation {
        let exp = &self.experiment;
        let nearest: Vec<f64> = samples
            .points
            .iter()
            .map(|z| {
                (0..exp.targets.len())
                    .map(|i| exp.targets.target(i).iter().zip(z).map(|(a, b)| (a - b).powi(2)).sum::<f64>())
                    .fold(f64::INFINITY, f64::min)
                    .sqrt()
            })
            .collect();
        let analytic = (exp.config.data.kind == DataKind::Ellipse).then(|| {
            samples.points.iter().map(|z| ellipse_residual(z)).sum::<f64>() / samples.points.len() as f64
        });
        Evaluation {
            method: exp.config.experiment.method,
            checkpoint: match self.which {
                Which::Best => "best".into(),
                Which::Last => "last".into(),
            },
            checkpoint_step: self.state.step,
            select_metric: self.state.select_metric.clone(),
            select_value: self.state.best_metric,
            samples: samples.points.len(),
            off_proxy: Summary::of(&samples.off_proxy),
            nearest_data_mean: nearest.iter().sum::<f64>() / nearest.len().max(1) as f64,
            analytic_residual_mean: analytic,
            field_evaluations: solver.steps * solver.method.evaluations(),
        }
    }
}
