//! Experiment configuration: TOML with every key known, every value validated, and `--set`
//! overrides applied before validation. The resolved config is saved into the run directory.
//!
//! Sections that choose between alternatives are tagged by their `kind` key, each variant holding
//! only its own keys; the enums of the lower crates (`Method`, `StepRule`, `TrainingPath`,
//! `Selector`, `Activation`) are the values, and the U-Net section overrides
//! `TemporalUnetConfig`'s own fields by name.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use msfm_data::EllipseConfig;
pub use msfm_flow::{Method, StepRule, TrainingPath};
pub use msfm_geometry::Selector;
pub use msfm_nn::Activation;
use msfm_nn::{NnError, TemporalUnetConfig};

use crate::error::TrainError;
use crate::task::TaskSection;
pub use crate::task::pusht::{PushtSection, SplitKind};
pub use crate::task::square::SquareSection;

/// `[experiment]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ExperimentSection {
    /// Run name (the default run directory is `runs/<name>`).
    pub name: String,
    /// Seed of every random draw (parameter init and the host RNG).
    #[serde(default)]
    pub seed: u64,
    /// `fm` or `msfm`.
    pub method: Method,
}

/// A split of a demonstration dataset.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    /// Training episodes.
    Train,
    /// Validation episodes.
    Val,
    /// Held-out test episodes.
    Test,
}

/// `[data]`: which task, with that task's own keys.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum DataSection {
    /// The synthetic ellipse arc of Appendix E.
    Ellipse(EllipseConfig),
    /// The Push-T replay demonstrations (Appendix G): 8-step pusher-target horizons
    /// conditioned on the pusher and block state.
    Pusht(PushtSection),
    /// robomimic Square (PH, low-dim; Appendix H): 64-token absolute-goal horizons on
    /// `(R³ × SO(3) × R)^64`, conditioned on two successive 59-dim observations.
    Square(SquareSection),
}

impl DataSection {
    /// The task's section.
    pub fn section(&self) -> &dyn TaskSection {
        match self {
            Self::Ellipse(e) => e,
            Self::Pusht(p) => p,
            Self::Square(s) => s,
        }
    }

    /// The task's name, as `data.kind` spells it.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Ellipse(_) => "ellipse",
            Self::Pusht(_) => "pusht",
            Self::Square(_) => "square",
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

    /// The section with `root` as its data root (none: the default).
    pub fn with_root(&self, root: Option<PathBuf>) -> Self {
        match self {
            Self::Ellipse(_) => self.clone(),
            Self::Pusht(p) => Self::Pusht(PushtSection { root, ..p.clone() }),
            Self::Square(q) => Self::Square(SquareSection { root, ..q.clone() }),
        }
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

/// `[prior]`: the source distribution `p₀`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum PriorSection {
    /// Uniform on the box `[low, high]`.
    Uniform(UniformPrior),
    /// `N(0, std² I)`.
    Gaussian(GaussianPrior),
}

/// `[prior] kind = "uniform"`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct UniformPrior {
    /// Lower corner.
    pub low: Vec<f64>,
    /// Upper corner.
    pub high: Vec<f64>,
}

/// `[prior] kind = "gaussian"`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GaussianPrior {
    /// Standard deviation.
    #[serde(default = "one")]
    pub std: f64,
}

fn one() -> f64 {
    1.0
}

/// `[geometry]`: the local affine proxy atlas (Algorithm 1) or the known SO(3) blocks. Without
/// `kind` the section is `affine_proxies`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum GeometrySection {
    /// The unknown manifold: local affine proxies fitted to the training targets.
    AffineProxies(ProxySection),
    /// The known manifold of token sequences: each token's 3×3 block lies on SO(3), the rest
    /// is unconstrained (Square).
    RotationBlocks(RotationSection),
}

/// `[geometry] kind = "affine_proxies"`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ProxySection {
    /// Neighbours per anchor.
    pub neighbours: usize,
    /// Fixed tangent dimension (set this or `energy`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rank: Option<usize>,
    /// Share of squared singular-value energy to keep (set this or `rank`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub energy: Option<f64>,
    /// The active-proxy selector.
    pub selector: Selector,
    /// Weight of the action term in the joint distance.
    #[serde(default = "one")]
    pub action_weight: f64,
}

/// `[geometry] kind = "rotation_blocks"`: no keys, the blocks follow from the token layout.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RotationSection {}

/// `[schedule]`: `α(t) = α₀ + β/(1 − t)`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ScheduleSection {
    /// `α₀`.
    #[serde(default)]
    pub alpha0: f64,
    /// `β`.
    #[serde(default = "one")]
    pub beta: f64,
}

/// `[path]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PathSection {
    /// Which path.
    pub kind: TrainingPath,
}

/// `[model]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ModelSection {
    /// A multilayer perceptron on `[x, t, c]`.
    Mlp(MlpSection),
    /// The temporal conditional U-Net (shared docs/unet.md).
    Unet(UnetSection),
}

/// `[model] kind = "mlp"`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MlpSection {
    /// Hidden widths.
    pub hidden: Vec<usize>,
    /// Hidden activation.
    pub activation: Activation,
}

