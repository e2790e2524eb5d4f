//! Push-T (Appendix G): the real replay's 8-step pusher-target horizons, conditioned on the
//! pusher and block state, min–max normalised on the training episodes and decoded back to
//! workspace pixels.

use std::path::{Path, PathBuf};

use msfm_data::{EpisodeSplit, MinMax, Normalization, PushtReplay, TargetSet, pusht};

use super::{
    ActionFormat, Deployment, ObservationKey, PlanView, SplitRows, Task, TaskMetrics, TaskSection,
    mean_squared_error, saved_normalization,
};
use crate::config::{ExperimentConfig, PushtSection, Split, SplitKind, nonzero};
use crate::error::TrainError;
use crate::samples::Samples;

impl PushtSection {
    fn data_root(&self) -> PathBuf {
        self.root.clone().unwrap_or_else(msfm_data::default_root)
    }

    fn split_path(&self, root: &Path) -> PathBuf {
        if self.split_file.is_absolute() {
            self.split_file.clone()
        } else {
            root.join(&self.split_file)
        }
    }
}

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
        if self.split == SplitKind::Random {
            nonzero("data.val_episodes", self.val_episodes)?;
            nonzero("data.test_episodes", self.test_episodes)?;
        }
        Ok(())
    }

    fn has_integrated_score(&self) -> bool {
        true
    }

    fn data_files(&self) -> Vec<PathBuf> {
        let root = self.data_root();
        let mut files = vec![pusht::replay_path(&root)];
        if self.split == SplitKind::File {
            files.push(self.split_path(&root));
        }
        files
    }

    fn load(&self, config: &ExperimentConfig) -> Result<Box<dyn Task>, TrainError> {
        Ok(Box::new(Pusht::load(self, config.train.score_actions)?))
    }

    fn deployment(
        &self,
        _config: &ExperimentConfig,
        normalization: Option<&Normalization>,
    ) -> Result<Box<dyn Deployment>, TrainError> {
        let normalization = saved_normalization(
            normalization,
            "a Push-T policy decodes with the normalisation it was trained under",
        )?;
        Ok(Box::new(PushtDeployment {
            normalization: normalization.clone(),
            horizon: self.horizon,
        }))
    }
}

/// Push-T for a client: gym-pusht's state vector in, absolute pusher targets in pixels out.
struct PushtDeployment {
    normalization: Normalization,
    horizon: usize,
}

impl PushtDeployment {
    /// Normalised plans in pixels, clipped to the workspace.
    fn pixels(&self, plans: &[f64]) -> Vec<Vec<f64>> {
        let mut raw = plans.to_vec();
        self.normalization.target.invert(&mut raw);
        raw.iter_mut().for_each(|v| *v = v.clamp(0.0, WORKSPACE));
        raw.chunks(self.horizon * pusht::ACTION_DIM).map(<[f64]>::to_vec).collect()
    }
}

impl Deployment for PushtDeployment {
    fn observation(&self) -> Vec<ObservationKey> {
        vec![ObservationKey { key: "state".into(), width: pusht::STATE_DIM }]
    }

    /// `[agent x, agent y, block x, block y, block angle]` → `[p_a, p_b, cos θ, sin θ]`.
    fn condition(&self, current: &[f64], _previous: Option<&[f64]>) -> Vec<f64> {
        pusht::condition_of(std::array::from_fn(|k| current[k])).to_vec()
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
        Ok(self.pixels(plans))
    }

    fn actions(&self) -> ActionFormat {
        ActionFormat {
            width: pusht::ACTION_DIM,
            count: self.horizon,
            // The receding-horizon protocol of `msfm eval pusht`: execute the first, replan.
            execute: 1,
            layout: "absolute pusher target [x, y] in pixels, clipped to [0, 512]²".into(),
        }
    }
}

/// Push-T's integrated score: the squared error per coordinate of the first `actions` pusher
/// targets of every plan against its demonstration, `Σ_p Σ_{j<actions} ‖a_pj − a*_pj‖² /
/// (2 · actions · plans)`, in the units of `truth`; plan `p` is scored against row `rows[p]`.
fn leading_action_mse(plans: &[f64], truth: &TargetSet, rows: &[usize], actions: usize) -> f64 {
    let width = actions * pusht::ACTION_DIM;
    mean_squared_error(
        plans
            .chunks(truth.dim)
            .zip(rows)
            .map(|(plan, &row)| (&plan[..width], &truth.target(row)[..width])),
    )
}

