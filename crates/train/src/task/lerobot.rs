//! A local LeRobot dataset (`[data] kind = "lerobot"`): the horizons of its action column,
//! conditioned on its state column at their first step, as `replay.rs` builds them for the
//! section's layout. With `layout = "pusht"`, a LeRobot copy of the Push-T replay trains exactly
//! as the zarr does.

use std::path::PathBuf;

use msfm_data::{Normalization, lerobot, pusht};

use super::replay::{ReplayDeployment, ReplaySource, ReplayTask, SplitKeys, under_root};
use super::{Deployment, ObservationKey, Task, TaskSection};
use crate::config::{ExperimentConfig, Layout, LerobotSection, SplitKind, invalid, nonzero};
use crate::error::TrainError;

impl LerobotSection {
    fn data_root(&self) -> PathBuf {
        self.root.clone().unwrap_or_else(msfm_data::default_root)
    }

    fn dataset(&self) -> PathBuf {
        under_root(&self.data_root(), &self.path)
    }

    fn split_keys(&self) -> SplitKeys<'static> {
        SplitKeys {
            kind: self.split,
            file: self.split_file.as_ref().map(|f| under_root(&self.data_root(), f)),
            val_episodes: self.val_episodes,
            test_episodes: self.test_episodes,
            seed: self.split_seed,
            file_key: "data.split_file",
        }
    }

    /// The state and action widths the section declares (`layout = "pusht"`: Push-T's 5 and 2).
    fn widths(&self) -> (usize, usize) {
        match self.layout {
            Layout::Pusht => (pusht::STATE_DIM, pusht::ACTION_DIM),
            Layout::State => (self.state_width.unwrap_or(0), self.action_width.unwrap_or(0)),
        }
    }

    /// The observation key a client sends the state under: gym-pusht's `state` for the Push-T
    /// layout (so its client drives either), else the dataset's column name.
    fn state_key(&self) -> &str {
        match self.layout {
            Layout::Pusht => "state",
            Layout::State => &self.state,
        }
    }
}

impl TaskSection for LerobotSection {
    fn state_dim(&self) -> usize {
        self.horizon * self.widths().1
    }

    fn cond_dim(&self) -> usize {
        match self.layout {
            Layout::Pusht => pusht::COND_DIM,
            Layout::State => self.widths().0,
        }
    }

    fn horizon(&self) -> usize {
        self.horizon
    }

    fn root(&self) -> Option<&std::path::Path> {
        self.root.as_deref()
    }

    fn validate(&self, _config: &ExperimentConfig) -> Result<(), TrainError> {
        nonzero("data.horizon", self.horizon)?;
        let (state, action) = self.widths();
        for (key, declared, implied) in [
            ("data.state_width", self.state_width, state),
            ("data.action_width", self.action_width, action),
        ] {
            match (self.layout, declared) {
                (Layout::State, None | Some(0)) => {
                    let column = if key == "data.state_width" { &self.state } else { &self.action };
                    let found = lerobot::read_info(&self.dataset())
                        .ok()
                        .and_then(|info| info.features.get(column).cloned())
                        .map_or_else(
                            || "see its shape in meta/info.json".to_string(),
                            |f| {
                                format!(
                                    "{column} is {} of shape {:?} in meta/info.json",
                                    f.dtype, f.shape
                                )
                            },
                        );
                    return Err(invalid(
                        key,
                        declared.map_or("(absent)".into(), |w| w.to_string()),
                        &format!("layout = \"state\" needs the column's width: {found}"),
                    ));
                }
                (Layout::Pusht, Some(w)) if w != implied => {
                    return Err(invalid(
                        key,
                        w,
                        "layout = \"pusht\" reads 5-value states and 2-value actions",
                    ));
                }
                _ => {}
            }
        }
        self.split_keys().validate()
    }

    fn has_integrated_score(&self) -> bool {
        true
    }

    fn data_files(&self) -> Vec<PathBuf> {
        let mut files = vec![self.dataset()];
        if let (SplitKind::File, Some(file)) = (self.split, &self.split_file) {
            files.push(under_root(&self.data_root(), file));
        }
        files
    }

    fn load(&self, config: &ExperimentConfig) -> Result<Box<dyn Task>, TrainError> {
        let dataset = self.dataset();
        let (info, replay) = lerobot::open(&dataset, &self.state, &self.action)?;
        let (state, action) = self.widths();
        for (key, declared, column, found) in [
            ("data.state_width", state, &self.state, replay.state_width),
            ("data.action_width", action, &self.action, replay.action_width),
        ] {
            if declared != found {
                return Err(invalid(
                    key,
                    declared,
                    &format!("{} holds {found} values a frame in {}", column, dataset.display()),
                ));
            }
        }
        let about = serde_json::json!({
            "format": format!("LeRobot {}", info.codebase_version),
            "robot_type": info.robot_type,
            "fps": info.fps,
            "episodes": info.total_episodes,
            "frames": info.total_frames,
            "state": {"column": self.state, "width": replay.state_width},
            "action": {"column": self.action, "width": replay.action_width},
        });
        let source = ReplaySource {
            about,
            split: self.split_keys(),
            root: self.data_root(),
            dataset,
            layout: self.layout,
            horizon: self.horizon,
            state_key: self.state_key(),
            score_actions: config.train.score_actions,
        };
        Ok(Box::new(ReplayTask::new(&replay, source)?))
    }

    fn deployment(
        &self,
        _config: &ExperimentConfig,
        normalization: Option<&Normalization>,
    ) -> Result<Box<dyn Deployment>, TrainError> {
        let (state, action) = self.widths();
        ReplayDeployment::saved(
            normalization,
            self.layout,
            self.horizon,
            ObservationKey { key: self.state_key().into(), width: state },
            action,
        )
    }
}
