//! Turning a config into the pieces a run needs: targets, the proxy atlas, the source
//! distribution, the schedule, the training path and the network.

use std::sync::Arc;

use burn::tensor::Device;
use std::path::Path;

use msfm_data::{EllipseConfig, EpisodeSplit, MinMax, Normalization, PushtReplay, TargetSet, pusht};
use msfm_flow::{ContractionSchedule, TrainingPath};
use msfm_geometry::{AffineProxyAtlas, AtlasConfig, ProxyGeometry, RankRule, Selector};
use msfm_nn::{MlpConfig, init_seeded};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::config::*;
use crate::error::TrainError;
use crate::network::VelocityNet;

/// The source distribution `p₀`.
#[derive(Clone, Debug)]
pub enum Prior {
    /// Uniform on a box.
    Uniform {
        /// Lower corner.
        low: Vec<f64>,
        /// Upper corner.
        high: Vec<f64>,
    },
    /// `N(0, std² I)` in `dim` dimensions.
    Gaussian {
        /// Dimension.
        dim: usize,
        /// Standard deviation.
        std: f64,
    },
}

impl Prior {
    /// `rows` draws, flattened.
    pub fn sample(&self, rng: &mut ChaCha8Rng, rows: usize) -> Vec<f64> {
        match self {
            Self::Uniform { low, high } => (0..rows)
                .flat_map(|_| low.iter().zip(high).map(|(l, h)| rng.random_range(*l..*h)).collect::<Vec<_>>())
                .collect(),
            Self::Gaussian { dim, std } => (0..rows * dim)
                .map(|_| {
                    let z: f64 = StandardNormal.sample(rng);
                    z * std
                })
                .collect(),
        }
    }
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
    /// Horizons dropped at episode ends.
    pub dropped: usize,
}

/// A demonstration dataset with its episode split and normalisation.
#[derive(Clone, Debug)]
pub struct Demonstrations {
    /// Training rows (the atlas and the normalisation are fitted on them only).
    pub train: SplitRows,
    /// Validation rows (checkpoint selection).
    pub val: SplitRows,
    /// Held-out test rows (never used for selection).
    pub test: SplitRows,
    /// The fitted normalisation.
    pub normalization: Normalization,
    /// Decoded actions are clipped to `[low, high]` (Push-T: the 512 × 512 workspace).
    pub action_bounds: Option<(f64, f64)>,
}

impl Demonstrations {
    /// The rows of `split`.
    pub fn rows(&self, split: Split) -> &SplitRows {
        match split {
            Split::Train => &self.train,
            Split::Val => &self.val,
            Split::Test => &self.test,
        }
    }

    fn pusht(config: &ExperimentConfig) -> Result<Self, TrainError> {
        let data = &config.data;
        let root = data.data_root();
        let replay = PushtReplay::open(&pusht::replay_path(&root))?;
        let split = match data.split {
            SplitKind::File => {
                let file = if data.split_file.is_absolute() { data.split_file.clone() } else { root.join(&data.split_file) };
                EpisodeSplit::from_file(&file, replay.episodes())?
            }
            SplitKind::Random => EpisodeSplit::random(replay.episodes(), data.val_episodes, data.test_episodes, data.split_seed)?,
        };
        let train = replay.horizons(&split.train, data.horizon);
        // cos θ and sin θ (features 4 and 5) are already in [-1, 1].
        let normalization = Normalization {
            target: MinMax::fit(&train.set.targets, pusht::ACTION_DIM, &[], "data (pusher actions)")?,
            condition: MinMax::fit(&train.set.conditions, pusht::COND_DIM, &[4, 5], "data (states)")?,
        };
        let rows = |episodes: &[usize], horizons: msfm_data::Horizons| {
            let mut normalized = horizons.set.clone();
            normalization.target.apply(&mut normalized.targets);
            normalization.condition.apply(&mut normalized.conditions);
            SplitRows { normalized, raw: horizons.set, episodes: episodes.len(), dropped: horizons.dropped }
        };
        Ok(Self {
            val: rows(&split.val, replay.horizons(&split.val, data.horizon)),
            test: rows(&split.test, replay.horizons(&split.test, data.horizon)),
            train: rows(&split.train, train),
            normalization,
            action_bounds: Some((0.0, PUSHT_WORKSPACE)),
        })
    }
}

/// Everything a run derives from its config.
pub struct Experiment {
    /// The config.
    pub config: ExperimentConfig,
    /// Training targets (normalised for demonstration data).
    pub targets: TargetSet,
    /// Demonstration data: the splits and normalisation (`None` for synthetic data, which
    /// validates on its training targets as the paper's ellipse does).
    pub demonstrations: Option<Demonstrations>,
    /// The atlas with its selector (MSFM's geometry; FM is evaluated against it too).
    pub geometry: ProxyGeometry,
    /// Seconds spent building the atlas (0 when read from the cache).
    pub atlas_seconds: f64,
    /// `p₀`.
    pub prior: Prior,
    /// `α`, `q⊥`.
    pub schedule: ContractionSchedule,
    /// Where the regression targets come from.
    pub path: TrainingPath,
}

/// Side of the Push-T workspace in pixels.
const PUSHT_WORKSPACE: f64 = 512.0;

/// File name of the atlas cache in a run directory.
pub const ATLAS_CACHE: &str = "atlas.bin";

