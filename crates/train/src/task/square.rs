//! robomimic Square (Appendix H): 64 absolute-goal tokens `(u, vec(M), g)` relative to the
//! anchor's grip-site pose, each rotation block on SO(3), conditioned on two successive
//! observations; decoded to absolute OSC_POSE commands and scored by the integrated score.

use std::path::{Path, PathBuf};

use msfm_data::robomimic::{self, Anchor, RobomimicFile, TOKEN_DIM, decode_token, site_anchor};
use msfm_data::{MinMax, Normalization, TargetSet};
use msfm_flow::LossWeights;
use msfm_geometry::RotationBlocks;
use serde::Serialize;

use super::{
    ActionFormat, Deployment, ExperimentGeometry, ObservationKey, PlanView, SplitRows, Task,
    TaskMetrics, TaskSection, saved_normalization,
};
use crate::config::{
    DataSection, ExperimentConfig, GeometrySection, SampleSection, Split, SquareSection, invalid,
    nonzero, positive,
};
use crate::error::TrainError;
use crate::samples::{Samples, Summary};
use crate::score::{ScoreTerms, integrated_score};

impl SquareSection {
    fn data_root(&self) -> PathBuf {
        self.root.clone().unwrap_or_else(msfm_data::default_root)
    }

    /// The HDF5 file: `path` under the data root unless absolute.
    pub fn file(&self) -> PathBuf {
        if self.path.is_absolute() { self.path.clone() } else { self.data_root().join(&self.path) }
    }

    /// The absolute OSC_POSE commands a demo's delta actions set, one per step
    /// (`msfm_data::robomimic::absolute_goals`): what a closed-loop client replays to prove that
    /// its frames and controller agree with the data's.
    pub fn demo_goals(&self, demo: &str) -> Result<DemoGoals, TrainError> {
        let file = RobomimicFile::open(&self.file(), &self.obs_keys)?;
        let Some(found) = file.demos.iter().find(|d| d.name == demo) else {
            let names =
                file.demos.iter().map(|d| d.name.as_str()).take(5).collect::<Vec<_>>().join(", ");
            return Err(invalid(
                "--demo",
                demo,
                &format!("{} has no such demo (it has {names}, …)", file.path.display()),
            ));
        };
        Ok(DemoGoals {
            // Absolute, so that a client started elsewhere finds the file and its .meta.json.
            file: std::fs::canonicalize(&file.path).unwrap_or_else(|_| file.path.clone()),
            demo: demo.to_string(),
            env_args: file.env_args.clone(),
            commands: robomimic::absolute_goals(found)
                .iter()
                .map(robomimic::Goal::command)
                .collect(),
        })
    }

    /// Where key `name` starts within one observation, if the layout has it with `width`.
    fn offset_of(&self, name: &str, width: usize) -> Result<usize, TrainError> {
        let mut offset = 0;
        for (key, w) in &self.obs_keys {
            if key == name && *w == width {
                return Ok(offset);
            }
            offset += w;
        }
        Err(invalid(
            "data.obs_keys",
            name,
            &format!("planning from observations needs {name} ({width} values) in the observation"),
        ))
    }

    fn check(&self, sample: &SampleSection) -> Result<(), TrainError> {
        nonzero("data.horizon", self.horizon)?;
        positive("data.rotation_weight", self.rotation_weight)?;
        if let Some(sigma) = self.sigma_p {
            positive("data.sigma_p", sigma)?;
        }
        if self.obs_keys.is_empty() || self.obs_keys.iter().any(|(k, w)| k.is_empty() || *w == 0) {
            return Err(invalid(
                "data.obs_keys",
                format!("{:?}", self.obs_keys),
                "needs at least one [name, width] pair, widths >= 1",
            ));
        }
        if sample.split == Split::Test {
            return Err(invalid(
                "sample.split",
                "test",
                "square_ph has no test partition (train/valid masks only); use \"val\"",
            ));
        }
        Ok(())
    }
}

