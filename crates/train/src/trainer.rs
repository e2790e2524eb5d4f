//! The custom training loop: host-seeded batches, the parallel loss with the normal residual
//! reported beside it, AdamW with warmup + cosine, global-norm clipping, EMA, validation on fixed
//! tuples, selection of the best checkpoint, early stopping, and exact resume, as a
//! [`Trainer`] that can be driven one update at a time.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::{AdamWConfig, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use msfm_data::TargetSet;
use msfm_flow::tensor::{matrix, projectors};
use msfm_flow::{
    LossWeights, PathGeometry, PathSample, TrainingPath, flow_matching_loss, normal_residual,
    parallel_loss, rotation_parallel_loss,
};
use msfm_run::RunDir;
use rand::seq::SliceRandom;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::bundle::{BundleFiles, MANIFEST_FILE, Manifest};
use crate::checkpoint::{self, TrainerState, Which, WindowSums};
use crate::config::{BatchOrder, ExperimentConfig, Method, Selection};
use crate::error::{TrainError, pretty_json};
use crate::experiment::Experiment;
use crate::memory::{self, DRAWN_AHEAD};
use crate::metrics::{MetricsLog, MetricsRecord, RecordSplit, write_atomic};
use crate::network::{RegressionInputs, VelocityNet};
use crate::optim::{clip_global_norm, learning_rate, update_ema};
use crate::saving;
use crate::scoring::ScoreSet;
use crate::selection::TrainingSearch;
use crate::task::ExperimentGeometry;

/// The validation stream is seeded apart from training so the set never depends on the run.
const VALIDATION_SEED_SALT: u64 = 0x7a11_da7e_5eed_0001;

/// Hears about progress (the CLI draws a progress bar from it).
pub trait TrainObserver {
    /// Called after every step with the latest logged metrics.
    fn step(&mut self, step: usize, total: usize, summary: &str);
}

/// A silent observer.
pub struct Quiet;

impl TrainObserver for Quiet {
    fn step(&mut self, _step: usize, _total: usize, _summary: &str) {}
}

/// How a training call ended.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainOutcome {
    /// Updates done in total.
    pub steps: usize,
    /// Step of the selected (best) checkpoint.
    pub best_step: usize,
    /// Its validation selection metric.
    pub best_metric: f64,
    /// Name of that metric.
    pub select_metric: String,
    /// Whether early stopping ended the run.
    pub stopped_early: bool,
    /// Whether the run reached its end (not paused by `until_step`).
    pub finished: bool,
}

/// What the parallel loss projects with, host side.
enum Tangent {
    /// FM: nothing, the full error is regressed.
    Full,
    /// Proxies: one dense `n × n` projector per row.
    Dense(Vec<f64>),
    /// SO(3) blocks: the nearest rotation of every block of every row (`rows × blocks × 9`).
    Rotations(Vec<f64>),
}

/// One batch of regression data, host side.
struct Batch {
    rows: usize,
    xt: Vec<f64>,
    t: Vec<f64>,
    ut: Vec<f64>,
    conditions: Vec<f64>,
    tangent: Tangent,
    weights: LossWeights,
    normal: f64,
}

/// A batch's draws and the path through them, before the geometry at its `x_t`.
struct Drawn {
    rows: usize,
    t: Vec<f64>,
    path: PathSample,
    conditions: Vec<f64>,
    cond_dim: usize,
    weights: LossWeights,
    alpha: Vec<f64>,
}

/// `rows` rows of `source` and their path: sources, then the rows `pick` chooses, then times,
/// all from `rng` in that order (nothing after this takes from `rng`).
fn draw_rows(
    exp: &Experiment,
    source: &TargetSet,
    rows: usize,
    rng: &mut ChaCha8Rng,
    pick: impl FnOnce(&mut ChaCha8Rng) -> Vec<usize>,
) -> Result<Drawn, TrainError> {
    let n = exp.dim();
    let x0 = exp.prior.sample(rng, rows);
    let index = pick(rng);
    let t_max = 1.0 - exp.config.train.t_gap;
    let t: Vec<f64> = (0..rows).map(|_| rng.random_range(0.0..t_max)).collect();
    let x1: Vec<f64> = index.iter().flat_map(|&i| source.target(i).to_vec()).collect();
    let conditions: Vec<f64> = index.iter().flat_map(|&i| source.condition(i).to_vec()).collect();
    // Only the affine-compatible path needs the targets' own proxies (training rows only).
    let target_projectors: Option<Vec<f64>> = match (exp.path, &exp.geometry) {
        (TrainingPath::AffineProxy, ExperimentGeometry::Proxies(proxies)) => {
            Some(proxies.projectors_at(&index))
        }
        _ => None,
    };
    let path = exp.path.sample(
        &x0,
        &x1,
        &t,
        n,
        &exp.schedule,
        PathGeometry {
            target_projectors: target_projectors.as_deref(),
            rotation_offsets: exp.geometry.rotation_offsets(),
        },
    )?;
    let weights = exp.loss_weights(source, &index);
    let alpha: Vec<f64> = t.iter().map(|&ti| exp.schedule.alpha(ti)).collect();
    Ok(Drawn { rows, t, path, conditions, cond_dim: source.cond_dim, weights, alpha })
}

