//! Checkpoints: `checkpoints/{best,last}/` (and `best_score/` when `train.track_score`), each
//! holding the model, the EMA, the optimizer state, the trainer state (step, RNG position,
//! selection and stopping bookkeeping) and the resolved config. Each is also a policy bundle (`bundle.rs`): its manifest lists what planning needs.
//! A checkpoint directory is written whole under a temporary name and swapped in by
//! renames, so a crash leaves either the old or the new checkpoint, never a mix.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::store::ModuleRecord;
use burn::tensor::Bytes;
use msfm_run::RunDir;
use serde::{Deserialize, Serialize};

use crate::error::TrainError;
use crate::metrics::LogDigest;
use crate::network::VelocityNet;

/// The trainer state's file name.
pub const STATE_FILE: &str = "state.json";

/// Which checkpoint.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Which {
    /// Best by the validation selection metric.
    Best,
    /// The most recent.
    Last,
    /// Best by the integrated score, kept beside `Best` when `train.track_score`.
    BestScore,
}

impl Which {
    /// `best` or `last`, as directory and file names spell it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Best => "best",
            Self::Last => "last",
            Self::BestScore => "best_score",
        }
    }
}

/// The loop's own state, saved beside the weights.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct TrainerState {
    /// Optimizer updates done.
    pub step: usize,
    /// Position of the host RNG stream (ChaCha8 word position), as a decimal string.
    pub rng_word_pos: String,
    /// Best validation selection metric so far.
    pub best_metric: Option<f64>,
    /// Step at which it was reached.
    pub best_step: usize,
    /// Whether early stopping ended the run.
    pub stopped_early: bool,
    /// Name of the selection metric.
    pub select_metric: String,
    /// `train.track_score`: the best integrated score so far and the step it was reached at.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub best_score: Option<(f64, usize)>,
    /// The train record's sums so far, when the run was paused (`--until-step`) between two
    /// records: the resumed run's record then averages the same steps as an unpaused run's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub window: Option<WindowSums>,
    /// The `metrics.jsonl` records written up to this checkpoint (absent in checkpoints from
    /// before log digests): a resume refuses a log that no longer holds them whole.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log: Option<LogDigest>,
}

/// The sums behind a train record, over the updates since the last one.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct WindowSums {
    /// Sum of the updates' training losses, as the device's float type summed them.
    pub loss: f64,
    /// Sum of their normal residuals.
    pub normal: f64,
    /// Sum of their gradient norms before clipping.
    pub grad: f64,
    /// How many updates.
    pub steps: usize,
}

/// Path of a run's checkpoint: `checkpoints/<best|last>`, a symbolic link to the version
/// directory `checkpoints/<name>.<step>` that holds the files.
pub fn checkpoint_dir(run_dir: &Path, which: Which) -> PathBuf {
    RunDir::new(run_dir).checkpoints().join(which.name())
}

/// Where runs written before versioned checkpoints left one mid-swap.
pub(crate) fn legacy_backup_dir(run_dir: &Path, which: Which) -> PathBuf {
    RunDir::new(run_dir).checkpoints().join(format!(".{}.old", which.name()))
}

/// The version directory `which` points at now, resolved once: a reader that takes every file
/// from it sees one whole checkpoint, even while training moves the link to a newer one (the
/// version before stays on disk until the next save). Falls back to the backup an interrupted
/// swap of the older layout left.
pub fn existing_dir(run_dir: &Path, which: Which) -> PathBuf {
    let dir = checkpoint_dir(run_dir, which);
    if let Ok(resolved) = std::fs::canonicalize(&dir) {
        return resolved;
    }
    let backup = legacy_backup_dir(run_dir, which);
    if backup.exists() { backup } else { dir }
}

/// Whether the run has a whole `which` checkpoint (a version appears only once complete).
pub(crate) fn is_complete(run_dir: &Path, which: Which) -> bool {
    existing_dir(run_dir, which).join(STATE_FILE).is_file()
}