/// A demo's reconstructed absolute commands, as `msfm inspect --demo` prints them.
#[derive(Clone, Debug, Serialize)]
pub struct DemoGoals {
    /// The HDF5 file.
    pub file: PathBuf,
    /// The demo's group name.
    pub demo: String,
    /// The file's `data/env_args`.
    pub env_args: serde_json::Value,
    /// `[x, y, z, rx, ry, rz, g]` per step: grip-site position, axis-angle, gripper.
    pub commands: Vec<[f64; 7]>,
}

impl TaskSection for SquareSection {
    fn data_files(&self) -> Vec<PathBuf> {
        vec![self.file()]
    }

    fn state_dim(&self) -> usize {
        self.horizon * TOKEN_DIM
    }

    fn cond_dim(&self) -> usize {
        2 * self.obs_keys.iter().map(|(_, w)| w).sum::<usize>()
    }

    fn horizon(&self) -> usize {
        self.horizon
    }

    fn root(&self) -> Option<&Path> {
        self.root.as_deref()
    }

    fn validate(&self, config: &ExperimentConfig) -> Result<(), TrainError> {
        self.check(&config.sample)
    }

    fn load(&self, config: &ExperimentConfig) -> Result<Box<dyn Task>, TrainError> {
        Ok(Box::new(Square::load(self, config.train.score_actions)?))
    }

    fn deployment(
        &self,
        config: &ExperimentConfig,
        normalization: Option<&Normalization>,
    ) -> Result<Box<dyn Deployment>, TrainError> {
        let normalization = saved_normalization(
            normalization,
            "a Square policy normalises observations as it was trained",
        )?;
        let sigma_p = self.sigma_p.ok_or_else(|| {
            invalid(
                "data.sigma_p",
                "(absent)",
                "a deployed Square policy needs the σ_p it was trained with (checkpoints write it)",
            )
        })?;
        Ok(Box::new(SquareDeployment {
            decoder: TokenDecoder {
                sigma_p,
                actions: config.train.score_actions,
                dim: self.state_dim(),
            },
            normalization: normalization.clone(),
            pos: self.offset_of("robot0_eef_pos", 3)?,
            quat: self.offset_of("robot0_eef_quat", 4)?,
            obs_keys: self.obs_keys.clone(),
        }))
    }

    fn has_integrated_score(&self) -> bool {
        true
    }

    fn rotation_blocks(&self) -> Result<RotationBlocks, TrainError> {
        Ok(RotationBlocks::tokens(self.horizon, TOKEN_DIM, ROTATION_OFFSET)?)
    }
}

/// Decodes the leading tokens of each plan against its anchor.
struct TokenDecoder {
    sigma_p: f64,
    /// Leading tokens decoded (the ones a rollout executes).
    actions: usize,
    /// Values per plan.
    dim: usize,
}

impl TokenDecoder {
    /// The leading tokens of each plan against its anchor, as absolute OSC_POSE commands
    /// `[p, axis-angle, g]` after one final projection.
    fn commands<'a>(
        &self,
        plans: &[f64],
        anchors: impl Iterator<Item = &'a Anchor>,
    ) -> Result<Vec<Vec<f64>>, TrainError> {
        let mut decoded = Vec::new();
        for (plan, anchor) in plans.chunks(self.dim).zip(anchors) {
            let mut commands = Vec::with_capacity(self.actions * 7);
            for token in plan.chunks(TOKEN_DIM).take(self.actions) {
                commands.extend(decode_token(token, anchor, self.sigma_p)?.command());
            }
            decoded.push(commands);
        }
        Ok(decoded)
    }
}

/// Square for a client: the low-dim observation (and the previous one) in, absolute OSC_POSE
/// commands against the current grip-site pose out.
struct SquareDeployment {
    decoder: TokenDecoder,
    normalization: Normalization,
    obs_keys: Vec<(String, usize)>,
    /// Where `robot0_eef_pos` and `robot0_eef_quat` start within one observation.
    pos: usize,
    quat: usize,
}