/// The paper's U-Net presets.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum UnetPreset {
    /// 2 × 8, widths 16/32/64, k5, 8 groups, ELU, d = 32, raw 6-dim condition.
    Pusht,
    /// 13 × 64, widths 32/60/124, k3, 4 groups, SiLU, d = 78, 118 → 74 condition encoder.
    Square,
}

impl UnetPreset {
    fn config(self) -> TemporalUnetConfig {
        match self {
            Self::Pusht => TemporalUnetConfig::pusht(),
            Self::Square => TemporalUnetConfig::square(),
        }
    }
}

/// `[model] kind = "unet"`: starts from `preset` (or from nothing, then every required field
/// of `TemporalUnetConfig` must be given) and any `TemporalUnetConfig` field given here
/// overrides it. `channels` sets both the input and output channels; `cond_embed = 0` feeds the
/// raw condition to FiLM; `cond_dim` always follows the data.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct UnetSection {
    /// The preset to start from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preset: Option<UnetPreset>,
    /// Channels per sequence step (the state is `horizon × channels`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub channels: Option<usize>,
    /// Fields of `TemporalUnetConfig` by name.
    #[serde(flatten)]
    pub fields: toml::Table,
}

/// The `TemporalUnetConfig` fields `TemporalUnetConfig::new` takes, which a preset-less section
/// must give (`channels` stands for the two channel counts; `cond_dim` follows the data).
const UNET_REQUIRED: [&str; 9] = [
    "horizon",
    "widths",
    "kernel",
    "groups",
    "activation",
    "blocks_per_level",
    "mid_blocks",
    "time_dim",
    "time_hidden",
];

impl ModelSection {
    /// The same network with every field spelled out and no preset, so a checkpoint's config
    /// builds its network without today's presets.
    pub fn expanded(&self, state_dim: usize, cond_dim: usize) -> Result<Self, TrainError> {
        let Self::Unet(unet) = self else { return Ok(self.clone()) };
        let config = unet.unet_config(state_dim, cond_dim)?;
        let mut fields = toml::Table::try_from(&config)
            .map_err(|e| invalid("model", "", &format!("cannot expand the U-Net config: {e}")))?;
        for key in ["input_channels", "output_channels", "cond_dim"] {
            fields.remove(key);
        }
        Ok(Self::Unet(UnetSection { preset: None, channels: Some(config.input_channels), fields }))
    }
}

impl UnetSection {
    /// The U-Net this section describes for a `state_dim`-dimensional state and a
    /// `cond_dim`-dimensional raw condition; errors name the `model.*` key.
    pub fn unet_config(
        &self,
        state_dim: usize,
        cond_dim: usize,
    ) -> Result<TemporalUnetConfig, TrainError> {
        let to_table = |config: &TemporalUnetConfig| {
            toml::Table::try_from(config)
                .map_err(|e| invalid("model", "", &format!("cannot expand the U-Net config: {e}")))
        };
        // Every field name, with the optional ones filled, and the defaults of `new`.
        let known = to_table(&TemporalUnetConfig::square())?;
        let mut table = match self.preset {
            Some(preset) => to_table(&preset.config())?,
            None => {
                let given = |key: &str| {
                    if key == "channels" {
                        self.channels.is_some()
                    } else {
                        self.fields.contains_key(key)
                    }
                };
                if let Some(key) =
                    std::iter::once("channels").chain(UNET_REQUIRED).find(|k| !given(k))
                {
                    return Err(invalid(
                        &format!("model.{key}"),
                        "(absent)",
                        "required without model.preset",
                    ));
                }
                let mut base = to_table(&TemporalUnetConfig::new(
                    0,
                    0,
                    0,
                    Vec::new(),
                    0,
                    0,
                    Activation::Tanh,
                    0,
                    0,
                    0,
                    0,
                    0,
                ))?;
                base.retain(|k, _| !UNET_REQUIRED.contains(&AsRef::<str>::as_ref(k)));
                base
            }
        };
        for (key, value) in &self.fields {
            if !known.contains_key(key)
                || matches!(key.as_str(), "input_channels" | "output_channels" | "cond_dim")
            {
                return Err(invalid(
                    &format!("model.{key}"),
                    value,
                    "not a U-Net field (see TemporalUnetConfig; use channels for both channel counts)",
                ));
            }
            table.insert(key.clone(), value.clone());
        }
        if let Some(c) = self.channels {
            table.insert("input_channels".into(), toml::Value::Integer(c as i64));
            table.insert("output_channels".into(), toml::Value::Integer(c as i64));
        }
        if table.get("cond_embed").and_then(toml::Value::as_integer) == Some(0) || cond_dim == 0 {
            table.remove("cond_embed");
        }
        table.insert("cond_dim".into(), toml::Value::Integer(cond_dim as i64));
        let config: TemporalUnetConfig =
            table.try_into().map_err(|e: toml::de::Error| invalid("model", "", e.message()))?;
        if config.input_channels * config.horizon != state_dim {
            return Err(invalid(
                "model.horizon",
                config.horizon,
                &format!(
                    "horizon × channels = {} × {} must equal the state dimension {state_dim}",
                    config.horizon, config.input_channels
                ),
            ));
        }
        config.validate().map_err(|e| match e {
            NnError::Invalid { field, value, reason } => {
                let key = match field {
                    "input_channels" | "output_channels" => "channels",
                    other => other,
                };
                TrainError::Config { key: format!("model.{key}"), value, reason }
            }
            other => TrainError::Config {
                key: "model".into(),
                value: String::new(),
                reason: other.to_string(),
            },
        })?;
        Ok(config)
    }
}