/// The saved versions of `which` (`checkpoints/<name>.<step>` and the older layouts' copies),
/// oldest first: anything a save finished, however damaged since. An interrupted first save
/// leaves only its temporary directory, which is not one.
pub(crate) fn versions(run_dir: &Path, which: Which) -> Vec<PathBuf> {
    let root = RunDir::new(run_dir).checkpoints();
    let prefix = format!("{}.", which.name());
    let mut found: Vec<PathBuf> = std::fs::read_dir(&root)
        .into_iter()
        .flatten()
        .filter_map(Result::ok)
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .map(|e| e.path())
        .collect();
    found.sort();
    let link = checkpoint_dir(run_dir, which);
    if link.is_dir() && std::fs::read_link(&link).is_err() {
        found.push(link);
    }
    found.extend([legacy_backup_dir(run_dir, which)].into_iter().filter(|b| b.exists()));
    found
}

/// A burnpack file's bytes, read now. Burn's file loaders keep the path and read each tensor
/// when it is first used, so a checkpoint that a running training swaps out after loading
/// would fail the reader's next forward pass.
fn read_whole(path: &Path) -> Result<Bytes, TrainError> {
    Ok(Bytes::from_bytes_vec(std::fs::read(path).map_err(|e| TrainError::io(path, e))?))
}

/// Network weights from a burnpack file into `template` (its architecture and device), read
/// whole (see [`read_whole`]).
pub(crate) fn load_weights(template: VelocityNet, path: &Path) -> Result<VelocityNet, TrainError> {
    let bad = |e: &dyn std::fmt::Debug| TrainError::Checkpoint {
        path: path.to_path_buf(),
        message: format!("{e:?}"),
    };
    let record = ModuleRecord::from_bytes(read_whole(path)?).map_err(|e| bad(&e))?;
    template.try_load_record(record).map_err(|e| bad(&e))
}

/// A checkpoint read back from disk.
pub struct Loaded {
    /// Live weights.
    pub model: VelocityNet,
    /// EMA weights, if the run keeps them.
    pub ema: Option<VelocityNet>,
    /// Optimizer state, if saved.
    pub optimizer: Option<ModuleOptimizer>,
    /// Trainer state.
    pub state: TrainerState,
}

/// Loads a checkpoint into freshly initialised modules (`template` gives the architecture, on
/// the device the weights should live on). Falls back to the backup left by an interrupted swap.
pub fn load(
    run_dir: &Path,
    which: Which,
    template: VelocityNet,
    optimizer: Option<ModuleOptimizer>,
) -> Result<Loaded, TrainError> {
    let dir = existing_dir(run_dir, which);
    if !dir.join(STATE_FILE).exists() {
        return Err(TrainError::Checkpoint {
            path: dir,
            message: "no checkpoint here (was the run started with this run directory?)".into(),
        });
    }
    let bad = |path: PathBuf, e: &dyn std::fmt::Debug| TrainError::Checkpoint {
        path,
        message: format!("{e:?}"),
    };
    let state_path = dir.join(STATE_FILE);
    let text = std::fs::read_to_string(&state_path).map_err(|e| TrainError::io(&state_path, e))?;
    let state: TrainerState =
        serde_json::from_str(&text).map_err(|e| bad(state_path.clone(), &e))?;
    let model = load_weights(template.clone(), &dir.join("model.bpk"))?;
    let ema_path = dir.join("ema.bpk");
    let ema =
        if ema_path.exists() { Some(load_weights(template.valid(), &ema_path)?) } else { None };
    let optimizer = match optimizer {
        Some(optimizer) if dir.join("optimizer.bpk").exists() => {
            let path = dir.join("optimizer.bpk");
            Some(optimizer.from_bytes(read_whole(&path)?).map_err(|e| bad(path.clone(), &e))?)
        }
        _ => None,
    };
    Ok(Loaded { model, ema, optimizer, state })
}
