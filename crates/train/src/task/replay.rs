//! What Push-T and LeRobot datasets share: an episodic replay's action horizons, conditioned on
//! the state at their first step, min–max normalised on the training episodes, decoded back to
//! raw actions, and scored by their leading actions. The [`Layout`] says how the state and
//! actions are read; the section (`pusht.rs`, `lerobot.rs`) says where the replay comes from.

use std::path::{Path, PathBuf};

use msfm_data::{
    Condition, EpisodeSplit, Horizons, MinMax, Normalization, Replay, TargetSet, pusht,
};

use super::{
    ActionFormat, Deployment, ObservationKey, PlanView, SplitRows, Task, TaskMetrics,
    mean_squared_error, saved_normalization,
};
use crate::config::{Layout, Split, SplitKind, nonzero};
use crate::error::TrainError;
use crate::samples::Samples;

/// Side of the Push-T workspace in pixels: decoded targets are clipped to `[0, 512]`.
const WORKSPACE: f64 = 512.0;

impl Layout {
    fn condition(self) -> Condition {
        match self {
            Self::State => Condition::State,
            Self::Pusht => Condition::Pusht,
        }
    }

    /// Condition features already in `[-1, 1]`, which normalisation keeps as they are.
    fn unnormalized_conditions(self) -> &'static [usize] {
        match self {
            Self::State => &[],
            // cos θ and sin θ.
            Self::Pusht => &[4, 5],
        }
    }
}

/// The episode split a section's keys name: the lists of `file`, or a seeded random one.
pub(super) struct SplitKeys<'a> {
    pub kind: SplitKind,
    pub file: Option<PathBuf>,
    pub val_episodes: usize,
    pub test_episodes: usize,
    pub seed: u64,
    /// The key naming the file, for errors.
    pub file_key: &'a str,
}

impl SplitKeys<'_> {
    pub(super) fn validate(&self) -> Result<(), TrainError> {
        match self.kind {
            SplitKind::Random => {
                nonzero("data.val_episodes", self.val_episodes)?;
                nonzero("data.test_episodes", self.test_episodes)
            }
            SplitKind::File if self.file.is_none() => Err(crate::config::invalid(
                self.file_key,
                "(absent)",
                "split = \"file\" needs the split file (JSON lists train, val, test)",
            )),
            SplitKind::File => Ok(()),
        }
    }

    fn split(&self, episodes: usize) -> Result<EpisodeSplit, TrainError> {
        Ok(match (self.kind, &self.file) {
            (SplitKind::File, Some(file)) => EpisodeSplit::from_file(file, episodes)?,
            _ => EpisodeSplit::random(episodes, self.val_episodes, self.test_episodes, self.seed)?,
        })
    }
}

/// A split file named relative to the data root unless absolute.
pub(super) fn under_root(root: &Path, file: &Path) -> PathBuf {
    if file.is_absolute() { file.to_path_buf() } else { root.join(file) }
}

/// A replay's policy for a client: the state vector in, raw actions out.
pub(super) struct ReplayDeployment {
    pub normalization: Normalization,
    pub layout: Layout,
    pub horizon: usize,
    /// The observation key a client sends the state under, and its width.
    pub state: ObservationKey,
    pub action_width: usize,
}

impl ReplayDeployment {
    /// The deployment of a policy trained under `normalization` (which a checkpoint carries).
    pub(super) fn saved(
        normalization: Option<&Normalization>,
        layout: Layout,
        horizon: usize,
        state: ObservationKey,
        action_width: usize,
    ) -> Result<Box<dyn Deployment>, TrainError> {
        let normalization = saved_normalization(
            normalization,
            "a policy trained on demonstrations decodes with the normalisation it was trained under",
        )?;
        Ok(Box::new(Self {
            normalization: normalization.clone(),
            layout,
            horizon,
            state,
            action_width,
        }))
    }

    /// Normalised plans in raw units (Push-T: clipped to the workspace), one per plan.
    fn raw(&self, plans: &[f64]) -> Vec<Vec<f64>> {
        let mut raw = plans.to_vec();
        self.normalization.target.invert(&mut raw);
        if self.layout == Layout::Pusht {
            raw.iter_mut().for_each(|v| *v = v.clamp(0.0, WORKSPACE));
        }
        raw.chunks(self.horizon * self.action_width).map(<[f64]>::to_vec).collect()
    }
}

impl Deployment for ReplayDeployment {
    fn observation(&self) -> Vec<ObservationKey> {
        vec![self.state.clone()]
    }