/// `[optimizer]`: AdamW with explicit PyTorch-style hyper-parameters (weight decay 0 is Adam).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct OptimizerSection {
    /// Peak learning rate.
    pub lr: f64,
    /// `β₁`.
    #[serde(default = "beta1")]
    pub beta1: f64,
    /// `β₂`.
    #[serde(default = "beta2")]
    pub beta2: f64,
    /// `ε` (added after the square root, as in PyTorch).
    #[serde(default = "eps")]
    pub eps: f64,
    /// Decoupled weight decay.
    #[serde(default)]
    pub weight_decay: f64,
}

fn beta1() -> f64 {
    0.9
}
fn beta2() -> f64 {
    0.999
}
fn eps() -> f64 {
    1e-8
}

/// Learning-rate decay after warmup.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum LrDecay {
    /// Constant at the peak.
    Constant,
    /// Cosine from the peak to `min_lr` at the last step.
    Cosine,
}

/// `[train]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrainSection {
    /// Optimizer updates.
    pub steps: usize,
    /// Batch size.
    pub batch_size: usize,
    /// Linear warmup steps.
    #[serde(default)]
    pub warmup_steps: usize,
    /// Decay after warmup.
    #[serde(default = "constant")]
    pub lr_decay: LrDecay,
    /// Final learning rate of the cosine decay.
    #[serde(default)]
    pub min_lr: f64,
    /// Global gradient-norm clip (0 = none).
    #[serde(default)]
    pub grad_clip: f64,
    /// EMA decay of the weights (0 = no EMA; the live weights are evaluated).
    #[serde(default)]
    pub ema_decay: f64,
    /// Validate (and checkpoint) every this many steps.
    pub val_every: usize,
    /// Fixed validation tuples `(x₀, x₁, t)`.
    pub val_size: usize,
    /// Stop after this many steps without a better validation metric (0 = never).
    #[serde(default)]
    pub patience_steps: usize,
    /// Flow times are drawn from `U[0, 1 − t_gap]`.
    #[serde(default = "t_gap")]
    pub t_gap: f64,
    /// Training metrics are averaged and logged every this many steps.
    #[serde(default = "log_every")]
    pub log_every: usize,
    /// How training rows are drawn.
    #[serde(default = "random_order")]
    pub batches: BatchOrder,
    /// What selects the best checkpoint.
    #[serde(default = "velocity_selection")]
    pub select: Selection,
    /// Also compute the integrated score at every validation when the velocity selects, and
    /// keep the checkpoint it ranks best as `checkpoints/best_score`: both selections from one
    /// run, for comparing them. Early stopping still follows `select`.
    #[serde(default)]
    pub track_score: bool,
    /// Integrated score: fixed validation examples.
    #[serde(default = "score_examples")]
    pub score_examples: usize,
    /// Integrated score: Gaussian draws per example.
    #[serde(default = "score_draws")]
    pub score_draws: usize,
    /// Integrated score: leading actions scored (the ones a rollout executes).
    #[serde(default = "score_actions")]
    pub score_actions: usize,
}

/// The validation metric that selects checkpoints.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Selection {
    /// The velocity loss on fixed validation tuples (MSFM: its parallel part).
    Velocity,
    /// The integrated validation score of sampled plans (Appendix H): the first
    /// `score_actions` actions of plans for `score_examples` validation examples ×
    /// `score_draws` draws against their demonstrations. Push-T: the squared error per
    /// coordinate in normalised units. Square: (squared position error in σ_p units + squared geodesic
    /// angle after projection + squared clipped-gripper error) / 7.
    IntegratedScore,
}

fn velocity_selection() -> Selection {
    Selection::Velocity
}
fn score_examples() -> usize {
    256
}
fn score_draws() -> usize {
    4
}
fn score_actions() -> usize {
    4
}

/// How a training batch picks its target rows.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum BatchOrder {
    /// Independent uniform draws with replacement.
    Random,
    /// Epochs: a seeded permutation of the training rows per epoch, walked in batches (the last
    /// batch of an epoch holds the remainder). An epoch is `ceil(rows / batch_size)` steps.
    Epochs,
}

fn random_order() -> BatchOrder {
    BatchOrder::Random
}

fn constant() -> LrDecay {
    LrDecay::Constant
}
fn t_gap() -> f64 {
    1e-6
}
fn log_every() -> usize {
    10
}