impl Deployment for SquareDeployment {
    fn observation(&self) -> Vec<ObservationKey> {
        self.obs_keys
            .iter()
            .map(|(key, width)| ObservationKey { key: key.clone(), width: *width })
            .collect()
    }

    fn uses_previous(&self) -> bool {
        true
    }

    /// `[o_{k−1}, o_k]`.
    fn condition(&self, current: &[f64], previous: Option<&[f64]>) -> Vec<f64> {
        [previous.unwrap_or(current), current].concat()
    }

    fn normalize_conditions(&self, raw: &[f64]) -> Vec<f64> {
        let mut normalized = raw.to_vec();
        self.normalization.condition.apply(&mut normalized);
        normalized
    }

    /// Each plan's anchor is the grip-site pose of its current observation `o_k`, the second
    /// half of the raw condition `[o_{k−1}, o_k]`.
    fn decode_observed(
        &self,
        plans: &[f64],
        raw_conditions: &[f64],
    ) -> Result<Vec<Vec<f64>>, TrainError> {
        let width = 2 * self.obs_keys.iter().map(|(_, w)| w).sum::<usize>();
        let anchors: Vec<Anchor> = raw_conditions
            .chunks(width)
            .map(|c| {
                let current = &c[width / 2..];
                site_anchor(
                    &current[self.pos..self.pos + 3],
                    std::array::from_fn(|k| current[self.quat + k]),
                )
            })
            .collect();
        self.decoder.commands(plans, anchors.iter())
    }

    fn actions(&self) -> ActionFormat {
        ActionFormat {
            width: 7,
            count: self.decoder.actions,
            execute: self.decoder.actions,
            layout: "absolute world-frame OSC_POSE goal [x, y, z, rx, ry, rz, g]: grip-site position (m), axis-angle of its \
                     orientation, gripper in [-1, 1] (+1 closes)"
                .into(),
        }
    }
}

/// Loss weights of one token `(u, vec(M), g)`: 1 for position and gripper, `rotation` for each of
/// the nine matrix entries.
pub fn token_loss_weights(rotation: f64) -> [f64; TOKEN_DIM] {
    let mut weights = [1.0; TOKEN_DIM];
    weights[ROTATION_OFFSET..ROTATION_OFFSET + 9].fill(rotation);
    weights
}

/// Where the rotation block starts within a token `(u, vec(M), g)`.
const ROTATION_OFFSET: usize = 3;

/// The token samples of the train and valid masks, their anchors, `σ_p` and the observation
/// normalisation.
pub struct Square {
    section: SquareSection,
    train: SplitRows,
    val: SplitRows,
    train_anchors: Vec<Anchor>,
    val_anchors: Vec<Anchor>,
    normalization: Normalization,
    decoder: TokenDecoder,
}

impl Square {
    /// Token samples of the train and valid masks; `σ_p` from the config or the training rule.
    /// Tokens are already scaled, so only the observations are normalised.
    fn load(section: &SquareSection, actions: usize) -> Result<Self, TrainError> {
        let file = RobomimicFile::open(&section.file(), &section.obs_keys)?;
        let train = file.masked(&section.train_mask)?;
        let val = file.masked(&section.val_mask)?;
        let sigma_p =
            section.sigma_p.unwrap_or_else(|| robomimic::sigma_p_rule(&train, section.horizon));
        if !(sigma_p > 0.0 && sigma_p.is_finite()) {
            return Err(invalid(
                "data.sigma_p",
                sigma_p,
                "the training rule gave no positive translation scale (goals never leave their anchors); set data.sigma_p",
            ));
        }
        let train_samples = robomimic::token_samples(&train, section.horizon, sigma_p);
        let token_features: Vec<usize> = (0..TOKEN_DIM).collect();
        let normalization = Normalization {
            target: MinMax::fit(&[], TOKEN_DIM, &token_features, "data (tokens)")?,
            condition: MinMax::fit(
                &train_samples.set.conditions,
                section.cond_dim(),
                &[],
                "data (observations)",
            )?,
        };
        let rows = |demos: usize, samples: robomimic::TokenSamples| {
            let mut normalized = samples.set.clone();
            normalization.condition.apply(&mut normalized.conditions);
            (SplitRows { normalized, raw: samples.set, episodes: demos }, samples.anchors)
        };
        let (val, val_anchors) =
            rows(val.len(), robomimic::token_samples(&val, section.horizon, sigma_p));
        let (train, train_anchors) = rows(train.len(), train_samples);
        let decoder = TokenDecoder { sigma_p, actions, dim: section.state_dim() };
        Ok(Self {
            section: section.clone(),
            train,
            val,
            train_anchors,
            val_anchors,
            normalization,
            decoder,
        })
    }