/// The proxies active at a drawn batch's `x_t` (and observed conditions) under the sampling
/// selector, for MSFM on proxies; `None` otherwise.
fn active_proxies(
    exp: &Experiment,
    selection: Option<&(TrainingSearch, Device)>,
    drawn: &Drawn,
) -> Result<Option<Vec<usize>>, TrainError> {
    let (Method::Msfm, ExperimentGeometry::Proxies(proxies)) =
        (exp.config.experiment.method, &exp.geometry)
    else {
        return Ok(None);
    };
    let (xt, conditions) = (&drawn.path.xt, &drawn.conditions);
    Ok(Some(match selection {
        Some((search, device)) => search.select(proxies, xt, conditions, device)?,
        None => proxies.atlas.select(
            xt,
            (drawn.cond_dim > 0).then_some(conditions.as_slice()),
            proxies.selector,
        )?,
    }))
}

/// The regression batch of `drawn`, with the geometry evaluated at its `x_t` (Algorithm 2: with
/// the sampling selector, never at the target); `active` is what [`active_proxies`] found.
fn with_geometry(
    exp: &Experiment,
    drawn: Drawn,
    active: Option<Vec<usize>>,
) -> Result<Batch, TrainError> {
    let n = exp.dim();
    let Drawn { rows, t, path, conditions, weights, alpha, .. } = drawn;
    let (tangent, normal) = match (exp.config.experiment.method, &exp.geometry, active) {
        (Method::Fm, _, _) => (Tangent::Full, 0.0),
        (Method::Msfm, ExperimentGeometry::Proxies(proxies), Some(active)) => {
            // The mismatch through the proxies' bases; only the loss needs their dense projectors.
            let mismatch = proxies.normal_mismatch_at(&path.xt, &active, &path.ut, &alpha)?;
            (
                Tangent::Dense(proxies.projectors_at(&active)),
                normal_residual(&mismatch, n, &weights),
            )
        }
        (Method::Msfm, ExperimentGeometry::Rotations(blocks), _) => {
            let rotations = blocks.rotations(&path.xt)?;
            let mismatch = blocks.normal_mismatch_at(&path.xt, &rotations, &path.ut, &alpha)?;
            (Tangent::Rotations(rotations), normal_residual(&mismatch, n, &weights))
        }
        (Method::Msfm, ExperimentGeometry::Proxies(_), None) => {
            unreachable!("active_proxies selects for MSFM on proxies")
        }
    };
    Ok(Batch { rows, xt: path.xt, t, ut: path.ut, conditions, tangent, weights, normal })
}

/// A regression batch of `rows` rows of `source` ([`draw_rows`]) with its geometry.
fn draw_batch(
    exp: &Experiment,
    selection: Option<&(TrainingSearch, Device)>,
    source: &TargetSet,
    rows: usize,
    rng: &mut ChaCha8Rng,
    pick: impl FnOnce(&mut ChaCha8Rng) -> Vec<usize>,
) -> Result<Batch, TrainError> {
    let drawn = draw_rows(exp, source, rows, rng, pick)?;
    let active = active_proxies(exp, selection, &drawn)?;
    with_geometry(exp, drawn, active)
}

/// The batches of `steps`, drawn one after another from a copy of `rng`, each with the RNG as
/// it is after it; the draws stop at the first that fails. Their proxy searches run back to
/// back, after every draw and before the rest of any batch's geometry, whose projectors would
/// push the atlas out of cache between them.
fn draw_ahead(
    exp: &Experiment,
    selection: Option<&(TrainingSearch, Device)>,
    indices: &mut BatchIndices,
    steps: std::ops::Range<usize>,
    rng: &ChaCha8Rng,
) -> Vec<Prefetched> {
    let mut rng = rng.clone();
    let mut drawn = Vec::with_capacity(steps.len());
    for step in steps {
        let rows = draw_rows(exp, exp.training(), indices.rows_at(step), &mut rng, |r| {
            indices.at(step, r)
        });
        let failed = rows.is_err();
        drawn.push((step, rows, rng.clone()));
        if failed {
            break;
        }
    }
    let active: Vec<_> = drawn
        .iter()
        .map(|(_, rows, _)| rows.as_ref().ok().map(|rows| active_proxies(exp, selection, rows)))
        .collect();
    drawn
        .into_iter()
        .zip(active)
        .map(|((step, rows, rng), active)| {
            let batch =
                rows.and_then(|rows| with_geometry(exp, rows, active.transpose()?.flatten()));
            Prefetched { step, batch, rng }
        })
        .collect()
}