/// `[sample]`: the final evaluation and `msfm sample`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SampleSection {
    /// Source draws.
    pub count: usize,
    /// Solver steps.
    pub steps: usize,
    /// Step rule.
    pub method: StepRule,
    /// Terminal gap: MSFM integrates in log time to `1 − δ`, FM in `t` to `1 − δ` (0 allowed).
    pub delta: f64,
    /// Seed of the source draws (independent of training).
    #[serde(default)]
    pub seed: u64,
    /// Trajectories kept for figures.
    #[serde(default = "trajectories")]
    pub trajectories: usize,
    /// Conditioned data: the split whose conditions are planned for (one plan per horizon, at
    /// most `count`), scored against its demonstrations.
    #[serde(default = "test_split")]
    pub split: Split,
}

fn test_split() -> Split {
    Split::Test
}

fn trajectories() -> usize {
    64
}

/// A whole experiment.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ExperimentConfig {
    /// `[experiment]`.
    pub experiment: ExperimentSection,
    /// `[data]`.
    pub data: DataSection,
    /// `[prior]`.
    pub prior: PriorSection,
    /// `[geometry]`.
    pub geometry: GeometrySection,
    /// `[schedule]`.
    #[serde(default = "default_schedule")]
    pub schedule: ScheduleSection,
    /// `[path]`.
    pub path: PathSection,
    /// `[model]`.
    pub model: ModelSection,
    /// `[optimizer]`.
    pub optimizer: OptimizerSection,
    /// `[train]`.
    pub train: TrainSection,
    /// `[sample]`.
    pub sample: SampleSection,
}

fn default_schedule() -> ScheduleSection {
    ScheduleSection { alpha0: 0.0, beta: 1.0 }
}

pub(crate) fn invalid(key: &str, value: impl ToString, reason: &str) -> TrainError {
    TrainError::Config {
        key: key.to_string(),
        value: value.to_string(),
        reason: reason.to_string(),
    }
}

pub(crate) fn positive(key: &str, v: f64) -> Result<(), TrainError> {
    if v > 0.0 && v.is_finite() {
        Ok(())
    } else {
        Err(invalid(key, v, "must be positive and finite"))
    }
}

pub(crate) fn nonzero(key: &str, v: usize) -> Result<(), TrainError> {
    if v > 0 { Ok(()) } else { Err(invalid(key, v, "must be at least 1")) }
}

/// The largest layer width, time width or horizon a config may ask for: 64 times the widest
/// preset, and small enough that no product of two such sizes can overflow.
pub const SHAPE_LIMIT: usize = 1 << 16;

/// The most solver steps per plan (`sample.steps`, `msfm sample --steps`).
pub const STEPS_LIMIT: usize = 1 << 20;

/// The most Gaussian draws per scored example.
const DRAWS_LIMIT: usize = 1 << 10;

pub(crate) fn at_most(key: &str, v: usize, limit: usize) -> Result<(), TrainError> {
    if v <= limit { Ok(()) } else { Err(invalid(key, v, &format!("must be at most {limit}"))) }
}

fn nonneg(key: &str, v: f64) -> Result<(), TrainError> {
    if v >= 0.0 && v.is_finite() { Ok(()) } else { Err(invalid(key, v, "must be >= 0 and finite")) }
}