impl Experiment {
    /// Builds the data, atlas and flow pieces of `config`. With `cache_dir` the atlas is read
    /// from `cache_dir/atlas.bin` when that was built from the same data and geometry config,
    /// and written there otherwise.
    pub fn build(config: &ExperimentConfig, cache_dir: Option<&Path>) -> Result<Self, TrainError> {
        let (targets, demonstrations) = match config.data.kind {
            DataKind::Ellipse => {
                let targets = EllipseConfig {
                    count: config.data.count,
                    phi_start: config.data.phi_start,
                    phi_end: config.data.phi_end,
                }
                .generate()?;
                (targets, None)
            }
            DataKind::Pusht => {
                let demos = Demonstrations::pusht(config)?;
                (demos.train.normalized.clone(), Some(demos))
            }
        };
        let g = &config.geometry;
        let rank = match (g.rank, g.energy) {
            (Some(r), _) => RankRule::Fixed(r),
            (None, Some(e)) => RankRule::Energy(e),
            (None, None) => unreachable!("validated: one of rank and energy is set"),
        };
        let atlas_config = AtlasConfig { neighbours: g.neighbours, rank, action_weight: g.action_weight };
        let fingerprint = AffineProxyAtlas::fingerprint(&targets.targets, targets.dim, &targets.conditions, &atlas_config);
        let cache = cache_dir.map(|d| d.join(ATLAS_CACHE));
        let cached = match &cache {
            Some(path) => AffineProxyAtlas::load(path, fingerprint)?,
            None => None,
        };
        let start = std::time::Instant::now();
        let (atlas, atlas_seconds) = match cached {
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
        let selector = match g.selector {
            SelectorKind::NearestAnchor => Selector::NearestAnchor,
            SelectorKind::MinResidual => Selector::MinResidual,
            SelectorKind::Joint => Selector::Joint,
        };
        let prior = match config.prior.kind {
            PriorKind::Uniform => Prior::Uniform { low: config.prior.low.clone(), high: config.prior.high.clone() },
            PriorKind::Gaussian => Prior::Gaussian { dim: targets.dim, std: config.prior.std },
        };
        let schedule = ContractionSchedule::new(config.schedule.alpha0, config.schedule.beta)?;
        let path = match config.path.kind {
            PathKind::Linear => TrainingPath::Linear,
            PathKind::AffineProxy => TrainingPath::AffineProxy,
        };
        Ok(Self {
            config: config.clone(),
            targets,
            demonstrations,
            geometry: ProxyGeometry { atlas: Arc::new(atlas), selector },
            atlas_seconds,
            prior,
            schedule,
            path,
        })
    }

    /// What `msfm inspect` prints: data, splits, normalisation and atlas statistics.
    pub fn summary(&self) -> serde_json::Value {
        let ranks = self.geometry.atlas.rank_statistics();
        let mut summary = serde_json::json!({
            "data": self.config.data.kind,
            "state_dim": self.dim(),
            "cond_dim": self.targets.cond_dim,
            "training_rows": self.targets.len(),
            "atlas": {
                "anchors": self.geometry.atlas.len(),
                "neighbours": self.config.geometry.neighbours,
                "energy": self.config.geometry.energy,
                "rank": self.config.geometry.rank,
                "action_weight": self.config.geometry.action_weight,
                "selector": self.config.geometry.selector,
                "retained_dim": {"min": ranks.min, "median": ranks.median, "mean": ranks.mean, "max": ranks.max,
                                 "histogram": ranks.histogram},
                "build_seconds": self.atlas_seconds,
            },
        });
        if let Some(demos) = &self.demonstrations {
            let split = |rows: &SplitRows| serde_json::json!({
                "episodes": rows.episodes, "complete_horizons": rows.raw.len(), "dropped_horizons": rows.dropped,
            });
            summary["data_root"] = self.config.data.data_root().display().to_string().into();
            summary["splits"] = serde_json::json!({
                "train": split(&demos.train), "val": split(&demos.val), "test": split(&demos.test),
            });
            summary["normalization"] = serde_json::json!({
                "rule": "x̂ = 2(x − min)/(max − min) − 1 per feature, min/max over the training split; \
                         the 8 horizon steps share the pusher's x and y; cos θ and sin θ are kept as they are",
                "target": demos.normalization.target,
                "condition": demos.normalization.condition,
            });
        }
        summary
    }

    /// The rows validation draws from: the validation split, or the training targets.
    pub fn validation_rows(&self) -> &TargetSet {
        self.demonstrations.as_ref().map_or(&self.targets, |d| &d.val.normalized)
    }

    /// State dimension `n`.
    pub fn dim(&self) -> usize {
        self.targets.dim
    }

    /// The network the config describes, initialised from `seed` on `device` with every
    /// parameter drawn at once (see [`init_seeded`]).
    pub fn init_network(&self, device: &Device, seed: u64) -> Result<VelocityNet, TrainError> {
        let m = &self.config.model;
        match m.kind {
            ModelKind::Mlp => {
                let activation = m.activation.unwrap_or(ActivationKind::Tanh).activation();
                let config = MlpConfig::new(self.dim())
                    .with_cond_dim(self.targets.cond_dim)
                    .with_hidden(m.hidden.clone())
                    .with_activation(activation);
                let net = init_seeded(device, seed, |d| Ok::<_, TrainError>(config.init(d)))?;
                Ok(VelocityNet::Mlp(net))
            }
            ModelKind::Unet => {
                let config = m.unet_config(self.dim(), self.targets.cond_dim)?;
                let net = init_seeded(device, seed, |d| config.init(d)).map_err(|e| TrainError::Config {
                    key: "model".into(),
                    value: String::new(),
                    reason: e.to_string(),
                })?;
                Ok(VelocityNet::Unet(net))
            }
        }
    }
}