/// A step's batch drawn before its step, with the RNG as it is after the draw.
struct Prefetched {
    step: usize,
    batch: Result<Batch, TrainError>,
    rng: ChaCha8Rng,
}

/// Rows of one training step under the config's batch order.
struct BatchIndices {
    order: BatchOrder,
    rows: usize,
    batch: usize,
    seed: u64,
    epoch: Option<(usize, Vec<usize>)>,
}

/// Seeds each epoch's permutation apart from the sources and times.
const EPOCH_SEED_SALT: u64 = 0x0e90_c4ba_7c4e_5eed;

impl BatchIndices {
    /// Steps per epoch: `ceil(rows / batch)`.
    fn steps_per_epoch(&self) -> usize {
        self.rows.div_ceil(self.batch)
    }

    /// With epoch batches, the epoch `step` updates complete.
    fn epoch_of(&self, step: usize) -> Option<usize> {
        (self.order == BatchOrder::Epochs).then(|| step / self.steps_per_epoch())
    }

    /// Rows in the batch of `step`.
    fn rows_at(&self, step: usize) -> usize {
        match self.order {
            BatchOrder::Random => self.batch,
            BatchOrder::Epochs => {
                let within = step % self.steps_per_epoch();
                ((within + 1) * self.batch).min(self.rows) - within * self.batch
            }
        }
    }

    fn at(&mut self, step: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
        match self.order {
            BatchOrder::Random => (0..self.batch).map(|_| rng.random_range(0..self.rows)).collect(),
            BatchOrder::Epochs => {
                let (epoch, within) =
                    (step / self.steps_per_epoch(), step % self.steps_per_epoch());
                if self.epoch.as_ref().is_none_or(|(e, _)| *e != epoch) {
                    // A pure function of (seed, epoch), so a resumed run walks the same order.
                    let mut epoch_rng = ChaCha8Rng::seed_from_u64(self.seed ^ EPOCH_SEED_SALT);
                    epoch_rng.set_stream(epoch as u64);
                    let mut order: Vec<usize> = (0..self.rows).collect();
                    order.shuffle(&mut epoch_rng);
                    self.epoch = Some((epoch, order));
                }
                let order = &self.epoch.as_ref().expect("set above").1;
                order[within * self.batch..((within + 1) * self.batch).min(self.rows)].to_vec()
            }
        }
    }
}

impl Batch {
    fn inputs(&self) -> RegressionInputs<'_> {
        RegressionInputs { xt: &self.xt, t: &self.t, conditions: &self.conditions }
    }
}

/// The loss on one batch: MSFM's parallel loss or FM's full loss, `[1]`.
fn batch_loss(exp: &Experiment, net: &VelocityNet, batch: &Batch, device: &Device) -> Tensor<1> {
    velocity_loss(exp, net.predict(&batch.inputs(), device), batch, device)
}

/// The batch's loss given the network's output `w` (`[rows, n]`), `[1]`.
fn velocity_loss(exp: &Experiment, w: Tensor<2>, batch: &Batch, device: &Device) -> Tensor<1> {
    let n = exp.dim();
    let u = matrix(&batch.ut, batch.rows, n, device);
    match (&batch.tangent, &exp.geometry) {
        (Tangent::Full, _) => flow_matching_loss(w, u, &batch.weights),
        (Tangent::Dense(p), _) => {
            parallel_loss(projectors(p, batch.rows, n, device), w, u, &batch.weights)
        }
        (Tangent::Rotations(r), ExperimentGeometry::Rotations(blocks)) => {
            let rotations =
                Tensor::<3>::from_data(TensorData::new(r.clone(), [r.len() / 9, 3, 3]), device);
            rotation_parallel_loss(rotations, blocks.offsets(), w, u, &batch.weights)
        }
        (Tangent::Rotations(_), ExperimentGeometry::Proxies(_)) => {
            unreachable!("rotations come from rotation blocks")
        }
    }
}

fn optimizer(config: &ExperimentConfig) -> ModuleOptimizer {
    let o = &config.optimizer;
    AdamWConfig::new()
        .with_beta_1(o.beta1 as f32)
        .with_beta_2(o.beta2 as f32)
        .with_epsilon(o.eps as f32)
        .with_weight_decay(o.weight_decay as f32)
        .init()
}