/// Side of the Push-T workspace in pixels: decoded targets are clipped to `[0, 512]`.
const WORKSPACE: f64 = 512.0;

/// The replay's splits and the normalisation fitted on the training episodes.
pub struct Pusht {
    root: PathBuf,
    train: SplitRows,
    val: SplitRows,
    test: SplitRows,
    /// Incomplete horizons dropped at episode ends, per split (train, val, test).
    dropped: [usize; 3],
    deployment: PushtDeployment,
    /// Leading actions of a plan the integrated score compares.
    score_actions: usize,
}

impl Pusht {
    fn load(section: &PushtSection, score_actions: usize) -> Result<Self, TrainError> {
        let root = section.data_root();
        let replay = PushtReplay::open(&pusht::replay_path(&root))?;
        let split = match section.split {
            SplitKind::File => {
                EpisodeSplit::from_file(&section.split_path(&root), replay.episodes())?
            }
            SplitKind::Random => EpisodeSplit::random(
                replay.episodes(),
                section.val_episodes,
                section.test_episodes,
                section.split_seed,
            )?,
        };
        let train = replay.horizons(&split.train, section.horizon);
        // cos θ and sin θ (features 4 and 5) are already in [-1, 1].
        let normalization = Normalization {
            target: MinMax::fit(
                &train.set.targets,
                pusht::ACTION_DIM,
                &[],
                "data (pusher actions)",
            )?,
            condition: MinMax::fit(
                &train.set.conditions,
                pusht::COND_DIM,
                &[4, 5],
                "data (states)",
            )?,
        };
        let rows = |episodes: &[usize], horizons: msfm_data::Horizons| {
            let mut normalized = horizons.set.clone();
            normalization.target.apply(&mut normalized.targets);
            normalization.condition.apply(&mut normalized.conditions);
            (
                SplitRows { normalized, raw: horizons.set, episodes: episodes.len() },
                horizons.dropped,
            )
        };
        let (val, val_dropped) = rows(&split.val, replay.horizons(&split.val, section.horizon));
        let (test, test_dropped) = rows(&split.test, replay.horizons(&split.test, section.horizon));
        let (train, train_dropped) = rows(&split.train, train);
        let deployment = PushtDeployment { normalization, horizon: section.horizon };
        Ok(Self {
            root,
            train,
            val,
            test,
            dropped: [train_dropped, val_dropped, test_dropped],
            deployment,
            score_actions,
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

impl Task for Pusht {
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
        Ok(self.deployment.pixels(plans))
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
        Ok(leading_action_mse(plans, truth, rows, self.score_actions))
    }

    fn summary(&self) -> serde_json::Value {
        let split = |rows: &SplitRows, dropped: usize| {
            serde_json::json!({"episodes": rows.episodes, "samples": rows.raw.len(),
                               "complete_horizons": rows.raw.len(), "dropped_horizons": dropped})
        };
        serde_json::json!({
            "data_root": self.root.display().to_string(),
            "splits": {
                "train": split(&self.train, self.dropped[0]),
                "val": split(&self.val, self.dropped[1]),
                "test": split(&self.test, self.dropped[2]),
            },
            "normalization": {
                "rule": "x̂ = 2(x − min)/(max − min) − 1 per feature, min/max over the training split; \
                         the 8 horizon steps share the pusher's x and y; cos θ and sin θ are kept as they are",
                "target": self.deployment.normalization.target,
                "condition": self.deployment.normalization.condition,
            },
        })
    }

    fn plan_view(&self) -> PlanView {
        PlanView::Waypoints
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
        assert_eq!(leading_action_mse(&plans, &truth, &[1, 0], 1), want);
        let both = ((1.0 + 9.0 + 14.0f64.powi(2) + 4.0) + (4.0 + 81.0 + 81.0)) / 8.0;
        assert_eq!(leading_action_mse(&plans, &truth, &[1, 0], 2), both);
    }
}
