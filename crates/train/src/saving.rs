//! Saving checkpoints: the weights, the trainer state and the run's bundle files written as one
//! new version behind the checkpoint's link, and the refusal that names the versions still
//! intact when the link's target is damaged. Kept apart from `checkpoint` (the layout and
//! loading), which the bundle reads, so neither imports the other.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::ModuleOptimizer;
use msfm_run::RunDir;

use crate::bundle::{BundleFiles, Manifest};
use crate::checkpoint::{STATE_FILE, TrainerState, Which, checkpoint_dir, legacy_backup_dir};
use crate::error::{TrainError, pretty_json};
use crate::network::VelocityNet;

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
    let record_err = |path: &Path, e: &dyn std::fmt::Debug| TrainError::Checkpoint {
        path: path.to_path_buf(),
        message: format!("{e:?}"),
    };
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
    std::fs::write(tmp.join(STATE_FILE), state_json)
        .map_err(|e| TrainError::io(tmp.join(STATE_FILE), e))?;
    bundle.write(&tmp, if ema.is_some() { "ema.bpk" } else { "model.bpk" }, state.step, epoch)?;

    let version = format!("{}.{:08}", which.name(), state.step);
    let version_dir = root.join(&version);
    remove_if_present(&version_dir)?;
    std::fs::rename(&tmp, &version_dir).map_err(|e| TrainError::io(&version_dir, e))?;
    let link = checkpoint_dir(run_dir, which);
    let mut previous = std::fs::read_link(&link)
        .ok()
        .and_then(|target| target.file_name().map(|n| n.to_string_lossy().into_owned()));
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

/// The refusal for a run whose `which` checkpoint is damaged while versions of it remain: the
/// versions that still verify are named, and nothing is deleted.
pub(crate) fn damaged(run_dir: &Path, which: Which, versions: &[PathBuf]) -> TrainError {
    let intact: Vec<String> = versions
        .iter()
        .filter(|v| Manifest::verify(v).is_ok())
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
        message: format!(
            "damaged (no whole checkpoint behind the link), and nothing was deleted; {advice}"
        ),
    }
}