/// Name of the validation metric that selects checkpoints.
pub fn selection_metric(config: &ExperimentConfig) -> &'static str {
    match (config.train.select, config.experiment.method) {
        (Selection::IntegratedScore, _) => "val_score",
        (Selection::Velocity, Method::Msfm) => "val_parallel",
        (Selection::Velocity, Method::Fm) => "val_loss",
    }
}

/// Training metrics summed since the last train record.
#[derive(Default)]
struct Window {
    loss: Option<Tensor<1>>,
    normal: f64,
    grad: f64,
    steps: usize,
}

impl Window {
    /// A window a paused run left part-way, continued on `device`: the loss sum goes back
    /// into a tensor of the device's float type, which holds it exactly (it was read from one),
    /// so the next additions round as an unpaused run's do.
    fn resumed(sums: Option<WindowSums>, device: &Device) -> Self {
        let Some(sums) = sums else { return Self::default() };
        Self {
            loss: Some(Tensor::from_data(TensorData::from([sums.loss]), device)),
            normal: sums.normal,
            grad: sums.grad,
            steps: sums.steps,
        }
    }

    /// The sums to save with a checkpoint; none when the window is empty. A sum that is not
    /// finite would not survive JSON, and the next record would stop the run for it anyway.
    fn sums(&self, step: usize) -> Result<Option<WindowSums>, TrainError> {
        if self.steps == 0 {
            return Ok(None);
        }
        let loss = self.loss_sum();
        for (metric, value) in
            [("train loss", loss), ("normal residual", self.normal), ("gradient norm", self.grad)]
        {
            if !value.is_finite() {
                return Err(TrainError::Diverged { step, metric, value });
            }
        }
        Ok(Some(WindowSums { loss, normal: self.normal, grad: self.grad, steps: self.steps }))
    }

    /// The training losses summed on the device, read back (one sync).
    fn loss_sum(&self) -> f64 {
        self.loss.clone().map_or(0.0, |w| w.into_scalar::<f64>())
    }
}

/// What one [`Trainer::step`] did.
#[derive(Clone, Debug, PartialEq)]
pub struct StepReport {
    /// Updates done after this one.
    pub step: usize,
    /// The train record written at this step, if one was due.
    pub train: Option<MetricsRecord>,
    /// The validation record written at this step, if one was due.
    pub val: Option<MetricsRecord>,
}

/// A training run in a run directory, driven one update at a time: [`Trainer::start`] or
/// [`Trainer::resume`], then [`Trainer::step`] (which logs, validates and checkpoints when the
/// config says so) or [`Trainer::run`] to the end.
pub struct Trainer {
    exp: Experiment,
    run_dir: PathBuf,
    device: Device,
    autodiff: Device,
    /// The live weights; taken only for the optimizer's update, so that no second reference
    /// keeps it from updating the parameter tensors in place.
    model: Option<VelocityNet>,
    ema: Option<VelocityNet>,
    optim: ModuleOptimizer,
    rng: ChaCha8Rng,
    state: TrainerState,
    log: MetricsLog,
    selection: Option<(TrainingSearch, Device)>,
    validation: Batch,
    score_set: Option<ScoreSet>,
    indices: BatchIndices,
    /// Batches drawn ahead of their steps, in step order.
    prefetched: std::collections::VecDeque<Prefetched>,
    bundle: BundleFiles,
    window: Window,
    summary: String,
    saved_at: usize,
    /// Held while this trainer owns the run directory.
    _lock: std::fs::File,
}

impl Trainer {
    /// A fresh run of `config` in `run_dir` on `device` (a plain device; autodiff is added
    /// here). Refuses a directory that already holds checkpoints.
    pub fn start(
        config: &ExperimentConfig,
        run_dir: &Path,
        device: &Device,
    ) -> Result<Self, TrainError> {
        Self::open(config, run_dir, device, false)
    }

    /// Continues the run in `run_dir` from `checkpoints/last` exactly: weights, EMA, optimizer
    /// moments, step, RNG position, selection state.
    pub fn resume(
        config: &ExperimentConfig,
        run_dir: &Path,
        device: &Device,
    ) -> Result<Self, TrainError> {
        Self::open(config, run_dir, device, true)
    }