impl ExperimentConfig {
    /// Reads `path`, applies `overrides` (`key.path=value`, the value in TOML syntax or a bare
    /// string) and validates the result.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self, TrainError> {
        let mut table = read_table(path)?;
        for item in overrides {
            apply_override(&mut table, item)?;
        }
        Self::from_table(path, table)
    }

    /// Reads the resolved config a run saved (`<run>/config.toml` or a checkpoint's). Runs made
    /// before the sections were split by kind saved every kind's keys; when the file does not
    /// load as it is, the keys that writer added for the other kinds are dropped and it is read
    /// again (the first error stands if that does not help).
    pub fn load_resolved(path: &Path) -> Result<Self, TrainError> {
        Self::load(path, &[]).or_else(|first| {
            let mut table = read_table(path)?;
            if drop_legacy_keys(&mut table) {
                Self::from_table(path, table).map_err(|_| first)
            } else {
                Err(first)
            }
        })
    }

    fn from_table(path: &Path, mut table: toml::Table) -> Result<Self, TrainError> {
        if let Some(geometry) = table.get_mut("geometry").and_then(toml::Value::as_table_mut) {
            geometry.entry("kind").or_insert_with(|| "affine_proxies".into());
        }
        let config: Self = table.try_into().map_err(|e: toml::de::Error| TrainError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        config.validate()?;
        Ok(config)
    }

    /// The config as TOML; a value TOML cannot hold is an error, never an empty file.
    pub fn to_toml(&self) -> Result<String, TrainError> {
        toml::to_string_pretty(self).map_err(|e| TrainError::Config {
            key: "experiment".into(),
            value: self.experiment.name.clone(),
            reason: format!("the config cannot be written as TOML: {e}"),
        })
    }

    /// Checks every value; the error names the key, the value and the rule.
    pub fn validate(&self) -> Result<(), TrainError> {
        // A leading '.' would allow `..`, a directory outside `runs/`, or a hidden one.
        let name = &self.experiment.name;
        if name.is_empty()
            || name.starts_with('.')
            || !name.chars().all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c))
        {
            return Err(invalid(
                "experiment.name",
                name,
                "use letters, digits, '_', '-' or '.', not starting with '.'",
            ));
        }
        // Before anything multiplies them: a product of absurd sizes would wrap around.
        at_most("data.horizon", self.data.section().horizon(), SHAPE_LIMIT)?;
        let dim = self.data.state_dim();
        match &self.prior {
            PriorSection::Uniform(u) => {
                if u.low.len() != dim {
                    return Err(invalid(
                        "prior.low",
                        format!("{:?}", u.low),
                        "needs one value per state dimension",
                    ));
                }
                if u.high.len() != dim {
                    return Err(invalid(
                        "prior.high",
                        format!("{:?}", u.high),
                        "needs one value per state dimension",
                    ));
                }
                for (l, h) in u.low.iter().zip(&u.high) {
                    if h <= l || !l.is_finite() || !h.is_finite() {
                        return Err(invalid(
                            "prior.high",
                            format!("{:?}", u.high),
                            "must exceed prior.low in every coordinate",
                        ));
                    }
                }
            }
            PriorSection::Gaussian(g) => positive("prior.std", g.std)?,
        }
        self.data.section().validate(self)?;
        let rotations = matches!(self.geometry, GeometrySection::RotationBlocks(_));
        if rotations != matches!(self.data, DataSection::Square(_)) {
            return Err(invalid(
                "geometry.kind",
                if rotations { "rotation_blocks" } else { "affine_proxies" },
                "rotation_blocks is the known manifold of data.kind = \"square\"; other data use affine_proxies",
            ));
        }
        match (self.path.kind, rotations) {
            (TrainingPath::So3Tubular, false) => {
                return Err(invalid(
                    "path.kind",
                    "so3_tubular",
                    "needs geometry.kind = rotation_blocks",
                ));
            }
            (TrainingPath::AffineProxy, true) => {
                return Err(invalid(
                    "path.kind",
                    "affine_proxy",
                    "needs geometry.kind = affine_proxies",
                ));
            }
            _ => {}
        }
        let scored = self.train.select == Selection::IntegratedScore;
        if scored && self.train.track_score {
            return Err(invalid(
                "train.track_score",
                true,
                "train.select = \"integrated_score\" already keeps the score's best as checkpoints/best",
            ));
        }
        if scored || self.train.track_score {
            if !self.data.section().has_integrated_score() {
                let (key, value) = if scored {
                    ("train.select", "integrated_score")
                } else {
                    ("train.track_score", "true")
                };
                let reason = format!(
                    "data.kind = \"{}\" defines no integrated score (Push-T and Square do)",
                    self.data.kind()
                );
                return Err(invalid(key, value, &reason));
            }
            nonzero("train.score_examples", self.train.score_examples)?;
            nonzero("train.score_draws", self.train.score_draws)?;
            at_most("train.score_draws", self.train.score_draws, DRAWS_LIMIT)?;
            nonzero("train.score_actions", self.train.score_actions)?;
            if self.train.score_actions > self.data.section().horizon() {
                return Err(invalid(
                    "train.score_actions",
                    self.train.score_actions,
                    "must not exceed data.horizon",
                ));
            }
        }
        if let GeometrySection::AffineProxies(proxies) = &self.geometry {
            self.validate_proxies(proxies, dim)?;
        }
        nonneg("schedule.alpha0", self.schedule.alpha0)?;
        positive("schedule.beta", self.schedule.beta)?;
        match &self.model {
            ModelSection::Mlp(m) => {
                if m.hidden.is_empty() || m.hidden.contains(&0) {
                    return Err(invalid(
                        "model.hidden",
                        format!("{:?}", m.hidden),
                        "needs at least one layer, all widths >= 1",
                    ));
                }
                m.hidden.iter().try_for_each(|&h| at_most("model.hidden", h, SHAPE_LIMIT))?;
            }
            ModelSection::Unet(u) => {
                let unet = u.unet_config(dim, self.data.cond_dim())?;
                unet.widths.iter().try_for_each(|&w| at_most("model.widths", w, SHAPE_LIMIT))?;
                at_most("model.time_dim", unet.time_dim, SHAPE_LIMIT)?;
                at_most("model.time_hidden", unet.time_hidden, SHAPE_LIMIT)?;
                at_most("model.cond_embed", unet.cond_embed.unwrap_or(0), SHAPE_LIMIT)?;
            }
        }
        positive("optimizer.lr", self.optimizer.lr)?;
        for (key, v) in
            [("optimizer.beta1", self.optimizer.beta1), ("optimizer.beta2", self.optimizer.beta2)]
        {
            if !(0.0..1.0).contains(&v) {
                return Err(invalid(key, v, "must be in [0, 1)"));
            }
        }
        positive("optimizer.eps", self.optimizer.eps)?;
        nonneg("optimizer.weight_decay", self.optimizer.weight_decay)?;
        let t = &self.train;
        nonzero("train.steps", t.steps)?;
        nonzero("train.batch_size", t.batch_size)?;
        if t.warmup_steps >= t.steps && t.warmup_steps > 0 {
            return Err(invalid(
                "train.warmup_steps",
                t.warmup_steps,
                "must be smaller than train.steps",
            ));
        }
        nonneg("train.min_lr", t.min_lr)?;
        if t.min_lr > self.optimizer.lr {
            return Err(invalid("train.min_lr", t.min_lr, "must not exceed optimizer.lr"));
        }
        nonneg("train.grad_clip", t.grad_clip)?;
        if !(0.0..1.0).contains(&t.ema_decay) {
            return Err(invalid("train.ema_decay", t.ema_decay, "must be in [0, 1)"));
        }
        nonzero("train.val_every", t.val_every)?;
        nonzero("train.val_size", t.val_size)?;
        nonzero("train.log_every", t.log_every)?;
        if !(t.t_gap > 0.0 && t.t_gap < 1.0) {
            return Err(invalid("train.t_gap", t.t_gap, "must be in (0, 1)"));
        }
        let s = &self.sample;
        nonzero("sample.count", s.count)?;
        nonzero("sample.steps", s.steps)?;
        at_most("sample.steps", s.steps, STEPS_LIMIT)?;
        let delta_ok = match self.experiment.method {
            Method::Msfm => s.delta > 0.0 && s.delta < 1.0,
            Method::Fm => (0.0..1.0).contains(&s.delta),
        };
        if !delta_ok {
            return Err(invalid(
                "sample.delta",
                s.delta,
                "must be in (0, 1) for msfm and [0, 1) for fm",
            ));
        }
        Ok(())
    }

    fn validate_proxies(&self, g: &ProxySection, dim: usize) -> Result<(), TrainError> {
        if let DataSection::Ellipse(ellipse) = &self.data
            && g.neighbours >= ellipse.count
        {
            return Err(invalid(
                "geometry.neighbours",
                g.neighbours,
                "must be smaller than the number of data points",
            ));
        }
        nonzero("geometry.neighbours", g.neighbours)?;
        match (g.rank, g.energy) {
            (Some(r), None) => {
                if r == 0 || r > dim {
                    return Err(invalid(
                        "geometry.rank",
                        r,
                        "must be between 1 and the state dimension",
                    ));
                }
                // Centred on their mean, k points span at most k − 1 directions.
                if g.neighbours <= r {
                    return Err(invalid(
                        "geometry.neighbours",
                        g.neighbours,
                        &format!("a rank-{r} proxy needs at least {} neighbours", r + 1),
                    ));
                }
            }
            (None, Some(e)) => {
                if !(e > 0.0 && e <= 1.0) {
                    return Err(invalid("geometry.energy", e, "must be in (0, 1]"));
                }
            }
            _ => {
                return Err(invalid(
                    "geometry.rank",
                    format!("{:?}", g.rank),
                    "set exactly one of geometry.rank and geometry.energy",
                ));
            }
        }
        positive("geometry.action_weight", g.action_weight)?;
        if g.selector == Selector::Joint && self.data.cond_dim() == 0 {
            return Err(invalid(
                "geometry.selector",
                "joint",
                "needs a conditioned dataset; the ellipse has no condition",
            ));
        }
        Ok(())
    }
}

