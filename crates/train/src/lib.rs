//! Training and sampling flow-matching policies: the experiment config, the custom Burn loop
//! (AdamW, warmup + cosine, global-norm clipping, EMA, validation-based selection, early
//! stopping, atomic checkpoints, exact resume) and a `Policy` that samples from a checkpoint.
//!
//! Everything that differs between datasets sits behind the [`Task`] trait (`task/`): a new
//! task is its `[data]` keys (`config/data.rs`, one variant of [`DataSection`]), a
//! [`TaskSection`] for them and a [`Task`] implementation; the [`Trainer`] and the [`Policy`]
//! never look at the data kind. The modules layer without circles: the config's schema
//! (`config/`) at the bottom, the tasks above it, and reading and validating a config
//! (`resolve/`) above both.
//!
//! Every checkpoint is a self-contained policy bundle ([`Manifest`]): [`Deployed`] plans from
//! one with no data at hand, through the task's [`Deployment`] (observation in, commands out).

mod bundle;
mod checkpoint;
mod config;
mod error;
mod experiment;
mod export;
pub mod memory;
mod metrics;
mod network;
mod optim;
mod policy;
mod resolve;
mod samples;
mod sampling;
mod saving;
mod score;
mod scoring;
mod selection;
pub mod task;
mod trainer;

pub use bundle::{
    BUNDLE_FORMAT, DATA_FILE, Deployed, ExportedBundle, FileDigest, MANIFEST_FILE, Manifest,
    export_bundle,
};
pub use checkpoint::{STATE_FILE, TrainerState, Which, WindowSums, checkpoint_dir, existing_dir};
pub use config::*;
pub use error::TrainError;
pub use experiment::{Experiment, Prior, init_network};
pub use export::{Exported, export_run, load_safetensors, save_safetensors};
pub use metrics::{
    LogDigest, MetricsLog, MetricsRecord, RecordSplit, nullable, read_json, read_jsonl,
    write_atomic,
};
pub use msfm_run::{ATLAS_CACHE, CONFIG_FILE, NORMALIZATION_FILE, RunDir};
pub use network::{PlanRows, Planner, RegressionInputs, VelocityNet, is_cpu};
pub use optim::{clip_global_norm, learning_rate, update_ema};
pub use policy::Policy;
pub use samples::{Evaluation, Samples, Summary};
pub use sampling::{SampleRequest, SampledRun, sample_run};
pub use score::{ScoreTerms, integrated_score, token_score};
pub use scoring::ScoreSet;
pub use task::{
    ActionFormat, Deployment, ExperimentGeometry, ObservationKey, PlanView, SplitRows, Task,
    TaskMetrics, TaskSection,
};
pub use trainer::{
    Quiet, StepReport, TrainObserver, TrainOutcome, Trainer, selection_metric, train,
};
