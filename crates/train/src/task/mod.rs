//! The seam between the trainer and what it learns: one [`Task`] per dataset (the ellipse,
//! Push-T from its zarr or any LeRobot dataset, Square). A task owns what its config section means (validation, the files it reads,
//! its deployment), loading and splits, its geometry, its condition and decoder, its metrics,
//! what `msfm inspect` shows, and planning for raw observations. The trainer and
//! [`crate::Policy`] only call this trait.
//!
//! A new task is its `[data] kind = "..."` keys (a section in `config/data.rs`, a variant of
//! [`crate::DataSection`]), one [`TaskSection`] implementation for them and one [`Task`]; a new
//! world to act in is one `msfm_eval::Environment`.

pub mod ellipse;
pub mod lerobot;
pub mod pusht;
mod replay;
pub mod square;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use msfm_data::{Normalization, TargetSet};
use msfm_flow::LossWeights;
use msfm_geometry::{
    AffineProxyAtlas, AtlasConfig, Geometry, ProxyGeometry, RankRule, RotationBlocks,
};
use msfm_run::RunDir;
use serde::Serialize;

use crate::config::{DataSection, ExperimentConfig, GeometrySection, ProxySection, Split, invalid};
use crate::error::TrainError;
use crate::samples::Samples;
use crate::score::ScoreTerms;

/// What a `[data]` section means, asked of its task.
impl DataSection {
    /// The task's section.
    pub fn section(&self) -> &dyn TaskSection {
        match self {
            Self::Ellipse(e) => e,
            Self::Pusht(p) => p,
            Self::Lerobot(l) => l,
            Self::Square(s) => s,
        }
    }

    /// The data root: `root` if set, else [`msfm_data::default_root`].
    pub fn data_root(&self) -> PathBuf {
        self.section().root().map_or_else(msfm_data::default_root, Path::to_path_buf)
    }

    /// The section with its data root written in, as a run records it, so that a resumed or
    /// sampled run reads the files it trained on whatever `$MSFM_DATA` or the current
    /// directory say later. The ellipse reads no files.
    pub fn with_recorded_root(&self) -> Self {
        self.with_root(Some(self.data_root()))
    }

    /// State dimension `n` of the dataset.
    pub fn state_dim(&self) -> usize {
        self.section().state_dim()
    }

    /// Condition dimension of the dataset (0: unconditioned).
    pub fn cond_dim(&self) -> usize {
        self.section().cond_dim()
    }
}

/// The normalisation saved with a policy, which a deployment of a demonstration task needs;
/// its absence is refused with `why`.
fn saved_normalization<'a>(
    normalization: Option<&'a Normalization>,
    why: &str,
) -> Result<&'a Normalization, TrainError> {
    normalization.ok_or_else(|| invalid("normalization", "(absent)", why))
}

/// A task's `[data]` keys: what the config needs to know before any data is read.
pub trait TaskSection {
    /// State dimension `n`.
    fn state_dim(&self) -> usize;
    /// Condition dimension (0: unconditioned).
    fn cond_dim(&self) -> usize;
    /// Steps a plan spans (1: a single state).
    fn horizon(&self) -> usize {
        1
    }
    /// The data root this section names, if any.
    fn root(&self) -> Option<&Path> {
        None
    }
    /// Checks the section against the rest of the config; errors name the key.
    fn validate(&self, config: &ExperimentConfig) -> Result<(), TrainError>;
    /// Reads the data and builds the task.
    fn load(&self, config: &ExperimentConfig) -> Result<Box<dyn Task>, TrainError>;
    /// Planning for raw observations from the config and the saved normalisation alone, with no
    /// data: what a deployed policy runs.
    fn deployment(
        &self,
        config: &ExperimentConfig,
        normalization: Option<&Normalization>,
    ) -> Result<Box<dyn Deployment>, TrainError>;
    /// Whether the task's [`Task::score`] is defined, so `train.select = "integrated_score"`
    /// and `train.track_score` can use it.
    fn has_integrated_score(&self) -> bool {
        false
    }
    /// The files (or directories of files) the task reads its data from; a run records their
    /// digests so that neither a resume nor a sample trains or measures on changed data.
    fn data_files(&self) -> Vec<PathBuf> {
        Vec::new()
    }
    /// The known SO(3) blocks of the task's states, for `geometry.kind = "rotation_blocks"`.
    fn rotation_blocks(&self) -> Result<RotationBlocks, TrainError> {
        Err(invalid(
            "geometry.kind",
            "rotation_blocks",
            "this task has no rotation blocks; use affine_proxies",
        ))
    }
}

/// One entry of the observation a client sends.
#[derive(Clone, Debug, Serialize, PartialEq, Eq)]
pub struct ObservationKey {
    /// Its name (gym-pusht: `state`; robomimic: the low-dim key).
    pub key: String,
    /// Values it holds.
    pub width: usize,
}