    fn rows(&self, split: Split) -> Result<(&SplitRows, &[Anchor]), TrainError> {
        match split {
            Split::Train => Ok((&self.train, &self.train_anchors)),
            Split::Val => Ok((&self.val, &self.val_anchors)),
            Split::Test => {
                Err(invalid("split", "test", "this dataset has no test partition; use val"))
            }
        }
    }
}

impl Task for Square {
    fn training(&self) -> &TargetSet {
        &self.train.normalized
    }

    fn validation(&self) -> &TargetSet {
        &self.val.normalized
    }

    fn split(&self, split: Split) -> Result<Option<&SplitRows>, TrainError> {
        Ok(Some(self.rows(split)?.0))
    }

    fn normalization(&self) -> Option<&Normalization> {
        Some(&self.normalization)
    }

    fn geometry(
        &self,
        section: &GeometrySection,
        _cache_dir: Option<&Path>,
    ) -> Result<(ExperimentGeometry, f64), TrainError> {
        match section {
            GeometrySection::RotationBlocks(_) => {
                Ok((ExperimentGeometry::Rotations(self.section.rotation_blocks()?), 0.0))
            }
            GeometrySection::AffineProxies(_) => Err(invalid(
                "geometry.kind",
                "affine_proxies",
                "square tokens lie on known SO(3) blocks; use rotation_blocks",
            )),
        }
    }

    /// [`token_loss_weights`] on valid tokens, nothing on padding.
    fn loss_weights(&self, source: &TargetSet, index: &[usize]) -> LossWeights {
        let mask: Vec<bool> = index.iter().flat_map(|&i| source.row_mask(i).to_vec()).collect();
        LossWeights::tokens(index.len(), &mask, &token_loss_weights(self.section.rotation_weight))
    }

    fn decode(&self, plans: &[f64], split: Split) -> Result<Vec<Vec<f64>>, TrainError> {
        self.decoder.commands(plans, self.rows(split)?.1.iter())
    }

    fn metrics(&self, samples: &Samples) -> Result<TaskMetrics, TrainError> {
        let Some(split) = samples.split else { return Ok(TaskMetrics::default()) };
        let plans: Vec<f64> = samples.points.concat();
        let rows: Vec<usize> = (0..samples.points.len()).collect();
        let truth = &self.rows(split)?.0.raw;
        let score = integrated_score(&plans, truth, &rows, self.decoder.actions)?;
        let terms = ScoreTerms::of_plans(&plans, truth, &rows, self.decoder.actions)?;
        // One deviation per token, in plan order, beside the tokens' validity flags.
        let valid = &truth.mask[..samples.rotation_deviation.len().min(truth.mask.len())];
        let mean_where = |want: bool| {
            let picked: Vec<f64> = samples
                .rotation_deviation
                .iter()
                .zip(valid)
                .filter(|(_, m)| **m == want)
                .map(|(d, _)| *d)
                .collect();
            (!picked.is_empty()).then(|| picked.iter().sum::<f64>() / picked.len() as f64)
        };
        Ok(TaskMetrics {
            integrated_score: Some(score),
            score_terms: Some(terms),
            rotation_deviation_valid: mean_where(true),
            rotation_deviation_padded: mean_where(false),
            ..TaskMetrics::default()
        })
    }