fn read_table(path: &Path) -> Result<toml::Table, TrainError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| TrainError::Io { path: path.to_path_buf(), message: e.to_string() })?;
    toml::from_str(&text)
        .map_err(|e| TrainError::Parse { path: path.to_path_buf(), message: e.to_string() })
}

/// The keys the resolved-config writer before the per-kind sections saved for the other kinds:
/// `(section, kind, keys)`.
const LEGACY_KEYS: [(&str, &str, &[&str]); 6] = [
    (
        "data",
        "ellipse",
        &[
            "root",
            "horizon",
            "split",
            "split_file",
            "val_episodes",
            "test_episodes",
            "split_seed",
            "path",
            "obs_keys",
            "sigma_p",
            "train_mask",
            "val_mask",
        ],
    ),
    (
        "data",
        "pusht",
        &["count", "phi_start", "phi_end", "path", "obs_keys", "sigma_p", "train_mask", "val_mask"],
    ),
    (
        "data",
        "square",
        &[
            "count",
            "phi_start",
            "phi_end",
            "split",
            "split_file",
            "val_episodes",
            "test_episodes",
            "split_seed",
        ],
    ),
    ("prior", "uniform", &["std"]),
    ("prior", "gaussian", &["low", "high"]),
    ("geometry", "rotation_blocks", &["neighbours", "rank", "energy", "selector", "action_weight"]),
];

/// Drops [`LEGACY_KEYS`] from their sections; whether anything was dropped.
fn drop_legacy_keys(table: &mut toml::Table) -> bool {
    let mut dropped = false;
    for (section, kind, keys) in LEGACY_KEYS {
        let Some(entry) = table.get_mut(section).and_then(toml::Value::as_table_mut) else {
            continue;
        };
        if entry.get("kind").and_then(toml::Value::as_str) == Some(kind) {
            for key in keys {
                dropped |= entry.remove(*key).is_some();
            }
        }
    }
    dropped
}

