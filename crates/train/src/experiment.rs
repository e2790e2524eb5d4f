//! Turning a config into the pieces a run needs: targets, the proxy atlas, the source
//! distribution, the schedule, the training path and the network.

use std::sync::Arc;

use burn::tensor::Device;
use std::path::Path;

use msfm_data::robomimic::{self, Anchor, RobomimicFile};
use msfm_data::{EllipseConfig, EpisodeSplit, MinMax, Normalization, PushtReplay, TargetSet, pusht};
use msfm_flow::{ContractionSchedule, LossWeights, Method as StepRule, Solver, TimeGrid, TrainingPath};
use msfm_geometry::{AffineProxyAtlas, AtlasConfig, Geometry, ProxyGeometry, RankRule, RotationBlocks, Selector};
use msfm_nn::{MlpConfig, init_seeded};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::config::*;
use msfm_flow::tensor::matrix;
use msfm_flow::{FlowMatchingField, ManifoldStableField, VelocityField};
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
    /// Horizons dropped at episode ends (Push-T; Square pads instead).
    pub dropped: usize,
    /// Square: the anchor pose of each row, which its tokens are relative to.
    pub anchors: Vec<Anchor>,
}

/// A demonstration dataset with its episode split and normalisation.
#[derive(Clone, Debug)]
pub struct Demonstrations {
    /// Training rows (the atlas and the normalisation are fitted on them only).
    pub train: SplitRows,
    /// Validation rows (checkpoint selection).
    pub val: SplitRows,
    /// Held-out test rows (never used for selection); square_ph has none.
    pub test: Option<SplitRows>,
    /// The fitted normalisation.
    pub normalization: Normalization,
    /// How a generated plan becomes commands.
    pub decoder: Decoder,
}

/// How plans are decoded to what a controller consumes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Decoder {
    /// Denormalise and clip to `[low, high]` (Push-T: the 512 × 512 workspace).
    Clip {
        /// Lower bound.
        low: f64,
        /// Upper bound.
        high: f64,
    },
    /// Square: the first `actions` tokens against the plan's anchor, as absolute OSC_POSE
    /// commands `[p, axis-angle, gripper]` after one final projection.
    Tokens {
        /// Translation scale (m).
        sigma_p: f64,
        /// Leading tokens decoded (the ones a rollout executes).
        actions: usize,
    },
}

/// Loss weights of one Square token `(u, vec(M), g)`: equal position, rotation and gripper
/// weights, rotation-matrix errors times the canonical ½ (Appendix H).
pub const TOKEN_LOSS_WEIGHTS: [f64; robomimic::TOKEN_DIM] = [1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 1.0];

impl Demonstrations {
    /// The rows of `split`.
    pub fn rows(&self, split: Split) -> Result<&SplitRows, TrainError> {
        match split {
            Split::Train => Ok(&self.train),
            Split::Val => Ok(&self.val),
            Split::Test => self.test.as_ref().ok_or_else(|| TrainError::Config {
                key: "split".into(),
                value: "test".into(),
                reason: "this dataset has no test partition; use val".into(),
            }),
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
            SplitRows { normalized, raw: horizons.set, episodes: episodes.len(), dropped: horizons.dropped, anchors: Vec::new() }
        };
        Ok(Self {
            val: rows(&split.val, replay.horizons(&split.val, data.horizon)),
            test: Some(rows(&split.test, replay.horizons(&split.test, data.horizon))),
            train: rows(&split.train, train),
            normalization,
            decoder: Decoder::Clip { low: 0.0, high: PUSHT_WORKSPACE },
        })
    }