    fn score(&self, plans: &[f64], truth: &TargetSet, rows: &[usize]) -> Result<f64, TrainError> {
        integrated_score(plans, truth, rows, self.decoder.actions)
    }

    fn summary(&self) -> serde_json::Value {
        let split = |rows: &SplitRows| {
            let valid = rows.raw.mask.iter().filter(|&&m| m).count();
            serde_json::json!({"episodes": rows.episodes, "samples": rows.raw.len(),
                               "valid_tokens": valid, "padded_tokens": rows.raw.mask.len() - valid})
        };
        let mut offset = 0;
        let layout: Vec<serde_json::Value> = self
            .section
            .obs_keys
            .iter()
            .map(|(key, width)| {
                offset += width;
                serde_json::json!({"key": key, "width": width, "offset": offset - width})
            })
            .collect();
        serde_json::json!({
            "data_root": self.section.data_root().display().to_string(),
            "splits": {"train": split(&self.train), "val": split(&self.val)},
            "file": self.section.file().display().to_string(),
            "sigma_p": {
                "value": self.decoder.sigma_p,
                "source": if self.section.sigma_p.is_some() { "data.sigma_p" } else {
                    "training rule: RMS over valid training tokens and axes of R_aᵀ(p_h − p_a)"
                },
            },
            "observation": {
                "dim": offset, "layout": layout,
                "condition": "[o_{k−1}, o_k] (the first step repeats itself), min–max normalised on the training demos; \
                              constant features centred",
            },
            "tokens": {
                "horizon": self.section.horizon,
                "layout": "(R_aᵀ(p_h − p_a)/σ_p, vec(R_aᵀR_h) row-major, g_h)",
                "train": token_statistics(&self.train.raw),
                "val": token_statistics(&self.val.raw),
            },
        })
    }

    fn resolved(&self, data: &DataSection) -> DataSection {
        match data {
            DataSection::Square(section) => DataSection::Square(SquareSection {
                sigma_p: Some(self.decoder.sigma_p),
                ..section.clone()
            }),
            other => other.clone(),
        }
    }

    fn coordinate_group(&self, i: usize) -> &'static str {
        match i % TOKEN_DIM {
            j if j < ROTATION_OFFSET => "position",
            j if j < ROTATION_OFFSET + 9 => "rotation",
            _ => "gripper",
        }
    }

    fn plan_view(&self) -> PlanView {
        PlanView::Commands
    }
}

/// Statistics of valid tokens: translation (σ_p units), rotation angle of `M` from the
/// identity (rad), and the share of closing gripper commands.
fn token_statistics(rows: &TargetSet) -> serde_json::Value {
    let (mut squares, mut largest, mut angles, mut closed, mut count) =
        ([0.0; 3], 0.0f64, Vec::new(), 0usize, 0usize);
    let per_row = rows.mask.len() / rows.len().max(1);
    for i in 0..rows.len() {
        for (j, token) in rows.target(i).chunks(TOKEN_DIM).enumerate() {
            if !rows.mask[i * per_row + j] {
                continue;
            }
            for axis in 0..3 {
                squares[axis] += token[axis] * token[axis];
                largest = largest.max(token[axis].abs());
            }
            let m = msfm_geometry::so3::from_row_major(&token[3..12]);
            angles.push(msfm_geometry::so3::geodesic_angle(
                &msfm_geometry::so3::Mat3::identity(),
                &m,
            ));
            closed += usize::from(token[12] > 0.0);
            count += 1;
        }
    }
    let angle = Summary::of(&angles);
    serde_json::json!({
        "valid_tokens": count,
        "translation_rms": squares.map(|s| (s / count.max(1) as f64).sqrt()),
        "translation_max_abs": largest,
        "rotation_angle_rad": {"mean": angle.mean, "median": angle.median, "max": angle.max},
        "gripper_closed_share": closed as f64 / count.max(1) as f64,
    })
}