    /// The state as recorded, or Push-T's `[agent x, agent y, block x, block y, block angle]`
    /// → `[p_a, p_b, cos θ, sin θ]`.
    fn condition(&self, current: &[f64], _previous: Option<&[f64]>) -> Vec<f64> {
        match self.layout {
            Layout::State => current.to_vec(),
            Layout::Pusht => pusht::condition_of(std::array::from_fn(|k| current[k])).to_vec(),
        }
    }

    fn normalize_conditions(&self, raw: &[f64]) -> Vec<f64> {
        let mut normalized = raw.to_vec();
        self.normalization.condition.apply(&mut normalized);
        normalized
    }

    fn decode_observed(
        &self,
        plans: &[f64],
        _raw_conditions: &[f64],
    ) -> Result<Vec<Vec<f64>>, TrainError> {
        Ok(self.raw(plans))
    }

    fn actions(&self) -> ActionFormat {
        ActionFormat {
            width: self.action_width,
            count: self.horizon,
            // The receding-horizon protocol of `msfm eval pusht`: execute the first, replan.
            execute: 1,
            layout: match self.layout {
                Layout::Pusht => {
                    "absolute pusher target [x, y] in pixels, clipped to [0, 512]²".into()
                }
                Layout::State => "the dataset's action vector, in its own units".into(),
            },
        }
    }
}

/// The integrated score of a replay: the squared error per value of the first `actions`
/// actions of every plan against its demonstration, `Σ_p Σ_{j<actions} ‖a_pj − a*_pj‖² /
/// (width · actions · plans)`, in the units of `truth`; plan `p` is scored against row
/// `rows[p]`.
fn leading_action_mse(
    plans: &[f64],
    truth: &TargetSet,
    rows: &[usize],
    actions: usize,
    action_width: usize,
) -> f64 {
    let width = actions * action_width;
    mean_squared_error(
        plans
            .chunks(truth.dim)
            .zip(rows)
            .map(|(plan, &row)| (&plan[..width], &truth.target(row)[..width])),
    )
}

/// Where a replay came from and how to read it.
pub(super) struct ReplaySource<'a> {
    /// The data root the section resolved.
    pub root: PathBuf,
    /// The dataset itself (the zarr or the LeRobot directory).
    pub dataset: PathBuf,
    /// What `msfm inspect` shows of the dataset's format.
    pub about: serde_json::Value,
    pub layout: Layout,
    pub horizon: usize,
    pub split: SplitKeys<'a>,
    /// The observation key of the state.
    pub state_key: &'a str,
    /// Leading actions of a plan the integrated score compares.
    pub score_actions: usize,
}

/// A replay's splits and the normalisation fitted on the training episodes.
pub(super) struct ReplayTask {
    root: PathBuf,
    dataset: PathBuf,
    about: serde_json::Value,
    train: SplitRows,
    val: SplitRows,
    test: SplitRows,
    /// Incomplete horizons dropped at episode ends, per split (train, val, test).
    dropped: [usize; 3],
    deployment: ReplayDeployment,
    score_actions: usize,
}

impl ReplayTask {
    pub(super) fn new(replay: &Replay, source: ReplaySource<'_>) -> Result<Self, TrainError> {
        let split = source.split.split(replay.episodes())?;
        let (layout, horizon) = (source.layout, source.horizon);
        let horizons = |episodes: &[usize]| replay.horizons(episodes, horizon, layout.condition());
        let train = horizons(&split.train);
        let (target_what, condition_what) = match layout {
            Layout::Pusht => ("data (pusher actions)", "data (states)"),
            Layout::State => ("data (actions)", "data (states)"),
        };
        let normalization = Normalization {
            target: MinMax::fit(&train.set.targets, replay.action_width, &[], target_what)?,
            condition: MinMax::fit(
                &train.set.conditions,
                train.set.cond_dim,
                layout.unnormalized_conditions(),
                condition_what,
            )?,
        };
        let rows = |episodes: &[usize], horizons: Horizons| {
            let mut normalized = horizons.set.clone();
            normalization.target.apply(&mut normalized.targets);
            normalization.condition.apply(&mut normalized.conditions);
            (
                SplitRows { normalized, raw: horizons.set, episodes: episodes.len() },
                horizons.dropped,
            )
        };
        let (val, val_dropped) = rows(&split.val, horizons(&split.val));
        let (test, test_dropped) = rows(&split.test, horizons(&split.test));
        let (train, train_dropped) = rows(&split.train, train);
        let deployment = ReplayDeployment {
            normalization,
            layout,
            horizon,
            state: ObservationKey { key: source.state_key.into(), width: replay.state_width },
            action_width: replay.action_width,
        };
        Ok(Self {
            root: source.root,
            dataset: source.dataset,
            about: source.about,
            train,
            val,
            test,
            dropped: [train_dropped, val_dropped, test_dropped],
            deployment,
            score_actions: source.score_actions,
        })
    }