    fn open(
        config: &ExperimentConfig,
        run_dir: &Path,
        device: &Device,
        resume: bool,
    ) -> Result<Self, TrainError> {
        let config = &ExperimentConfig { data: config.data.with_recorded_root(), ..config.clone() };
        let autodiff = device.clone().autodiff();
        let train_cfg = &config.train;
        std::fs::create_dir_all(run_dir).map_err(|e| TrainError::io(run_dir, e))?;
        let lock = lock_run(run_dir)?;
        if !resume {
            if checkpoint::is_complete(run_dir, Which::Last) {
                return Err(TrainError::Checkpoint {
                    path: run_dir.to_path_buf(),
                    message:
                        "already holds a run; resume it with --resume or choose another --run-dir"
                            .into(),
                });
            }
            // A start that stopped before its first checkpoint left nothing to continue; a
            // run with a saved version, however damaged, is never cleared to start again.
            let versions = checkpoint::versions(run_dir, Which::Last);
            if !versions.is_empty() {
                return Err(saving::damaged(run_dir, Which::Last, &versions));
            }
            let partial = RunDir::new(run_dir).checkpoints();
            if partial.exists() {
                std::fs::remove_dir_all(&partial).map_err(|e| TrainError::io(&partial, e))?;
            }
        }
        write_atomic(&RunDir::new(run_dir).config(), config.to_toml()?.as_bytes())?;
        let exp = Experiment::build(config, Some(run_dir))?;
        if let Some(normalization) = exp.task.normalization() {
            let path = RunDir::new(run_dir).normalization();
            write_atomic(&path, pretty_json(&path, normalization)?.as_bytes())?;
        }
        let bundle = BundleFiles::of(config, exp.task.as_ref(), &exp.geometry, run_dir)?;

        let mut model = exp.init_network(&autodiff, config.experiment.seed)?;
        let mut ema = (train_cfg.ema_decay > 0.0).then(|| model.valid());
        let mut optim = optimizer(config);
        let mut rng = ChaCha8Rng::seed_from_u64(config.experiment.seed);
        let mut state = TrainerState {
            step: 0,
            rng_word_pos: "0".into(),
            best_metric: None,
            best_step: 0,
            stopped_early: false,
            select_metric: selection_metric(config).into(),
            best_score: None,
            window: None,
            log: None,
        };
        let mut resumed = None;
        if resume {
            // Every checkpoint is checked byte for byte and against this run before anything
            // continues from it; the best too, which the run's last evaluation reads.
            for which in [Which::Best, Which::Last] {
                let dir = checkpoint::existing_dir(run_dir, which);
                if which == Which::Last || dir.exists() {
                    let manifest = Manifest::verify(&dir)?;
                    bundle.check_same_run(&dir, &manifest)?;
                    resumed = Some(manifest);
                }
            }
            let loaded =
                checkpoint::load(run_dir, Which::Last, model.clone(), Some(optim.clone()))?;
            model = loaded.model;
            ema = loaded.ema.or(ema);
            optim = loaded.optimizer.ok_or_else(|| TrainError::Checkpoint {
                path: checkpoint::checkpoint_dir(run_dir, Which::Last),
                message: "optimizer.bpk missing".into(),
            })?;
            state = loaded.state;
            let pos: u128 = state.rng_word_pos.parse().map_err(|_| TrainError::Checkpoint {
                path: checkpoint::checkpoint_dir(run_dir, Which::Last),
                message: format!(
                    "state.json rng_word_pos = {:?} is not an integer",
                    state.rng_word_pos
                ),
            })?;
            rng.set_word_pos(pos);
        }
        let log = MetricsLog::open(
            &RunDir::new(run_dir).metrics_log(),
            resume.then_some((state.step, state.log.as_ref())),
        )?;

        let mut val_rng = ChaCha8Rng::seed_from_u64(config.experiment.seed ^ VALIDATION_SEED_SALT);
        let selection = match (config.experiment.method, &exp.geometry) {
            (Method::Msfm, ExperimentGeometry::Proxies(proxies)) => {
                TrainingSearch::new(proxies, device).map(|s| (s, device.clone()))
            }
            _ => None,
        };
        let val_rows = exp.validation_rows();
        let validation = draw_batch(
            &exp,
            selection.as_ref(),
            val_rows,
            train_cfg.val_size,
            &mut val_rng,
            |r| (0..train_cfg.val_size).map(|_| r.random_range(0..val_rows.len())).collect(),
        )?;
        let scored = train_cfg.select == Selection::IntegratedScore || train_cfg.track_score;
        let score_set = scored.then(|| ScoreSet::draw(&exp, val_rows, config.experiment.seed));
        let indices = BatchIndices {
            order: train_cfg.batches,
            rows: exp.training().len(),
            batch: train_cfg.batch_size,
            seed: config.experiment.seed,
            epoch: None,
        };
        // The last checkpoint's manifest (verified above) claims an epoch no digest covers.
        if let Some(manifest) = resumed
            && manifest.epoch != indices.epoch_of(state.step)
        {
            return Err(TrainError::Checkpoint {
                path: checkpoint::existing_dir(run_dir, Which::Last).join(MANIFEST_FILE),
                message: format!(
                    "epoch = {:?}, but step {} of this run completes epoch {:?}",
                    manifest.epoch,
                    state.step,
                    indices.epoch_of(state.step)
                ),
            });
        }
        let saved_at = state.step;
        let window = Window::resumed(state.window.take(), device);
        Ok(Self {
            exp,
            run_dir: run_dir.to_path_buf(),
            device: device.clone(),
            autodiff,
            model: Some(model),
            ema,
            optim,
            rng,
            state,
            log,
            selection,
            validation,
            score_set,
            indices,
            prefetched: std::collections::VecDeque::new(),
            bundle,
            window,
            summary: String::new(),
            saved_at,
            _lock: lock,
        })
    }

