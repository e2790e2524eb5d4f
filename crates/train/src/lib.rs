//! Training and sampling flow-matching policies: the experiment config, the custom Burn loop
//! (AdamW, warmup + cosine, global-norm clipping, EMA, validation-based selection, early
//! stopping, atomic checkpoints, exact resume) and a `Policy` that samples from a checkpoint.

mod checkpoint;
mod config;
mod error;
mod experiment;
mod export;
mod metrics;
mod network;
mod optim;
mod policy;
mod score;
mod selection;
mod trainer;

pub use checkpoint::{TrainerState, Which, checkpoint_dir};
pub use config::*;
pub use error::TrainError;
pub use experiment::{ATLAS_CACHE, Decoder, Demonstrations, Experiment, ExperimentGeometry, Prior, SplitRows, TOKEN_LOSS_WEIGHTS};
pub use export::{Exported, export_run, load_safetensors, save_safetensors};
pub use metrics::{MetricsLog, write_atomic};
pub use network::{Planner, VelocityNet};
pub use optim::{clip_global_norm, learning_rate, update_ema};
pub use policy::{Evaluation, Policy, Samples, Summary};
pub use score::{ScoreSet, integrated_score, token_score};
pub use trainer::{NORMALIZATION_FILE, Quiet, TrainObserver, TrainOutcome, selection_metric, train};
