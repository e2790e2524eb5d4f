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

use crate::bundle::{BundleFiles, STATE_FILE};
use crate::error::{TrainError, pretty_json};
use crate::metrics::LogDigest;
use crate::network::VelocityNet;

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
fn legacy_backup_dir(run_dir: &Path, which: Which) -> PathBuf {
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

/// Writes a checkpoint atomically, with the run's bundle files (the resolved config, the
/// normalisation, the atlas) and their manifest beside the weights. `ema` is saved as `ema.bpk`
/// when present and is then the evaluation weights; the optimizer only when given (the best
/// checkpoint is for evaluation and omits it). `epoch` is the epoch `state.step` completes.
///
/// The files go to a temporary directory, which becomes the version `<name>.<step>`; then the
/// link `<name>` is replaced by one to it in a single rename, so a reader finds the old or the
/// new checkpoint and never neither. Versions older than the one before are removed.
#[allow(clippy::too_many_arguments)]
pub(crate) fn save(
    run_dir: &Path,
    which: Which,
    model: &VelocityNet,
    ema: Option<&VelocityNet>,
    optimizer: Option<&ModuleOptimizer>,
    state: &TrainerState,
    bundle: &BundleFiles,
    epoch: Option<usize>,
) -> Result<(), TrainError> {
    let root = RunDir::new(run_dir).checkpoints();
    std::fs::create_dir_all(&root).map_err(|e| TrainError::io(&root, e))?;
    let tmp = root.join(format!(".{}.tmp", which.name()));
    remove_if_present(&tmp)?;
    std::fs::create_dir_all(&tmp).map_err(|e| TrainError::io(&tmp, e))?;
    let record_err = |path: &Path, e: &dyn std::fmt::Debug| TrainError::Checkpoint { path: path.to_path_buf(), message: format!("{e:?}") };
    let model_path = tmp.join("model.bpk");
    model.clone().save_file(&model_path).map_err(|e| record_err(&model_path, &e))?;
    if let Some(ema) = ema {
        let path = tmp.join("ema.bpk");
        ema.clone().save_file(&path).map_err(|e| record_err(&path, &e))?;
    }
    if let Some(optimizer) = optimizer {
        let path = tmp.join("optimizer.bpk");
        optimizer.save(&path).map_err(|e| record_err(&path, &e))?;
    }
    let state_json = pretty_json(&tmp.join(STATE_FILE), state)?;
    std::fs::write(tmp.join(STATE_FILE), state_json).map_err(|e| TrainError::io(tmp.join(STATE_FILE), e))?;
    bundle.write(&tmp, if ema.is_some() { "ema.bpk" } else { "model.bpk" }, state.step, epoch)?;

    let version = format!("{}.{:08}", which.name(), state.step);
    let version_dir = root.join(&version);
    remove_if_present(&version_dir)?;
    std::fs::rename(&tmp, &version_dir).map_err(|e| TrainError::io(&version_dir, e))?;
    let link = checkpoint_dir(run_dir, which);
    let mut previous = std::fs::read_link(&link).ok().and_then(|target| target.file_name().map(|n| n.to_string_lossy().into_owned()));
    if previous.is_none() && link.is_dir() {
        // The older layout kept the files in `<name>` itself: it becomes the version before.
        let migrated = format!("{}.legacy", which.name());
        remove_if_present(&root.join(&migrated))?;
        std::fs::rename(&link, root.join(&migrated)).map_err(|e| TrainError::io(&link, e))?;
        previous = Some(migrated);
    }
    let new_link = root.join(format!(".{}.link", which.name()));
    let _ = std::fs::remove_file(&new_link);
    std::os::unix::fs::symlink(&version, &new_link).map_err(|e| TrainError::io(&new_link, e))?;
    std::fs::rename(&new_link, &link).map_err(|e| TrainError::io(&link, e))?;

    // Keep the version just replaced for readers still inside it; older ones go.
    let prefix = format!("{}.", which.name());
    let entries = std::fs::read_dir(&root).map_err(|e| TrainError::io(&root, e))?;
    for entry in entries.filter_map(Result::ok) {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with(&prefix) && name != version && Some(&name) != previous.as_ref() {
            remove_if_present(&entry.path())?;
        }
    }
    remove_if_present(&legacy_backup_dir(run_dir, which))
}

fn remove_if_present(dir: &Path) -> Result<(), TrainError> {
    match std::fs::remove_dir_all(dir) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(TrainError::io(dir, e)),
        _ => Ok(()),
    }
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

/// The refusal for a run whose `which` checkpoint is damaged while versions of it remain: the
/// versions that still verify are named, and nothing is deleted.
pub(crate) fn damaged(run_dir: &Path, which: Which, versions: &[PathBuf]) -> TrainError {
    let intact: Vec<String> = versions
        .iter()
        .filter(|v| crate::bundle::Manifest::verify(v).is_ok())
        .map(|v| v.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default())
        .collect();
    let advice = match intact.last() {
        Some(name) => format!(
            "intact: {}; continue from the newest with `ln -sfn {name} {}` and --resume",
            intact.join(", "),
            checkpoint_dir(run_dir, which).display()
        ),
        None => "no version of it verifies; start a new run in another --run-dir".into(),
    };
    TrainError::Checkpoint {
        path: checkpoint_dir(run_dir, which),
        message: format!("damaged (no whole checkpoint behind the link), and nothing was deleted; {advice}"),
    }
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
    let bad = |e: &dyn std::fmt::Debug| TrainError::Checkpoint { path: path.to_path_buf(), message: format!("{e:?}") };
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
pub fn load(run_dir: &Path, which: Which, template: VelocityNet, optimizer: Option<ModuleOptimizer>) -> Result<Loaded, TrainError> {
    let dir = existing_dir(run_dir, which);
    if !dir.join(STATE_FILE).exists() {
        return Err(TrainError::Checkpoint {
            path: dir,
            message: "no checkpoint here (was the run started with this run directory?)".into(),
        });
    }
    let bad = |path: PathBuf, e: &dyn std::fmt::Debug| TrainError::Checkpoint { path, message: format!("{e:?}") };
    let state_path = dir.join(STATE_FILE);
    let text = std::fs::read_to_string(&state_path).map_err(|e| TrainError::io(&state_path, e))?;
    let state: TrainerState = serde_json::from_str(&text).map_err(|e| bad(state_path.clone(), &e))?;
    let model = load_weights(template.clone(), &dir.join("model.bpk"))?;
    let ema_path = dir.join("ema.bpk");
    let ema = if ema_path.exists() { Some(load_weights(template.valid(), &ema_path)?) } else { None };
    let optimizer = match optimizer {
        Some(optimizer) if dir.join("optimizer.bpk").exists() => {
            let path = dir.join("optimizer.bpk");
            Some(optimizer.from_bytes(read_whole(&path)?).map_err(|e| bad(path.clone(), &e))?)
        }
        _ => None,
    };
    Ok(Loaded { model, ema, optimizer, state })
}