    fn live(&self) -> &VelocityNet {
        self.model.as_ref().expect("the weights are back after every update")
    }

    /// The loop's state: step, selection, stopping.
    pub fn state(&self) -> &TrainerState {
        &self.state
    }

    /// Whether the run has reached its last step or stopped early.
    pub fn done(&self) -> bool {
        self.state.step >= self.exp.config.train.steps || self.state.stopped_early
    }

    /// One optimizer update; writes the train record, validates and checkpoints when due.
    pub fn step(&mut self) -> Result<StepReport, TrainError> {
        let exp = &self.exp;
        let train_cfg = &exp.config.train;
        let step = self.state.step;
        // The next batch does not depend on the weights. With an idle core it is drawn while
        // the optimizer updates them (below), its geometry (MSFM's proxy search) on the core
        // the serial update leaves idle; without one (a one-thread pool, or a GPU search,
        // which stays on the calling thread) the next [`DRAWN_AHEAD`] are drawn now, back to
        // back. Each is drawn from a copy of the RNG, so a checkpoint holds the position after
        // its own step's batch, and a resumed run draws the same batches again.
        let overlap = self.selection.is_none() && rayon::current_num_threads() > 1;
        if self.prefetched.front().is_none_or(|next| next.step != step) {
            let ahead = if overlap { 1 } else { DRAWN_AHEAD };
            let steps = step..(step + ahead).min(train_cfg.steps).max(step + 1);
            self.prefetched =
                draw_ahead(exp, self.selection.as_ref(), &mut self.indices, steps, &self.rng)
                    .into();
        }
        let next = self.prefetched.pop_front().expect("a batch is drawn for every step");
        self.rng = next.rng;
        let batch = next.batch?;
        // The weights are taken for the update and put back on every path out, failures included.
        let model = self.model.take().expect("the weights are back after every update");
        let autodiff = &self.autodiff;
        let (loss, mut grads) = match model.loss_and_gradients(&batch.inputs(), autodiff, |w| {
            velocity_loss(exp, w, &batch, autodiff)
        }) {
            Ok(done) => done,
            Err(e) => {
                self.model = Some(model);
                return Err(e.into());
            }
        };
        self.window.loss = Some(match self.window.loss.take() {
            Some(w) => w + loss,
            None => loss,
        });
        let lr = learning_rate(train_cfg, exp.config.optimizer.lr, step);
        let (window, optim, ema) = (&mut self.window, &mut self.optim, &mut self.ema);
        let update = || {
            if train_cfg.grad_clip > 0.0 {
                window.grad += clip_global_norm(&model, &mut grads, train_cfg.grad_clip);
            }
            let model = optim.step(lr, model, grads);
            if let Some(e) = ema.take() {
                *ema = Some(update_ema(e, &model, train_cfg.ema_decay, step));
            }
            model
        };
        let (model, prefetched) = if step + 1 < train_cfg.steps && overlap {
            let (rng, indices) = (&self.rng, &mut self.indices);
            rayon::join(update, || draw_ahead(exp, None, indices, step + 1..step + 2, rng))
        } else {
            (update(), Vec::new())
        };
        self.prefetched.extend(prefetched);
        self.model = Some(model);
        self.state.step += 1;
        self.window.normal += batch.normal;
        self.window.steps += 1;

        let step = self.state.step;
        let validate_now = step.is_multiple_of(train_cfg.val_every) || step == train_cfg.steps;
        let mut report = StepReport { step, train: None, val: None };
        if step.is_multiple_of(train_cfg.log_every) || validate_now {
            report.train = Some(self.record_train(lr)?);
        }
        if validate_now {
            report.val = Some(self.validate()?);
        }
        Ok(report)
    }