    /// Square: token samples of the train and valid masks; `σ_p` from the config or the
    /// training rule. Tokens are already scaled, so only the observations are normalised.
    fn square(config: &ExperimentConfig) -> Result<Self, TrainError> {
        let data = &config.data;
        let file = RobomimicFile::open(&data.resolve(&data.path), &data.obs_keys)?;
        let train = file.masked(&data.train_mask)?;
        let val = file.masked(&data.val_mask)?;
        let sigma_p = data.sigma_p.unwrap_or_else(|| robomimic::sigma_p_rule(&train, data.horizon));
        if !(sigma_p > 0.0 && sigma_p.is_finite()) {
            return Err(TrainError::Config {
                key: "data.sigma_p".into(),
                value: sigma_p.to_string(),
                reason: "the training rule gave no positive translation scale (goals never leave their anchors); set data.sigma_p".into(),
            });
        }
        let train_samples = robomimic::token_samples(&train, data.horizon, sigma_p);
        let token_features: Vec<usize> = (0..robomimic::TOKEN_DIM).collect();
        let normalization = Normalization {
            target: MinMax::fit(&[], robomimic::TOKEN_DIM, &token_features, "data (tokens)")?,
            condition: MinMax::fit(&train_samples.set.conditions, data.cond_dim(), &[], "data (observations)")?,
        };
        let rows = |demos: usize, samples: robomimic::TokenSamples| {
            let mut normalized = samples.set.clone();
            normalization.condition.apply(&mut normalized.conditions);
            SplitRows { normalized, raw: samples.set, episodes: demos, dropped: 0, anchors: samples.anchors }
        };
        Ok(Self {
            val: rows(val.len(), robomimic::token_samples(&val, data.horizon, sigma_p)),
            train: rows(train.len(), train_samples),
            test: None,
            normalization,
            decoder: Decoder::Tokens { sigma_p, actions: config.train.score_actions },
        })
    }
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
    /// MSFM's geometry (FM is evaluated against it too).
    pub geometry: ExperimentGeometry,
    /// Seconds spent building the atlas (0 when read from the cache).
    pub atlas_seconds: f64,
    /// `p₀`.
    pub prior: Prior,
    /// `α`, `q⊥`.
    pub schedule: ContractionSchedule,
    /// Where the regression targets come from.
    pub path: TrainingPath,
}

/// Where the rotation block starts within a Square token `(u, vec(M), g)`.
const SQUARE_ROTATION_OFFSET: usize = 3;