/// What each plan decodes to, for a client.
#[derive(Clone, Debug, Serialize, PartialEq, Eq)]
pub struct ActionFormat {
    /// Values per action.
    pub width: usize,
    /// Actions per plan.
    pub count: usize,
    /// Actions a client executes before it plans again.
    pub execute: usize,
    /// What the values of one action are.
    pub layout: String,
}

/// A task's interface to the world, with no dataset behind it: the observation a client sends,
/// the condition the network sees, and the commands a plan decodes to. Built by
/// [`TaskSection::deployment`] from what a checkpoint carries.
pub trait Deployment: Send + Sync {
    /// The observation's keys and widths, in the order [`Deployment::condition`] reads them.
    fn observation(&self) -> Vec<ObservationKey>;

    /// Whether the condition also reads the previous observation.
    fn uses_previous(&self) -> bool {
        false
    }

    /// The raw condition of one plan from the observation (its keys concatenated in order) and,
    /// when [`Deployment::uses_previous`], the previous one (`None`: the first step, which
    /// repeats the current observation).
    fn condition(&self, current: &[f64], previous: Option<&[f64]>) -> Vec<f64>;

    /// Raw conditions (`rows × cond_dim`) as the network sees them.
    fn normalize_conditions(&self, raw: &[f64]) -> Vec<f64>;

    /// Plans (normalised, one per row of `raw_conditions`) decoded to commands against the raw
    /// conditions they were planned from.
    fn decode_observed(
        &self,
        plans: &[f64],
        raw_conditions: &[f64],
    ) -> Result<Vec<Vec<f64>>, TrainError>;

    /// What the decoded commands are.
    fn actions(&self) -> ActionFormat;
}

/// One split of a demonstration dataset: normalised rows for the flow, raw rows for scoring.
#[derive(Clone, Debug)]
pub struct SplitRows {
    /// Targets and conditions in normalised units.
    pub normalized: TargetSet,
    /// The same rows in raw units (Push-T: pixels).
    pub raw: TargetSet,
    /// Episodes in the split.
    pub episodes: usize,
}

/// What a task measures of a set of samples, beside the geometric metrics every task has.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TaskMetrics {
    /// Mean analytic residual of a known implicit manifold (the ellipse).
    pub analytic_residual_mean: Option<f64>,
    /// Mean squared error of the decoded plans against the demonstrations, raw units.
    pub action_mse: Option<f64>,
    /// The same in normalised units.
    pub action_mse_normalized: Option<f64>,
    /// The integrated score of the plans against the demonstrations.
    pub integrated_score: Option<f64>,
    /// Its three terms.
    pub score_terms: Option<ScoreTerms>,
    /// Known manifold with padded horizons: the mean pre-projection rotation deviation over
    /// the valid tokens.
    pub rotation_deviation_valid: Option<f64>,
    /// The same over the padded tokens, which no loss trains.
    pub rotation_deviation_padded: Option<f64>,
}

/// How `msfm report` can draw a task's samples.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlanView {
    /// States are 2-D points: draw the sampling trajectories over the training data.
    Points,
    /// Decoded plans are sequences of 2-D waypoints: draw them over their demonstrations.
    Waypoints,
    /// Decoded plans are commands with no planar picture.
    Commands,
}

/// The geometry of a run: MSFM's field and loss use it, and FM is evaluated against it.
pub enum ExperimentGeometry {
    /// The local affine proxy atlas with its selector (unknown manifold).
    Proxies(ProxyGeometry),
    /// SO(3) blocks of token sequences (known manifold).
    Rotations(RotationBlocks),
}

impl ExperimentGeometry {
    /// The geometry in the unified `(P, r)` notation.
    pub fn as_dyn(&self) -> &dyn Geometry {
        match self {
            Self::Proxies(g) => g,
            Self::Rotations(g) => g,
        }
    }

    /// Where each rotation block starts within a row (none for proxies).
    pub fn rotation_offsets(&self) -> &[usize] {
        match self {
            Self::Proxies(_) => &[],
            Self::Rotations(blocks) => blocks.offsets(),
        }
    }
}

/// A dataset the flow learns, with everything that differs between datasets.
pub trait Task: Send + Sync {
    /// Training rows in the units the flow sees.
    fn training(&self) -> &TargetSet;

    /// The rows the fixed validation tuples and the selection score draw from.
    fn validation(&self) -> &TargetSet;

    /// The rows of a demonstration split; `None` for synthetic data, which plans without
    /// conditions and validates on its training rows.
    fn split(&self, split: Split) -> Result<Option<&SplitRows>, TrainError>;

    /// The normalisation fitted on the training rows (saved with every checkpoint).
    fn normalization(&self) -> Option<&Normalization> {
        None
    }

