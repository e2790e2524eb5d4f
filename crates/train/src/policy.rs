//! A trained policy: a checkpoint's evaluation weights with the sampler of its method, and the
//! geometric metrics of its samples.

use std::path::Path;

use burn::module::Module;
use burn::tensor::Device;
use msfm_flow::Solver;
use msfm_geometry::ellipse_residual;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::checkpoint::{self, TrainerState, Which};
use msfm_data::TargetSet;
use msfm_data::robomimic::{TOKEN_DIM, decode_token};

use crate::config::{BatchOrder, DataKind, ExperimentConfig, Method, SolverMethod, Split};
use crate::error::TrainError;
use crate::experiment::{Decoder, Experiment, ExperimentGeometry};
use crate::score::integrated_score;
use crate::network::VelocityNet;
use crate::trainer::NORMALIZATION_FILE;

/// Generated samples with what the figures need.
#[derive(Clone, Debug, Serialize)]
pub struct Samples {
    /// `count × n` terminal states.
    pub points: Vec<Vec<f64>>,
    /// Trajectories of the first few draws, each a list of states.
    pub trajectories: Vec<Vec<Vec<f64>>>,
    /// Terminal off-proxy error `‖Q_{i(z)}(z − x*_{i(z)})‖` of each sample.
    pub off_proxy: Vec<f64>,
    /// Conditioned data: the split whose conditions were planned for.
    pub split: Option<Split>,
    /// Conditioned data: each plan decoded, in the order of the split's horizons: Push-T
    /// denormalised and clipped to the workspace; Square its leading tokens as absolute
    /// OSC_POSE commands `[p, axis-angle, g]` (7 per action).
    pub decoded: Vec<Vec<f64>>,
    /// Known manifold: `‖M − Π(M)‖_F` of every rotation block of every plan before any
    /// projection.
    pub rotation_deviation: Vec<f64>,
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
        let experiment = Experiment::build(&config, Some(run_dir))?;
        if let Some(demos) = &experiment.demonstrations {
            // Sampling must decode with the normalisation the network was trained under.
            let path = checkpoint::checkpoint_dir(run_dir, which).join(NORMALIZATION_FILE);
            let text = std::fs::read_to_string(&path).map_err(|e| TrainError::io(&path, e))?;
            let saved: msfm_data::Normalization = serde_json::from_str(&text)
                .map_err(|e| TrainError::Checkpoint { path: path.clone(), message: e.to_string() })?;
            if saved != demos.normalization {
                return Err(TrainError::Checkpoint {
                    path,
                    message: "differs from the normalisation of the data now under the data root: the data changed since training"
                        .into(),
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
    pub fn solver(&self, steps: usize, method: SolverMethod, delta: f64) -> Result<Solver, TrainError> {
        self.experiment.solver(steps, method, delta)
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
        let exp = &self.experiment;
        let n = exp.dim();
        let (count, conditions, split) = match &exp.demonstrations {
            Some(demos) => {
                let split = split.unwrap_or(exp.config.sample.split);
                let rows = &demos.rows(split)?.normalized;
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
        let decoded = match (&exp.demonstrations, split) {
            (Some(demos), Some(split)) => match demos.decoder {
                Decoder::Clip { low, high } => decode_clipped(demos, &end, n, low, high),
                Decoder::Tokens { sigma_p, actions } => {
                    let anchors = &demos.rows(split)?.anchors;
                    let mut plans = Vec::with_capacity(count);
                    for (plan, anchor) in end.chunks(n).zip(anchors) {
                        let mut commands = Vec::with_capacity(actions * 7);
                        for token in plan.chunks(TOKEN_DIM).take(actions) {
                            commands.extend(decode_token(token, anchor, sigma_p)?.command());
                        }
                        plans.push(commands);
                    }
                    plans
                }
            },
            _ => Vec::new(),
        };
        Ok(Samples {
            points: end.chunks(n).map(<[f64]>::to_vec).collect(),
            trajectories,
            off_proxy,
            split,
            decoded,
            rotation_deviation,
        })
    }

    /// The closed-loop planner: one plan per row of raw (unnormalised) `conditions` from the
    /// sources `x0`, with the method's sampler. Returns the plans decoded to raw units (Push-T:
    /// pixels, clipped to the workspace) and each plan's terminal off-proxy error.
    pub fn plan(&self, conditions: &[f64], x0: Vec<f64>, solver: &Solver) -> Result<(Vec<Vec<f64>>, Vec<f64>), TrainError> {
        let exp = &self.experiment;
        let not_pusht = || TrainError::Config {
            key: "data.kind".into(),
            value: format!("{:?}", exp.config.data.kind).to_lowercase(),
            reason: "closed-loop planning decodes Push-T pusher targets".into(),
        };
        let demos = exp.demonstrations.as_ref().ok_or_else(not_pusht)?;
        let Decoder::Clip { low, high } = demos.decoder else { return Err(not_pusht()) };
        let mut normalized = conditions.to_vec();
        demos.normalization.condition.apply(&mut normalized);
        let end = exp.plan(&self.network, x0, Some(normalized.clone()), solver, &self.device, |_, _, _| {})?;
        let off_proxy = exp.geometry.as_dyn().distances(&end, Some(&normalized))?;
        Ok((decode_clipped(demos, &end, exp.dim(), low, high), off_proxy))
    }

    /// Geometric metrics of `samples`.
    pub fn evaluate(&self, samples: &Samples, solver: &Solver) -> Result<Evaluation, TrainError> {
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
        let (mut action_mse, mut action_mse_normalized, mut score) = (None, None, None);
        if let (Some(demos), Some(split)) = (&exp.demonstrations, samples.split) {
            let rows = demos.rows(split)?;
            if let Decoder::Tokens { actions, .. } = demos.decoder {
                let plans: Vec<f64> = samples.points.concat();
                score = Some(integrated_score(&plans, &rows.raw, &(0..samples.points.len()).collect::<Vec<_>>(), actions)?);
            } else {
                let mse = |plans: &mut dyn Iterator<Item = &[f64]>, truth: &TargetSet| {
                    let (mut total, mut values) = (0.0, 0usize);
                    for (i, plan) in plans.enumerate() {
                        total += plan.iter().zip(truth.target(i)).map(|(a, b)| (a - b).powi(2)).sum::<f64>();
                        values += plan.len();
                    }
                    total / values.max(1) as f64
                };
                action_mse = Some(mse(&mut samples.decoded.iter().map(Vec::as_slice), &rows.raw));
                action_mse_normalized = Some(mse(&mut samples.points.iter().map(Vec::as_slice), &rows.normalized));
            }
        }
        Ok(Evaluation {
            method: exp.config.experiment.method,
            checkpoint: match self.which {
                Which::Best => "best".into(),
                Which::Last => "last".into(),
            },
            checkpoint_step: self.state.step,
            checkpoint_epoch: (exp.config.train.batches == BatchOrder::Epochs)
                .then(|| self.state.step / exp.targets.len().div_ceil(exp.config.train.batch_size)),
            select_metric: self.state.select_metric.clone(),
            select_value: self.state.best_metric,
            samples: samples.points.len(),
            off_proxy: Summary::of(&samples.off_proxy),
            nearest_data_mean: nearest.iter().sum::<f64>() / nearest.len().max(1) as f64,
            analytic_residual_mean: analytic,
            field_evaluations: solver.steps * solver.method.evaluations(),
            split: samples.split,
            action_mse,
            action_mse_normalized,
            integrated_score: score,
            rotation_deviation: (!samples.rotation_deviation.is_empty()).then(|| Summary::of(&samples.rotation_deviation)),
        })
    }
}

/// Plans (normalised, `rows × n`) in raw units, clipped to `[low, high]`.
fn decode_clipped(demos: &crate::experiment::Demonstrations, plans: &[f64], n: usize, low: f64, high: f64) -> Vec<Vec<f64>> {
    let mut raw = plans.to_vec();
    demos.normalization.target.invert(&mut raw);
    raw.iter_mut().for_each(|v| *v = v.clamp(low, high));
    raw.chunks(n).map(<[f64]>::to_vec).collect()
}