/// The proxy atlas of `targets` with the config's selector, from the cache in `cache_dir` when
/// it was built from the same data and geometry config; returns the build time (0 if cached).
fn proxy_geometry(config: &ExperimentConfig, targets: &TargetSet, cache_dir: Option<&Path>) -> Result<(ProxyGeometry, f64), TrainError> {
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
    let selector = match g.selector.expect("validated: proxies have a selector") {
        SelectorKind::NearestAnchor => Selector::NearestAnchor,
        SelectorKind::MinResidual => Selector::MinResidual,
        SelectorKind::Joint => Selector::Joint,
    };
    Ok((ProxyGeometry { atlas: Arc::new(atlas), selector }, seconds))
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
            DataKind::Square => {
                let demos = Demonstrations::square(config)?;
                (demos.train.normalized.clone(), Some(demos))
            }
        };
        let (geometry, atlas_seconds) = match config.geometry.kind {
            GeometryKind::AffineProxies => {
                let (proxies, seconds) = proxy_geometry(config, &targets, cache_dir)?;
                (ExperimentGeometry::Proxies(proxies), seconds)
            }
            GeometryKind::RotationBlocks => {
                let blocks = RotationBlocks::tokens(config.data.horizon, robomimic::TOKEN_DIM, SQUARE_ROTATION_OFFSET)?;
                (ExperimentGeometry::Rotations(blocks), 0.0)
            }
        };
        let prior = match config.prior.kind {
            PriorKind::Uniform => Prior::Uniform { low: config.prior.low.clone(), high: config.prior.high.clone() },
            PriorKind::Gaussian => Prior::Gaussian { dim: targets.dim, std: config.prior.std },
        };
        let schedule = ContractionSchedule::new(config.schedule.alpha0, config.schedule.beta)?;
        let path = match (config.path.kind, &geometry) {
            (PathKind::Linear, _) => TrainingPath::Linear,
            (PathKind::AffineProxy, _) => TrainingPath::AffineProxy,
            (PathKind::So3Tubular, ExperimentGeometry::Rotations(blocks)) => {
                TrainingPath::So3Tubular { offsets: blocks.offsets().to_vec() }
            }
            (PathKind::So3Tubular, ExperimentGeometry::Proxies(_)) => unreachable!("validated: so3_tubular needs rotation blocks"),
        };
        Ok(Self { config: config.clone(), targets, demonstrations, geometry, atlas_seconds, prior, schedule, path })
    }

    /// What `msfm inspect` prints: data, splits, normalisation and the geometry's statistics.
    pub fn summary(&self) -> serde_json::Value {
        let mut summary = serde_json::json!({
            "data": self.config.data.kind,
            "state_dim": self.dim(),
            "cond_dim": self.targets.cond_dim,
            "training_rows": self.targets.len(),
        });
        match &self.geometry {
            ExperimentGeometry::Proxies(proxies) => {
                let ranks = proxies.atlas.rank_statistics();
                summary["atlas"] = serde_json::json!({
                    "anchors": proxies.atlas.len(),
                    "neighbours": self.config.geometry.neighbours,
                    "energy": self.config.geometry.energy,
                    "rank": self.config.geometry.rank,
                    "action_weight": self.config.geometry.action_weight,
                    "selector": self.config.geometry.selector,
                    "retained_dim": {"min": ranks.min, "median": ranks.median, "mean": ranks.mean, "max": ranks.max,
                                     "histogram": ranks.histogram},
                    "build_seconds": self.atlas_seconds,
                });
            }
            ExperimentGeometry::Rotations(blocks) => {
                summary["geometry"] = serde_json::json!({
                    "kind": "rotation_blocks",
                    "blocks_per_row": blocks.offsets().len(),
                    "offsets": format!("13j + {SQUARE_ROTATION_OFFSET}, j = 0..{}", blocks.offsets().len()),
                });
            }
        }
        let Some(demos) = &self.demonstrations else { return summary };
        summary["data_root"] = self.config.data.data_root().display().to_string().into();
        let split = |rows: &SplitRows| {
            let mut entry = serde_json::json!({"episodes": rows.episodes, "samples": rows.raw.len()});
            match demos.decoder {
                Decoder::Clip { .. } => {
                    entry["complete_horizons"] = rows.raw.len().into();
                    entry["dropped_horizons"] = rows.dropped.into();
                }
                Decoder::Tokens { .. } => {
                    let valid = rows.raw.mask.iter().filter(|&&m| m).count();
                    entry["valid_tokens"] = valid.into();
                    entry["padded_tokens"] = (rows.raw.mask.len() - valid).into();
                }
            }
            entry
        };
        summary["splits"] = serde_json::json!({"train": split(&demos.train), "val": split(&demos.val)});
        if let Some(test) = &demos.test {
            summary["splits"]["test"] = split(test);
        }
        match demos.decoder {
            Decoder::Clip { .. } => {
                summary["normalization"] = serde_json::json!({
                    "rule": "x̂ = 2(x − min)/(max − min) − 1 per feature, min/max over the training split; \
                             the 8 horizon steps share the pusher's x and y; cos θ and sin θ are kept as they are",
                    "target": demos.normalization.target,
                    "condition": demos.normalization.condition,
                });
            }
            Decoder::Tokens { sigma_p, .. } => {
                let data = &self.config.data;
                let mut offset = 0;
                let layout: Vec<serde_json::Value> = data
                    .obs_keys
                    .iter()
                    .map(|(key, width)| {
                        offset += width;
                        serde_json::json!({"key": key, "width": width, "offset": offset - width})
                    })
                    .collect();
                summary["file"] = data.resolve(&data.path).display().to_string().into();
                summary["sigma_p"] = serde_json::json!({
                    "value": sigma_p,
                    "source": if data.sigma_p.is_some() { "data.sigma_p" } else {
                        "training rule: RMS over valid training tokens and axes of R_aᵀ(p_h − p_a)"
                    },
                });
                summary["observation"] = serde_json::json!({
                    "dim": offset, "layout": layout,
                    "condition": "[o_{k−1}, o_k] (the first step repeats itself), min–max normalised on the training demos; \
                                  constant features centred",
                });
                summary["tokens"] = serde_json::json!({
                    "horizon": data.horizon,
                    "layout": "(R_aᵀ(p_h − p_a)/σ_p, vec(R_aᵀR_h) row-major, g_h)",
                    "train": token_statistics(&demos.train.raw),
                    "val": token_statistics(&demos.val.raw),
                });
            }
        }
        summary
    }

    /// How the squared errors of rows `index` of `source` are weighted: a plain mean, or for
    /// token sequences [`TOKEN_LOSS_WEIGHTS`] on valid tokens and nothing on padding.
    pub fn loss_weights(&self, source: &TargetSet, index: &[usize]) -> LossWeights {
        if source.mask.is_empty() {
            return LossWeights::mean(index.len());
        }
        let mask: Vec<bool> = index.iter().flat_map(|&i| source.row_mask(i).to_vec()).collect();
        LossWeights::tokens(index.len(), &mask, &TOKEN_LOSS_WEIGHTS)
    }

    /// The solver the method prescribes: MSFM in log time to `1 − δ`, FM uniformly in `t` to
    /// `1 − δ` (`δ = 0`: to `t = 1`).
    pub fn solver(&self, steps: usize, method: SolverMethod, delta: f64) -> Result<Solver, TrainError> {
        let rule = match method {
            SolverMethod::Euler => StepRule::Euler,
            SolverMethod::Midpoint => StepRule::Midpoint,
            SolverMethod::Rk4 => StepRule::Rk4,
        };
        let grid = match self.config.experiment.method {
            Method::Msfm => TimeGrid::Log { delta },
            Method::Fm => TimeGrid::Flow { end: 1.0 - delta },
        };
        Ok(Solver::new(rule, steps, grid)?)
    }

    /// Integrates plans from the sources `x0` with the method's field, each row with its
    /// (normalised) condition; `observe` sees every solver state.
    pub fn plan(
        &self,
        network: &VelocityNet,
        x0: Vec<f64>,
        conditions: Option<Vec<f64>>,
        solver: &Solver,
        device: &Device,
        observe: impl FnMut(usize, f64, &[f64]),
    ) -> Result<Vec<f64>, TrainError> {
        let n = self.dim();
        let rows = x0.len() / n;
        let cond_tensor = conditions.as_ref().map(|c| matrix(c, rows, self.targets.cond_dim, device));
        let planner = network.planner(n, cond_tensor, device);
        let field: Box<dyn VelocityField + '_> = match self.config.experiment.method {
            Method::Msfm => Box::new(ManifoldStableField::new(planner, self.geometry.as_dyn(), self.schedule, conditions)),
            Method::Fm => Box::new(FlowMatchingField::new(planner)),
        };
        Ok(solver.integrate(field.as_ref(), x0, observe)?)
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

