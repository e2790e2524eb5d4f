//! What the workspace's tests share, and only its tests (every crate takes it as a
//! dev-dependency; xtask takes the configs for its behaviour check):
//!
//! - `device()` (feature `device`): the CPU backend `$MSFM_DEVICE` names, so that one suite
//!   runs on flex and on ndarray (`cargo xtask test` runs both);
//! - [`workspace`], [`config`] and [`shared_data`]: the checkout's configs and the read-only
//!   data beside it, wherever the test runs from;
//! - [`ELLIPSE_TINY`], [`PUSHT_TINY`] and [`SQUARE_SHORT`]: overrides that make the shipped
//!   configs train in seconds, and [`sets`] to pass them to the binary;
//! - [`scratch_run`]: a run directory inside a temporary folder removed with it.

use std::path::{Path, PathBuf};

/// The CPU device `$MSFM_DEVICE` names: ndarray for `ndarray`, flex for anything else.
#[cfg(feature = "device")]
pub fn device() -> burn::tensor::Device {
    #[allow(deprecated)]
    if std::env::var("MSFM_DEVICE").as_deref() == Ok("ndarray") {
        burn::tensor::Device::ndarray()
    } else {
        burn::tensor::Device::flex()
    }
}

/// The workspace root (the checkout).
pub fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// `configs/<name>` of the checkout.
pub fn config(name: &str) -> PathBuf {
    workspace().join("configs").join(name)
}

/// `crates/testkit/fixtures/<name>`: small datasets written by the real libraries, kept in the
/// repository (each fixture's writer is named in its test).
pub fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures").join(name)
}

/// Copies the directory tree `from` to `to` (a dataset to damage in a test).
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

/// The shared, read-only data root beside the checkout (`../shared/data`).
pub fn shared_data() -> PathBuf {
    workspace().join("../shared/data")
}

/// The ellipse configs in seconds: 30 updates, validated every 10 on 64 tuples.
pub const ELLIPSE_TINY: [&str; 3] = ["train.steps=30", "train.val_every=10", "train.val_size=64"];

/// One epoch of Push-T (76 updates) validated once, without early stopping, and 64 test plans.
pub const PUSHT_TINY: [&str; 4] =
    ["train.steps=76", "train.patience_steps=0", "sample.count=64", "train.val_size=256"];

/// The Square dataset of 158 training horizons with real robosuite physics.
pub const SQUARE_FIXTURE: &str = "data.path=\"robomimic/square_ph_sim_fixture.hdf5\"";

/// Square on [`SQUARE_FIXTURE`]: 40 updates of 32 (8 epochs), scored every 20 on 8 examples × 2
/// draws, then one plan per validation horizon (43) with the configs' 20-step RK4 sampler.
pub const SQUARE_SHORT: [&str; 10] = [
    SQUARE_FIXTURE,
    "train.steps=40",
    "train.batch_size=32",
    "train.warmup_steps=5",
    "train.val_every=20",
    "train.log_every=10",
    "train.val_size=64",
    "train.score_examples=8",
    "train.score_draws=2",
    "sample.trajectories=1",
];

/// `overrides` as the binary's flags: `--set <override>` each.
pub fn sets(overrides: &[&str]) -> Vec<String> {
    overrides.iter().flat_map(|o| ["--set".to_string(), o.to_string()]).collect()
}

/// `overrides` as `ExperimentConfig::load` takes them.
pub fn owned(overrides: &[&str]) -> Vec<String> {
    overrides.iter().map(|o| o.to_string()).collect()
}

/// A run directory `run` inside a fresh temporary folder (not created: a run makes its own),
/// and the folder, which removes everything when dropped.
pub fn scratch_run() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().expect("a temporary folder");
    let run = dir.path().join("run");
    (dir, run)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_lead_to_the_checkout_and_the_shared_data() {
        assert!(config("ellipse_msfm.toml").is_file());
        assert!(workspace().join("Cargo.toml").is_file());
        assert!(shared_data().join("pusht").is_dir());
    }

    #[test]
    fn overrides_become_set_flags() {
        assert_eq!(sets(&["a=1", "b=2"]), ["--set", "a=1", "--set", "b=2"]);
        assert_eq!(owned(&ELLIPSE_TINY).len(), 3);
    }

    #[test]
    fn a_scratch_run_lies_in_its_folder_and_goes_with_it() {
        let (dir, run) = scratch_run();
        assert!(run.starts_with(dir.path()) && !run.exists());
        let folder = dir.path().to_path_buf();
        drop(dir);
        assert!(!folder.exists());
    }
}