    /// The geometry MSFM projects with; returns the seconds spent building it (0 if cached).
    /// Proxy atlases are read from `cache_dir` when built from the same data and config.
    fn geometry(
        &self,
        section: &GeometrySection,
        cache_dir: Option<&Path>,
    ) -> Result<(ExperimentGeometry, f64), TrainError> {
        match section {
            GeometrySection::AffineProxies(proxies) => {
                proxy_geometry(proxies, self.training(), cache_dir)
            }
            GeometrySection::RotationBlocks(_) => Err(invalid(
                "geometry.kind",
                "rotation_blocks",
                "this task has no rotation blocks; use affine_proxies",
            )),
        }
    }

    /// How the squared errors of rows `index` of `source` are weighted in the losses.
    fn loss_weights(&self, _source: &TargetSet, index: &[usize]) -> LossWeights {
        LossWeights::mean(index.len())
    }

    /// Plans (normalised, one per leading row of `split`) decoded to what a controller
    /// consumes; empty for synthetic data.
    fn decode(&self, plans: &[f64], split: Split) -> Result<Vec<Vec<f64>>, TrainError>;

    /// What the task measures of `samples` (planned for `samples.split`).
    fn metrics(&self, samples: &Samples) -> Result<TaskMetrics, TrainError>;

    /// The integrated score of `plans` (one per entry of `rows`) against rows of `truth`, which
    /// `train.select = "integrated_score"` selects checkpoints by and `train.track_score`
    /// tracks; defined where [`TaskSection::has_integrated_score`].
    fn score(
        &self,
        _plans: &[f64],
        _truth: &TargetSet,
        _rows: &[usize],
    ) -> Result<f64, TrainError> {
        Err(invalid("train.select", "integrated_score", "this task defines no integrated score"))
    }

    /// What `msfm inspect` shows of the data, splits and normalisation.
    fn summary(&self) -> serde_json::Value;

    /// The `[data]` section with everything it left to the data filled in from the data, so a
    /// checkpoint's config plans without the data (Square: `σ_p`).
    fn resolved(&self, data: &DataSection) -> DataSection {
        data.clone()
    }

    /// How `msfm report` draws the samples.
    fn plan_view(&self) -> PlanView;

    /// The name of state coordinate `i`'s group, for figures reported per group.
    fn coordinate_group(&self, _i: usize) -> &'static str {
        "all"
    }
}

/// The proxy atlas of `targets` with the section's selector, from the cache in `cache_dir` when
/// it was built from the same data and geometry config; returns the build time (0 if cached).
pub fn proxy_geometry(
    g: &ProxySection,
    targets: &TargetSet,
    cache_dir: Option<&Path>,
) -> Result<(ExperimentGeometry, f64), TrainError> {
    let rank = match (g.rank, g.energy) {
        (Some(r), _) => RankRule::Fixed(r),
        (None, Some(e)) => RankRule::Energy(e),
        (None, None) => {
            return Err(invalid(
                "geometry.rank",
                "None",
                "set exactly one of geometry.rank and geometry.energy",
            ));
        }
    };
    let atlas_config =
        AtlasConfig { neighbours: g.neighbours, rank, action_weight: g.action_weight };
    let fingerprint = AffineProxyAtlas::fingerprint(
        &targets.targets,
        targets.dim,
        &targets.conditions,
        &atlas_config,
    );
    let cache = cache_dir.map(|d| RunDir::new(d).atlas_cache());
    let cached = match &cache {
        Some(path) => AffineProxyAtlas::load(path, fingerprint)?,
        None => None,
    };
    let start = std::time::Instant::now();
    let (atlas, seconds) = match cached {
        Some(atlas) => (atlas, 0.0),
        None => {
            let atlas = AffineProxyAtlas::build(
                targets.targets.clone(),
                targets.dim,
                (targets.cond_dim > 0).then(|| (targets.conditions.clone(), targets.cond_dim)),
                &atlas_config,
            )?;
            if let Some(path) = &cache {
                atlas.save(path, fingerprint)?;
            }
            (atlas, start.elapsed().as_secs_f64())
        }
    };
    Ok((
        ExperimentGeometry::Proxies(ProxyGeometry { atlas: Arc::new(atlas), selector: g.selector }),
        seconds,
    ))
}

/// Mean squared error per value over pairs of equally long slices: plans (or their leading
/// actions) against their demonstrations.
pub(crate) fn mean_squared_error<'a>(pairs: impl Iterator<Item = (&'a [f64], &'a [f64])>) -> f64 {
    let (mut total, mut values) = (0.0, 0usize);
    for (plan, truth) in pairs {
        total += plan.iter().zip(truth).map(|(a, b)| (a - b).powi(2)).sum::<f64>();
        values += plan.len();
    }
    total / values.max(1) as f64
}
