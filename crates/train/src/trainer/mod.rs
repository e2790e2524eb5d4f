//! The custom training loop: host-seeded batches, the parallel loss with the normal residual
//! reported beside it, AdamW with warmup + cosine, global-norm clipping, EMA, validation on fixed
//! tuples, selection of the best checkpoint, early stopping, and exact resume, as a
//! [`Trainer`] that can be driven one update at a time.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::{AdamWConfig, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use msfm_flow::tensor::{matrix, projectors};
use msfm_flow::{flow_matching_loss, parallel_loss, rotation_parallel_loss};
use msfm_run::RunDir;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::bundle::{BundleFiles, MANIFEST_FILE, Manifest};
use crate::checkpoint::{self, TrainerState, Which};
use crate::config::{ExperimentConfig, Method, Selection};
use crate::error::{TrainError, pretty_json};
use crate::experiment::Experiment;
use crate::memory::{self, DRAWN_AHEAD};
use crate::metrics::{MetricsLog, MetricsRecord, RecordSplit, write_atomic};
use crate::network::VelocityNet;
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

mod batches;
mod window;

use batches::{Batch, BatchIndices, Prefetched, Tangent, draw_ahead, draw_batch};
use window::Window;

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

    /// Opens a run in a few steps: claim the directory, write the run's files, start from
    /// fresh weights or restore the last checkpoint, then draw what validation holds fixed.
    fn open(
        config: &ExperimentConfig,
        run_dir: &Path,
        device: &Device,
        resume: bool,
    ) -> Result<Self, TrainError> {
        let config = &ExperimentConfig { data: config.data.with_recorded_root(), ..config.clone() };
        let autodiff = device.clone().autodiff();
        let lock = claim(run_dir, resume)?;
        let (exp, bundle) = write_run_files(config, run_dir)?;
        let mut start = Start::fresh(&exp, &autodiff)?;
        let verified = if resume { Some(start.restore(run_dir, &bundle)?) } else { None };
        let log = MetricsLog::open(
            &RunDir::new(run_dir).metrics_log(),
            resume.then_some((start.state.step, start.state.log.as_ref())),
        )?;
        let HeldOut { selection, validation, score_set } = held_out(&exp, device)?;
        let train_cfg = &config.train;
        let indices = BatchIndices {
            order: train_cfg.batches,
            rows: exp.training().len(),
            batch: train_cfg.batch_size,
            seed: config.experiment.seed,
            epoch: None,
        };
        if let Some(manifest) = verified {
            check_epoch(&manifest, &indices, start.state.step, run_dir)?;
        }
        let Start { model, ema, optim, rng, mut state } = start;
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
        // The evaluation weights alone: a best checkpoint is never resumed from.
        let (run_dir, bundle) = (&self.run_dir, &self.bundle);
        let save_best = |which: Which, state: &TrainerState| {
            saving::save(run_dir, which, &eval_net, None, None, state, bundle, epoch)
        };
        if state.best_metric.is_none_or(|best| value < best) {
            state.best_metric = Some(value);
            state.best_step = state.step;
            save_best(Which::Best, state)?;
        }
        if let (true, Some(score)) = (train_cfg.track_score, score)
            && state.best_score.is_none_or(|(best, _)| score < best)
        {
            state.best_score = Some((score, state.step));
            save_best(Which::BestScore, state)?;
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
            "cpu": msfm_nn::CpuReport::detect(),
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

/// Makes and locks `run_dir`. A fresh start refuses a directory that holds a run, or any saved
/// version of one however damaged, and clears what a start that stopped before its first
/// checkpoint left.
fn claim(run_dir: &Path, resume: bool) -> Result<std::fs::File, TrainError> {
    std::fs::create_dir_all(run_dir).map_err(|e| TrainError::io(run_dir, e))?;
    let lock = lock_run(run_dir)?;
    if resume {
        return Ok(lock);
    }
    if checkpoint::is_complete(run_dir, Which::Last) {
        return Err(TrainError::Checkpoint {
            path: run_dir.to_path_buf(),
            message: "already holds a run; resume it with --resume or choose another --run-dir"
                .into(),
        });
    }
    let versions = checkpoint::versions(run_dir, Which::Last);
    if !versions.is_empty() {
        return Err(saving::damaged(run_dir, Which::Last, &versions));
    }
    let partial = RunDir::new(run_dir).checkpoints();
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(|e| TrainError::io(&partial, e))?;
    }
    Ok(lock)
}

/// Writes the resolved config and the normalisation into the run, and builds the experiment
/// and the files every checkpoint bundles.
fn write_run_files(
    config: &ExperimentConfig,
    run_dir: &Path,
) -> Result<(Experiment, BundleFiles), TrainError> {
    write_atomic(&RunDir::new(run_dir).config(), config.to_toml()?.as_bytes())?;
    let exp = Experiment::build(config, Some(run_dir))?;
    if let Some(normalization) = exp.task.normalization() {
        let path = RunDir::new(run_dir).normalization();
        write_atomic(&path, pretty_json(&path, normalization)?.as_bytes())?;
    }
    let bundle = BundleFiles::of(config, exp.task.as_ref(), &exp.geometry, run_dir)?;
    Ok((exp, bundle))
}

/// What the loop starts from: weights, EMA, optimizer moments, RNG and loop state.
struct Start {
    model: VelocityNet,
    ema: Option<VelocityNet>,
    optim: ModuleOptimizer,
    rng: ChaCha8Rng,
    state: TrainerState,
}

impl Start {
    /// Step 0: the seeded initial weights (the EMA a copy of them) and fresh moments.
    fn fresh(exp: &Experiment, autodiff: &Device) -> Result<Self, TrainError> {
        let config = &exp.config;
        let model = exp.init_network(autodiff, config.experiment.seed)?;
        let ema = (config.train.ema_decay > 0.0).then(|| model.valid());
        let state = TrainerState {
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
        let rng = ChaCha8Rng::seed_from_u64(config.experiment.seed);
        Ok(Self { model, ema, optim: optimizer(config), rng, state })
    }

    /// Continues from `checkpoints/last` exactly. Every checkpoint, the best too (which the
    /// run's last evaluation reads), is checked byte for byte and against this run before
    /// anything continues from it; returns the last one's manifest.
    fn restore(&mut self, run_dir: &Path, bundle: &BundleFiles) -> Result<Manifest, TrainError> {
        let verified = |which: Which| -> Result<Manifest, TrainError> {
            let dir = checkpoint::existing_dir(run_dir, which);
            let manifest = Manifest::verify(&dir)?;
            bundle.check_same_run(&dir, &manifest)?;
            Ok(manifest)
        };
        if checkpoint::existing_dir(run_dir, Which::Best).exists() {
            verified(Which::Best)?;
        }
        let last = verified(Which::Last)?;
        let at_last = || checkpoint::checkpoint_dir(run_dir, Which::Last);
        let loaded =
            checkpoint::load(run_dir, Which::Last, self.model.clone(), Some(self.optim.clone()))?;
        self.model = loaded.model;
        self.ema = loaded.ema.or(self.ema.take());
        self.optim = loaded.optimizer.ok_or_else(|| TrainError::Checkpoint {
            path: at_last(),
            message: "optimizer.bpk missing".into(),
        })?;
        self.state = loaded.state;
        let pos: u128 = self.state.rng_word_pos.parse().map_err(|_| TrainError::Checkpoint {
            path: at_last(),
            message: format!(
                "state.json rng_word_pos = {:?} is not an integer",
                self.state.rng_word_pos
            ),
        })?;
        self.rng.set_word_pos(pos);
        Ok(last)
    }
}

/// What validation holds fixed for the whole run.
struct HeldOut {
    /// MSFM's proxy search on the device, which training batches use too.
    selection: Option<(TrainingSearch, Device)>,
    validation: Batch,
    score_set: Option<ScoreSet>,
}

/// [`HeldOut`], drawn from the validation's own seeded stream: the search, the validation
/// tuples and (when scored) the integrated score's set.
fn held_out(exp: &Experiment, device: &Device) -> Result<HeldOut, TrainError> {
    let config = &exp.config;
    let train_cfg = &config.train;
    let mut val_rng = ChaCha8Rng::seed_from_u64(config.experiment.seed ^ VALIDATION_SEED_SALT);
    let selection = match (config.experiment.method, &exp.geometry) {
        (Method::Msfm, ExperimentGeometry::Proxies(proxies)) => {
            TrainingSearch::new(proxies, device).map(|s| (s, device.clone()))
        }
        _ => None,
    };
    let val_rows = exp.validation_rows();
    let validation =
        draw_batch(exp, selection.as_ref(), val_rows, train_cfg.val_size, &mut val_rng, |r| {
            (0..train_cfg.val_size).map(|_| r.random_range(0..val_rows.len())).collect()
        })?;
    let scored = train_cfg.select == Selection::IntegratedScore || train_cfg.track_score;
    let score_set = scored.then(|| ScoreSet::draw(exp, val_rows, config.experiment.seed));
    Ok(HeldOut { selection, validation, score_set })
}

/// The last checkpoint's manifest (verified, but its epoch is a claim no digest covers) must
/// name the epoch its step completes.
fn check_epoch(
    manifest: &Manifest,
    indices: &BatchIndices,
    step: usize,
    run_dir: &Path,
) -> Result<(), TrainError> {
    if manifest.epoch == indices.epoch_of(step) {
        return Ok(());
    }
    Err(TrainError::Checkpoint {
        path: checkpoint::existing_dir(run_dir, Which::Last).join(MANIFEST_FILE),
        message: format!(
            "epoch = {:?}, but step {step} of this run completes epoch {:?}",
            manifest.epoch,
            indices.epoch_of(step)
        ),
    })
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
