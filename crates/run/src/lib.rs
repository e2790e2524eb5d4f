//! The run directory: every file and folder a run keeps, named here and nowhere else.
//!
//! A run directory (`runs/<experiment.name>` unless `--run-dir` says otherwise) holds
//!
//! ```text
//! config.toml          the resolved config the run trains
//! metrics.jsonl        one record per log window and validation
//! metrics.json         the selected checkpoint's sampled metrics, written at the end
//! timing.json          wall times, threads and resident memory
//! normalization.json   the training split's normalisation (demonstration data)
//! atlas.bin            the affine-proxy atlas cache (unknown manifolds)
//! .lock                held by the one `train` writing the run
//! checkpoints/         best, last (and best_score), each a link to its newest version
//! eval/                closed-loop results, <protocol>.jsonl and <protocol>.json
//! figures/             what `msfm report` draws
//! ```
//!
//! The same names serve inside a checkpoint, which is a policy bundle: its `config.toml`,
//! `normalization.json` and `atlas.bin` are the run's. This crate has no dependencies, so the
//! trainer, the serving and evaluation crates, the binary and xtask all take the names from it
//! and inference never has to reach into the trainer for them.

use std::path::{Path, PathBuf};

/// The resolved config.
pub const CONFIG_FILE: &str = "config.toml";
/// The training log, one JSON record per line.
pub const METRICS_LOG_FILE: &str = "metrics.jsonl";
/// The final metrics of the selected checkpoint.
pub const METRICS_FILE: &str = "metrics.json";
/// Wall times, thread count and resident memory of the run.
pub const TIMING_FILE: &str = "timing.json";
/// The normalisation of demonstration data, derived from the training split.
pub const NORMALIZATION_FILE: &str = "normalization.json";
/// The affine-proxy atlas cache.
pub const ATLAS_CACHE: &str = "atlas.bin";
/// The advisory lock of the run's one writer.
pub const LOCK_FILE: &str = ".lock";
/// The checkpoints folder.
pub const CHECKPOINTS_DIR: &str = "checkpoints";
/// The closed-loop results folder.
pub const EVAL_DIR: &str = "eval";
/// The figures folder.
pub const FIGURES_DIR: &str = "figures";

/// Writes `bytes` to `path` through `.<name>.tmp` beside it, renamed into place, so a reader
/// (or a crash) finds the old file or the new one, never part of one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = path.parent().unwrap_or(Path::new(".")).join(format!(".{name}.tmp"));
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, path)
}

/// What determines a `msfm sample` of a checkpoint, and so its file name.
#[derive(Clone, Copy, Debug)]
pub struct SampleName<'a> {
    /// The checkpoint's training step.
    pub step: usize,
    /// The split planned for (`train`, `val`, `test`).
    pub split: &'a str,
    /// Plans.
    pub count: usize,
    /// Solver steps.
    pub steps: usize,
    /// Source seed.
    pub seed: u64,
}

/// A run directory and the paths of what it holds.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    /// The run directory at `root` (nothing is read or created).
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    /// The directory itself.
    pub fn path(&self) -> &Path {
        &self.root
    }

    /// `config.toml`.
    pub fn config(&self) -> PathBuf {
        self.root.join(CONFIG_FILE)
    }

    /// `metrics.jsonl`.
    pub fn metrics_log(&self) -> PathBuf {
        self.root.join(METRICS_LOG_FILE)
    }

    /// `metrics.json`.
    pub fn metrics(&self) -> PathBuf {
        self.root.join(METRICS_FILE)
    }

    /// `timing.json`.
    pub fn timing(&self) -> PathBuf {
        self.root.join(TIMING_FILE)
    }

    /// `normalization.json`.
    pub fn normalization(&self) -> PathBuf {
        self.root.join(NORMALIZATION_FILE)
    }

    /// `atlas.bin`.
    pub fn atlas_cache(&self) -> PathBuf {
        self.root.join(ATLAS_CACHE)
    }

    /// `.lock`.
    pub fn lock(&self) -> PathBuf {
        self.root.join(LOCK_FILE)
    }

    /// `checkpoints/`.
    pub fn checkpoints(&self) -> PathBuf {
        self.root.join(CHECKPOINTS_DIR)
    }

    /// `eval/`.
    pub fn eval_dir(&self) -> PathBuf {
        self.root.join(EVAL_DIR)
    }

    /// `eval/<name>`: a closed-loop result file.
    pub fn eval_file(&self, name: &str) -> PathBuf {
        self.eval_dir().join(name)
    }

    /// `figures/`.
    pub fn figures(&self) -> PathBuf {
        self.root.join(FIGURES_DIR)
    }

    /// `samples-<checkpoint>.json`: the plans of training's own final evaluation.
    pub fn samples(&self, checkpoint: &str) -> PathBuf {
        self.root.join(format!("samples-{checkpoint}.json"))
    }

    /// `samples-<checkpoint>-step<N>-<split>-n<N>-steps<S>-seed<X>.json`: a later `msfm sample`,
    /// named by everything that determines it, so it never replaces a different one.
    pub fn samples_of(&self, checkpoint: &str, request: &SampleName<'_>) -> PathBuf {
        let SampleName { step, split, count, steps, seed } = request;
        self.root.join(format!(
            "samples-{checkpoint}-step{step}-{split}-n{count}-steps{steps}-seed{seed}.json"
        ))
    }

    /// Whether a run was started here: its resolved config is written before anything else.
    pub fn is_started(&self) -> bool {
        self.config().is_file()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_path_lies_directly_in_the_run_and_the_names_are_distinct() {
        let run = RunDir::new("runs/x");
        let paths = [
            run.config(),
            run.metrics_log(),
            run.metrics(),
            run.timing(),
            run.normalization(),
            run.atlas_cache(),
            run.lock(),
            run.checkpoints(),
            run.eval_dir(),
            run.figures(),
        ];
        for path in &paths {
            assert_eq!(path.parent(), Some(Path::new("runs/x")), "{}", path.display());
        }
        let mut names: Vec<_> = paths.iter().map(|p| p.file_name().unwrap().to_owned()).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), paths.len());
        assert_eq!(run.eval_file("pusht.json"), Path::new("runs/x/eval/pusht.json"));
        assert_eq!(run.samples("best"), Path::new("runs/x/samples-best.json"));
        let name = SampleName { step: 40, split: "val", count: 8, steps: 20, seed: 3 };
        assert_eq!(
            run.samples_of("last", &name),
            Path::new("runs/x/samples-last-step40-val-n8-steps20-seed3.json")
        );
    }

    #[test]
    fn an_atomic_write_replaces_the_file_and_leaves_no_temporary_beside_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("state.json");
        write_atomic(&path, b"one").unwrap();
        write_atomic(&path, b"two").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"two");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        assert!(write_atomic(&dir.path().join("missing/state.json"), b"x").is_err());
    }

    #[test]
    fn a_run_is_started_once_its_config_exists() {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::new(dir.path());
        assert!(!run.is_started());
        std::fs::create_dir(run.config()).unwrap();
        assert!(!run.is_started(), "a folder named config.toml is no config");
        std::fs::remove_dir(run.config()).unwrap();
        std::fs::write(run.config(), "").unwrap();
        assert!(run.is_started());
    }
}