    fn rows(&self, split: Split) -> &SplitRows {
        match split {
            Split::Train => &self.train,
            Split::Val => &self.val,
            Split::Test => &self.test,
        }
    }
}

impl Task for ReplayTask {
    fn training(&self) -> &TargetSet {
        &self.train.normalized
    }

    fn validation(&self) -> &TargetSet {
        &self.val.normalized
    }

    fn split(&self, split: Split) -> Result<Option<&SplitRows>, TrainError> {
        Ok(Some(self.rows(split)))
    }

    fn normalization(&self) -> Option<&Normalization> {
        Some(&self.deployment.normalization)
    }

    fn decode(&self, plans: &[f64], _split: Split) -> Result<Vec<Vec<f64>>, TrainError> {
        Ok(self.deployment.raw(plans))
    }

    fn metrics(&self, samples: &Samples) -> Result<TaskMetrics, TrainError> {
        let Some(split) = samples.split else { return Ok(TaskMetrics::default()) };
        let rows = self.rows(split);
        let against = |plans: &'_ [Vec<f64>], truth: &'_ TargetSet| {
            mean_squared_error(
                plans.iter().enumerate().map(|(i, plan)| (plan.as_slice(), truth.target(i))),
            )
        };
        Ok(TaskMetrics {
            action_mse: Some(against(&samples.decoded, &rows.raw)),
            action_mse_normalized: Some(against(&samples.points, &rows.normalized)),
            ..TaskMetrics::default()
        })
    }

    fn score(&self, plans: &[f64], truth: &TargetSet, rows: &[usize]) -> Result<f64, TrainError> {
        Ok(leading_action_mse(plans, truth, rows, self.score_actions, self.deployment.action_width))
    }

    fn summary(&self) -> serde_json::Value {
        let split = |rows: &SplitRows, dropped: usize| {
            serde_json::json!({"episodes": rows.episodes, "samples": rows.raw.len(),
                               "complete_horizons": rows.raw.len(), "dropped_horizons": dropped})
        };
        let rule = match self.deployment.layout {
            Layout::Pusht => {
                "x̂ = 2(x − min)/(max − min) − 1 per feature, min/max over the training split; \
                 the 8 horizon steps share the pusher's x and y; cos θ and sin θ are kept as they are"
            }
            Layout::State => {
                "x̂ = 2(x − min)/(max − min) − 1 per feature, min/max over the training split; \
                 the horizon steps share each action coordinate's"
            }
        };
        serde_json::json!({
            "data_root": self.root.display().to_string(),
            "dataset": self.dataset.display().to_string(),
            "source": self.about,
            "splits": {
                "train": split(&self.train, self.dropped[0]),
                "val": split(&self.val, self.dropped[1]),
                "test": split(&self.test, self.dropped[2]),
            },
            "normalization": {
                "rule": rule,
                "target": self.deployment.normalization.target,
                "condition": self.deployment.normalization.condition,
            },
        })
    }

    fn plan_view(&self) -> PlanView {
        if self.deployment.action_width == 2 { PlanView::Waypoints } else { PlanView::Commands }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_score_compares_only_the_leading_actions_of_each_plan_with_its_row() {
        let truth = TargetSet {
            dim: 4,
            targets: vec![0.0, 0.0, 9.0, 9.0, 1.0, 1.0, 9.0, 9.0],
            conditions: Vec::new(),
            cond_dim: 0,
            mask: Vec::new(),
        };
        // Plan 0 against row 1 is off by (1, 3) in its first action; its second never counts.
        let plans = [2.0, 4.0, -5.0, 7.0, 0.0, 2.0, 0.0, 0.0];
        let want = ((1.0 + 9.0) + (0.0 + 4.0)) / 4.0;
        assert_eq!(leading_action_mse(&plans, &truth, &[1, 0], 1, 2), want);
        let both = ((1.0 + 9.0 + 14.0f64.powi(2) + 4.0) + (4.0 + 81.0 + 81.0)) / 8.0;
        assert_eq!(leading_action_mse(&plans, &truth, &[1, 0], 2, 2), both);
        // Four 1-d actions a plan: the first two of each count.
        let as_1d = ((1.0 + 9.0) + (4.0 + 0.0)) / 4.0;
        assert_eq!(leading_action_mse(&plans, &truth, &[1, 0], 2, 1), as_1d);
    }
}
