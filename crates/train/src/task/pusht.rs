//! Push-T (Appendix G): the real replay (zarr)'s 8-step pusher-target horizons, conditioned on
//! the pusher and block state, min–max normalised on the training episodes and decoded back to
//! workspace pixels (`replay.rs` with the Push-T layout).

use std::path::{Path, PathBuf};

use msfm_data::{Normalization, pusht};

use super::replay::{ReplayDeployment, ReplaySource, ReplayTask, SplitKeys, under_root};
use super::{Deployment, ObservationKey, Task, TaskSection};
use crate::config::{ExperimentConfig, Layout, PushtSection, SplitKind, nonzero};
use crate::error::TrainError;

impl PushtSection {
    fn data_root(&self) -> PathBuf {
        self.root.clone().unwrap_or_else(msfm_data::default_root)
    }

    fn split_keys(&self, root: &Path) -> SplitKeys<'static> {
        SplitKeys {
            kind: self.split,
            file: Some(under_root(root, &self.split_file)),
            val_episodes: self.val_episodes,
            test_episodes: self.test_episodes,
            seed: self.split_seed,
            file_key: "data.split_file",
        }
    }
}

/// gym-pusht sends its state vector under this key.
const STATE_KEY: &str = "state";

impl TaskSection for PushtSection {
    fn state_dim(&self) -> usize {
        self.horizon * pusht::ACTION_DIM
    }

    fn cond_dim(&self) -> usize {
        pusht::COND_DIM
    }

    fn horizon(&self) -> usize {
        self.horizon
    }

    fn root(&self) -> Option<&Path> {
        self.root.as_deref()
    }

    fn validate(&self, _config: &ExperimentConfig) -> Result<(), TrainError> {
        nonzero("data.horizon", self.horizon)?;
        self.split_keys(&self.data_root()).validate()
    }

    fn has_integrated_score(&self) -> bool {
        true
    }

    fn data_files(&self) -> Vec<PathBuf> {
        let root = self.data_root();
        let mut files = vec![pusht::replay_path(&root)];
        if self.split == SplitKind::File {
            files.push(under_root(&root, &self.split_file));
        }
        files
    }

    fn load(&self, config: &ExperimentConfig) -> Result<Box<dyn Task>, TrainError> {
        let root = self.data_root();
        let dataset = pusht::replay_path(&root);
        let replay = pusht::open(&dataset)?;
        let source = ReplaySource {
            about: serde_json::json!({"format": "zarr v2 (data/state, data/action, meta/episode_ends)"}),
            split: self.split_keys(&root),
            root,
            dataset,
            layout: Layout::Pusht,
            horizon: self.horizon,
            state_key: STATE_KEY,
            score_actions: config.train.score_actions,
        };
        Ok(Box::new(ReplayTask::new(&replay, source)?))
    }

    fn deployment(
        &self,
        _config: &ExperimentConfig,
        normalization: Option<&Normalization>,
    ) -> Result<Box<dyn Deployment>, TrainError> {
        ReplayDeployment::saved(
            normalization,
            Layout::Pusht,
            self.horizon,
            ObservationKey { key: STATE_KEY.into(), width: pusht::STATE_DIM },
            pusht::ACTION_DIM,
        )
    }
}