/// Sets `a.b.c = value` in a TOML table, creating tables on the way.
fn apply_override(table: &mut toml::Table, item: &str) -> Result<(), TrainError> {
    let (key, raw) =
        item.split_once('=').ok_or_else(|| invalid("--set", item, "expected key.path=value"))?;
    let key = key.trim();
    let value: toml::Value = match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
        Ok(mut t) => t.remove("v").unwrap_or(toml::Value::String(raw.to_string())),
        Err(_) => toml::Value::String(raw.trim().to_string()),
    };
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(invalid("--set", item, "empty key segment"));
    }
    let mut node = table;
    for part in &parts[..parts.len() - 1] {
        let entry =
            node.entry(part.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        node = entry
            .as_table_mut()
            .ok_or_else(|| invalid(key, raw, "a parent of this key is not a table"))?;
    }
    node.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(text: &str) -> (tempfile::TempDir, std::path::PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, text).unwrap();
        (dir, path)
    }

    const MINIMAL: &str = r#"
[experiment]
name = "t"
method = "msfm"
[data]
kind = "ellipse"
[prior]
kind = "uniform"
low = [-3.0, -2.0]
high = [3.0, 2.0]
[geometry]
neighbours = 31
rank = 1
selector = "nearest_anchor"
[path]
kind = "linear"
[model]
kind = "mlp"
hidden = [64, 64]
activation = "tanh"
[optimizer]
lr = 0.003
[train]
steps = 10
batch_size = 8
val_every = 5
val_size = 4
[sample]
count = 4
steps = 5
method = "rk4"
delta = 1e-6
"#;

    #[test]
    fn the_integrated_score_is_tracked_only_where_a_task_defines_it_and_not_twice() {
        let (_d, ellipse) = write(MINIMAL);
        let err = ExperimentConfig::load(&ellipse, &["train.track_score=true".into()])
            .unwrap_err()
            .to_string();
        assert!(err.contains("train.track_score") && err.contains("\"ellipse\""), "{err}");
        let pusht =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/pusht_msfm.toml");
        let tracked = ExperimentConfig::load(&pusht, &["train.track_score=true".into()]).unwrap();
        assert_eq!((tracked.train.track_score, tracked.train.select), (true, Selection::Velocity));
        let twice = ["train.track_score=true".into(), "train.select=\"integrated_score\"".into()];
        let err = ExperimentConfig::load(&pusht, &twice).unwrap_err().to_string();
        assert!(err.contains("train.track_score") && err.contains("already"), "{err}");
        let err = ExperimentConfig::load(
            &pusht,
            &["train.track_score=true".into(), "train.score_actions=9".into()],
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("train.score_actions") && err.contains('9'), "{err}");
    }

    #[test]
    fn overrides_apply_and_unknown_keys_are_rejected() {
        let (_d, path) = write(MINIMAL);
        let c = ExperimentConfig::load(
            &path,
            &["train.steps=20".into(), "experiment.method=fm".into()],
        )
        .unwrap();
        assert_eq!(c.train.steps, 20);
        assert_eq!(c.experiment.method, Method::Fm);
        let err = ExperimentConfig::load(&path, &["train.bogus=1".into()]).unwrap_err().to_string();
        assert!(err.contains("bogus"), "{err}");
        let err =
            ExperimentConfig::load(&path, &["optimizer.lr=-1".into()]).unwrap_err().to_string();
        assert!(err.contains("optimizer.lr") && err.contains("-1"), "{err}");
        // Names cannot leave `runs/`; a plane needs more neighbours than its rank.
        for name in ["..", "../x", ".hidden", "a/b", "/abs"] {
            let err = ExperimentConfig::load(&path, &[format!("experiment.name=\"{name}\"")])
                .unwrap_err()
                .to_string();
            assert!(err.contains("experiment.name"), "{name}: {err}");
        }
        assert!(ExperimentConfig::load(&path, &["experiment.name=\"v1.2_x-y\"".into()]).is_ok());
        let err = ExperimentConfig::load(&path, &["geometry.neighbours=1".into()])
            .unwrap_err()
            .to_string();
        assert!(err.contains("geometry.neighbours") && err.contains("at least 2"), "{err}");
    }

    #[test]
    fn unet_sections_start_from_the_preset_and_name_bad_keys() {
        let (_d, path) = write(MINIMAL);
        let model =
            |m: &str| ExperimentConfig::load(&path, &[format!("model={m}")]).map(|c| c.model);
        let ModelSection::Unet(square) =
            model(r#"{kind = "unet", preset = "square", channels = 2, horizon = 1, widths = [8], groups = 4}"#).unwrap()
        else {
            panic!("a U-Net section");
        };
        let unet = square.unet_config(2, 118).unwrap();
        assert_eq!(
            (unet.widths.clone(), unet.kernel, unet.time_dim, unet.cond_embed),
            (vec![8], 3, 78, Some(74))
        );
        assert_eq!(square.unet_config(2, 0).unwrap().cond_embed, None);
        let err = model(r#"{kind = "unet", preset = "pusht"}"#).unwrap_err().to_string();
        assert!(err.contains("model.horizon") && err.contains("state dimension 2"), "{err}");
        let err = model(r#"{kind = "unet", channels = 2, horizon = 1}"#).unwrap_err().to_string();
        assert!(err.contains("model.widths"), "{err}");
        let err =
            model(r#"{kind = "unet", preset = "pusht", channels = 2, horizon = 1, widths = [12]}"#)
                .unwrap_err()
                .to_string();
        assert!(err.contains("model.widths") && err.contains("[12]"), "{err}");
        let err =
            model(r#"{kind = "unet", preset = "pusht", channels = 2, horizon = 1, widths = [16], bogus = 1}"#).unwrap_err().to_string();
        assert!(err.contains("bogus"), "{err}");
    }

    #[test]
    fn expanded_unet_sections_name_every_field_and_build_the_same_network() {
        let (_d, path) = write(MINIMAL);
        for m in [
            r#"{kind = "unet", preset = "square", channels = 2, horizon = 1, widths = [8], groups = 4}"#,
            r#"{kind = "unet", preset = "pusht", channels = 2, horizon = 1, widths = [16]}"#,
            r#"{kind = "unet", preset = "pusht", channels = 2, horizon = 1, widths = [16], cond_embed = 0}"#,
        ] {
            let mut c = ExperimentConfig::load(&path, &[format!("model={m}")]).unwrap();
            let ModelSection::Unet(original) = c.model.clone() else { panic!("a U-Net section") };
            c.model = c.model.expanded(2, 0).unwrap();
            let ModelSection::Unet(expanded) = &c.model else { panic!("still a U-Net") };
            assert_eq!(expanded.preset, None);
            let as_table =
                |u: &UnetSection| toml::Table::try_from(u.unet_config(2, 0).unwrap()).unwrap();
            assert_eq!(as_table(expanded), as_table(&original), "{m}");
            let (_d2, again) = write(&c.to_toml().unwrap());
            assert_eq!(ExperimentConfig::load(&again, &[]).unwrap(), c, "{m}");
        }
    }

    #[test]
    fn resolved_config_round_trips() {
        let (_d, path) = write(MINIMAL);
        let c = ExperimentConfig::load(&path, &[]).unwrap();
        let (_d2, again) = write(&c.to_toml().unwrap());
        assert_eq!(ExperimentConfig::load(&again, &[]).unwrap(), c);
    }

    #[test]
    fn each_section_variant_takes_only_its_own_keys() {
        let (_d, path) = write(MINIMAL);
        let load = |set: &str| ExperimentConfig::load(&path, &[set.to_string()]);
        // The geometry kind defaults to affine proxies; the selector is the geometry crate's.
        let c = load("train.steps=10").unwrap();
        assert!(
            matches!(&c.geometry, GeometrySection::AffineProxies(p) if p.selector == Selector::NearestAnchor)
        );
        assert_eq!(c.sample.method, StepRule::Rk4);
        for (set, needle) in [
            ("data.horizon=8", "horizon"),
            ("data.kind=\"bogus\"", "bogus"),
            ("geometry={kind = \"rotation_blocks\", neighbours = 3}", "neighbours"),
            (
                "model={kind = \"mlp\", hidden = [8], activation = \"tanh\", preset = \"pusht\"}",
                "preset",
            ),
            (
                "model={kind = \"unet\", preset = \"pusht\", channels = 2, horizon = 1, widths = [16], cond_dim = 3}",
                "model.cond_dim",
            ),
            ("prior={kind = \"gaussian\", low = [0.0, 0.0]}", "low"),
            ("model.activation=\"relu\"", "relu"),
            ("path.kind=\"so3_tubular\"", "path.kind"),
        ] {
            let err = load(set).unwrap_err().to_string();
            assert!(err.contains(needle), "{set}: {err}");
        }
    }

    #[test]
    fn resolved_configs_of_older_runs_still_load() {
        // What the writer before the per-kind sections saved for the MINIMAL run.
        let legacy = MINIMAL
            .replace("kind = \"ellipse\"", "kind = \"ellipse\"\nhorizon = 8\nsplit = \"file\"\nsplit_file = \"pusht/split_episodes.json\"\nval_episodes = 0\nobs_keys = [[\"object\", 14]]\ntrain_mask = \"train\"")
            .replace("high = [3.0, 2.0]", "high = [3.0, 2.0]\nstd = 1.0");
        let (_d, path) = write(&legacy);
        let err = ExperimentConfig::load(&path, &[]).unwrap_err().to_string();
        assert!(err.contains("horizon"), "{err}");
        let (_d2, current) = write(MINIMAL);
        assert_eq!(
            ExperimentConfig::load_resolved(&path).unwrap(),
            ExperimentConfig::load(&current, &[]).unwrap()
        );
        // Anything else still fails with the first error.
        let (_d3, broken) = write(&legacy.replace("lr = 0.003", "lr = -1.0"));
        assert!(
            ExperimentConfig::load_resolved(&broken).unwrap_err().to_string().contains("horizon")
        );
    }
}