    /// Writes the train record of the steps since the last one.
    fn record_train(&mut self, lr: f64) -> Result<MetricsRecord, TrainError> {
        let window = std::mem::take(&mut self.window);
        let steps = window.steps as f64;
        let mean = window.loss_sum() / steps;
        if !mean.is_finite() {
            return Err(TrainError::Diverged {
                step: self.state.step,
                metric: "train loss",
                value: mean,
            });
        }
        let mut record = MetricsRecord::new(self.state.step, RecordSplit::Train);
        record.lr = Some(lr);
        let mut shown = Vec::new();
        match self.exp.config.experiment.method {
            Method::Msfm => {
                let normal = window.normal / steps;
                (record.parallel, record.normal, record.total) =
                    (Some(mean), Some(normal), Some(mean + normal));
                shown.extend([("parallel", mean), ("normal", normal), ("total", mean + normal)]);
            }
            Method::Fm => {
                record.loss = Some(mean);
                shown.push(("loss", mean));
            }
        }
        if self.exp.config.train.grad_clip > 0.0 {
            let grad = window.grad / steps;
            record.grad_norm = Some(grad);
            shown.push(("grad_norm", grad));
        }
        self.log.record(&record)?;
        self.summary =
            shown.iter().map(|(k, v)| format!("{k} {v:.4}")).collect::<Vec<_>>().join(" ");
        Ok(record)
    }

    /// Validates the evaluation weights (the EMA when kept) on the fixed tuples (and the
    /// integrated score when it selects or is tracked), keeps the best checkpoint (and the
    /// score's best beside it when tracked), decides early stopping and writes
    /// `checkpoints/last`.
    pub fn validate(&mut self) -> Result<MetricsRecord, TrainError> {
        let exp = &self.exp;
        let train_cfg = &exp.config.train;
        let eval_net = self.ema.clone().unwrap_or_else(|| self.live().valid());
        let velocity =
            batch_loss(exp, &eval_net, &self.validation, &self.device).into_scalar::<f64>();
        let mut record = MetricsRecord::new(self.state.step, RecordSplit::Val);
        match exp.config.experiment.method {
            Method::Msfm => {
                let normal = self.validation.normal;
                (record.val_parallel, record.val_normal, record.val_total) =
                    (Some(velocity), Some(normal), Some(velocity + normal));
            }
            Method::Fm => record.val_loss = Some(velocity),
        }
        let score = match &self.score_set {
            Some(set) => Some(set.score(exp, &eval_net, exp.validation_rows(), &self.device)?),
            None => None,
        };
        record.val_score = score;
        record.epoch = self.indices.epoch_of(self.state.step);
        self.log.record(&record)?;
        let value = match train_cfg.select {
            Selection::IntegratedScore => {
                score.expect("the score set exists when the score selects")
            }
            Selection::Velocity => velocity,
        };
        let state = &mut self.state;
        state.rng_word_pos = self.rng.get_word_pos().to_string();
        state.log = Some(self.log.digest()?);
        let epoch = self.indices.epoch_of(state.step);
        if state.best_metric.is_none_or(|best| value < best) {
            state.best_metric = Some(value);
            state.best_step = state.step;
            saving::save(
                &self.run_dir,
                Which::Best,
                &eval_net,
                None,
                None,
                state,
                &self.bundle,
                epoch,
            )?;
        }
        if let (true, Some(score)) = (train_cfg.track_score, score)
            && state.best_score.is_none_or(|(best, _)| score < best)
        {
            state.best_score = Some((score, state.step));
            saving::save(
                &self.run_dir,
                Which::BestScore,
                &eval_net,
                None,
                None,
                state,
                &self.bundle,
                epoch,
            )?;
        }
        if train_cfg.patience_steps > 0 && state.step - state.best_step >= train_cfg.patience_steps
        {
            state.stopped_early = true;
        }
        self.save_last()?;
        Ok(record)
    }

    fn save_last(&mut self) -> Result<(), TrainError> {
        self.state.rng_word_pos = self.rng.get_word_pos().to_string();
        self.state.log = Some(self.log.digest()?);
        let epoch = self.indices.epoch_of(self.state.step);
        let state =
            TrainerState { window: self.window.sums(self.state.step)?, ..self.state.clone() };
        saving::save(
            &self.run_dir,
            Which::Last,
            self.live(),
            self.ema.as_ref(),
            Some(&self.optim),
            &state,
            &self.bundle,
            epoch,
        )?;
        self.saved_at = self.state.step;
        Ok(())
    }