/// Statistics of valid tokens: translation (σ_p units), rotation angle of `M` from the
/// identity (rad), and the share of closing gripper commands.
fn token_statistics(rows: &TargetSet) -> serde_json::Value {
    let (mut squares, mut largest, mut angles, mut closed, mut count) = ([0.0; 3], 0.0f64, Vec::new(), 0usize, 0usize);
    let per_row = rows.mask.len() / rows.len().max(1);
    for i in 0..rows.len() {
        for (j, token) in rows.target(i).chunks(robomimic::TOKEN_DIM).enumerate() {
            if !rows.mask[i * per_row + j] {
                continue;
            }
            for axis in 0..3 {
                squares[axis] += token[axis] * token[axis];
                largest = largest.max(token[axis].abs());
            }
            let m = msfm_geometry::so3::from_row_major(&token[3..12]);
            angles.push(msfm_geometry::so3::geodesic_angle(&msfm_geometry::so3::Mat3::identity(), &m));
            closed += usize::from(token[12] > 0.0);
            count += 1;
        }
    }
    let angle = crate::policy::Summary::of(&angles);
    serde_json::json!({
        "valid_tokens": count,
        "translation_rms": squares.map(|s| (s / count.max(1) as f64).sqrt()),
        "translation_max_abs": largest,
        "rotation_angle_rad": {"mean": angle.mean, "median": angle.median, "max": angle.max},
        "gripper_closed_share": closed as f64 / count.max(1) as f64,
    })
}