    /// Steps until the end of the run (or `until_step` updates, leaving a resumable
    /// checkpoint), then writes `timing.json`.
    pub fn run(
        &mut self,
        until_step: Option<usize>,
        observer: &mut dyn TrainObserver,
    ) -> Result<TrainOutcome, TrainError> {
        let total = self.exp.config.train.steps;
        let stop_at = until_step.unwrap_or(total).min(total);
        // Wall time of this call (a resumed run starts counting again).
        let started = std::time::Instant::now();
        let first_step = self.state.step;
        // Resident memory after each validation: a leak shows as growth from one to the next.
        let mut resident_at_validation = Vec::new();
        while self.state.step < stop_at && !self.state.stopped_early {
            if self.step()?.val.is_some()
                && let Some(resident) = memory::resident()
            {
                resident_at_validation.push((self.state.step, resident.now));
            }
            observer.step(self.state.step, total, &self.summary);
        }
        if self.saved_at != self.state.step {
            // Paused between validations: leave a checkpoint to resume from.
            self.save_last()?;
        }
        // Wall time is kept out of metrics.jsonl, which must not depend on the machine.
        let seconds = started.elapsed().as_secs_f64();
        let steps = self.state.step - first_step;
        let timing = serde_json::json!({
            "steps_this_call": steps,
            "seconds": seconds,
            "steps_per_second": steps as f64 / seconds,
            "threads": rayon::current_num_threads(),
            "peak_resident_bytes": memory::resident().map(|r| r.peak),
            "resident_bytes_at_validation": resident_at_validation,
        });
        write_atomic(&RunDir::new(&self.run_dir).timing(), timing.to_string().as_bytes())?;
        Ok(TrainOutcome {
            steps: self.state.step,
            best_step: self.state.best_step,
            best_metric: self.state.best_metric.unwrap_or(f64::NAN),
            select_metric: self.state.select_metric.clone(),
            stopped_early: self.state.stopped_early,
            finished: self.done(),
        })
    }
}

/// Trains `config` in `run_dir` on `device`: a fresh [`Trainer::start`] or, with `resume`,
/// [`Trainer::resume`], run to the end or paused after `until_step` updates.
///
/// A run resumed before its first checkpoint starts over. A fresh run that fails before its
/// first checkpoint (bad data, divergence) removes the directory it made, so the next start
/// is not blocked by it.
pub fn train(
    config: &ExperimentConfig,
    run_dir: &Path,
    device: &Device,
    resume: bool,
    until_step: Option<usize>,
    observer: &mut dyn TrainObserver,
) -> Result<TrainOutcome, TrainError> {
    let created = !run_dir.exists();
    // A run resumed before its first checkpoint starts over; one whose checkpoint is damaged
    // is refused by `Trainer::start`, which names the versions that remain.
    let resume = resume && checkpoint::is_complete(run_dir, Which::Last);
    let outcome = if resume {
        Trainer::resume(config, run_dir, device)
    } else {
        Trainer::start(config, run_dir, device)
    }
    .and_then(|mut trainer| trainer.run(until_step, observer));
    if outcome.is_err() && created && !checkpoint::is_complete(run_dir, Which::Last) {
        let _ = std::fs::remove_dir_all(run_dir);
    }
    outcome
}

/// Locks `run_dir/.lock` for the caller's lifetime; a second writer is refused.
fn lock_run(run_dir: &Path) -> Result<std::fs::File, TrainError> {
    let path = RunDir::new(run_dir).lock();
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(|e| TrainError::io(&path, e))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => Err(TrainError::Checkpoint {
            path,
            message: "another msfm train owns this run directory (its lock is held); wait for it or choose another --run-dir".into(),
        }),
        Err(std::fs::TryLockError::Error(e)) => Err(TrainError::io(&path, e)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn epochs(rows: usize, batch: usize) -> BatchIndices {
        BatchIndices { order: BatchOrder::Epochs, rows, batch, seed: 3, epoch: None }
    }

    #[test]
    fn epoch_batches_cover_every_row_once_and_resume_identically() {
        let (rows, batch) = (1_000, 64);
        let mut walk = epochs(rows, batch);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let spe = walk.steps_per_epoch();
        assert_eq!(spe, 16);
        let all: Vec<Vec<usize>> = (0..3 * spe).map(|s| walk.at(s, &mut rng)).collect();
        for (s, b) in all.iter().enumerate() {
            assert_eq!(b.len(), walk.rows_at(s));
        }
        for epoch in all.chunks(spe) {
            let mut seen: Vec<usize> = epoch.iter().flatten().copied().collect();
            seen.sort_unstable();
            assert_eq!(seen, (0..rows).collect::<Vec<_>>());
        }
        assert_ne!(all[0], all[spe], "each epoch has its own order");
        // A fresh walker (a resumed run) starting mid-epoch draws the same rows.
        let mut resumed = epochs(rows, batch);
        for (s, rows) in all.iter().enumerate().skip(20) {
            assert_eq!(&resumed.at(s, &mut rng), rows);
        }
    }
}
