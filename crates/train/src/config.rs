//! Experiment configuration: TOML with every key known, every value validated, and `--set`
//! overrides applied before validation. The resolved config is saved into the run directory.

use std::path::Path;

use serde::{Deserialize, Serialize};

use msfm_nn::{Activation, NnError, TemporalUnetConfig};

use crate::error::TrainError;

/// FM or MSFM.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Plain flow matching: regress `w_θ` on `u_t`, integrate `w_θ` in `t`.
    Fm,
    /// Manifold-stable flow matching: regress `P(w_θ − u_t)`, integrate `Pw_θ − αr` in log time.
    Msfm,
}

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

/// Which dataset.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum DataKind {
    /// The synthetic ellipse arc of Appendix E.
    Ellipse,
    /// The Push-T replay demonstrations (Appendix G): 8-step pusher-target horizons
    /// conditioned on the pusher and block state.
    Pusht,
    /// robomimic Square (PH, low-dim; Appendix H): 64-token absolute-goal horizons on
    /// `(R³ × SO(3) × R)^64`, conditioned on two successive 59-dim observations.
    Square,
}

/// How the episodes of a demonstration dataset are split.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum SplitKind {
    /// The episode lists in `data.split_file`.
    File,
    /// A seeded random split with `data.val_episodes` and `data.test_episodes`.
    Random,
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

/// `[data]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DataSection {
    /// Dataset kind.
    pub kind: DataKind,
    /// Ellipse: number of points.
    #[serde(default = "default_count")]
    pub count: usize,
    /// Ellipse: first angle (included).
    #[serde(default = "default_phi_start")]
    pub phi_start: f64,
    /// Ellipse: last angle (excluded).
    #[serde(default = "default_phi_end")]
    pub phi_end: f64,
    /// Where datasets live (default `../shared/data` when it exists, else `data/`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub root: Option<std::path::PathBuf>,
    /// Push-T: actions per horizon.
    #[serde(default = "default_horizon")]
    pub horizon: usize,
    /// Push-T: how episodes are split.
    #[serde(default = "default_split")]
    pub split: SplitKind,
    /// Push-T: the split file, relative to the data root unless absolute.
    #[serde(default = "default_split_file")]
    pub split_file: std::path::PathBuf,
    /// Push-T, random split: validation episodes.
    #[serde(default)]
    pub val_episodes: usize,
    /// Push-T, random split: test episodes.
    #[serde(default)]
    pub test_episodes: usize,
    /// Push-T, random split: its seed.
    #[serde(default)]
    pub split_seed: u64,
    /// Square: the HDF5 file, relative to the data root unless absolute.
    #[serde(default = "default_square_path")]
    pub path: std::path::PathBuf,
    /// Square: the observation keys and widths, concatenated in this order.
    #[serde(default = "default_obs_keys")]
    pub obs_keys: Vec<(String, usize)>,
    /// Square: the translation scale `σ_p` in metres (absent: the training-data rule,
    /// `msfm_data::robomimic::sigma_p_rule`; the paper's value is 0.106773).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma_p: Option<f64>,
    /// Square: the filter key under `mask/` of the training demos.
    #[serde(default = "default_train_mask")]
    pub train_mask: String,
    /// Square: the filter key of the validation demos.
    #[serde(default = "default_val_mask")]
    pub val_mask: String,
}

fn default_square_path() -> std::path::PathBuf {
    "robomimic/square_ph_low_dim.hdf5".into()
}
fn default_obs_keys() -> Vec<(String, usize)> {
    msfm_data::robomimic::square_obs_keys()
}
fn default_train_mask() -> String {
    "train".into()
}
fn default_val_mask() -> String {
    "valid".into()
}

fn default_horizon() -> usize {
    8
}
fn default_split() -> SplitKind {
    SplitKind::File
}
fn default_split_file() -> std::path::PathBuf {
    "pusht/split_episodes.json".into()
}

impl DataSection {
    /// The data root: `root` if set, else `../shared/data` when it exists, else `data/`.
    pub fn data_root(&self) -> std::path::PathBuf {
        self.root.clone().unwrap_or_else(msfm_data::default_root)
    }

    /// `path` under the data root (unless absolute).
    pub fn resolve(&self, path: &Path) -> std::path::PathBuf {
        if path.is_absolute() { path.to_path_buf() } else { self.data_root().join(path) }
    }

    /// State dimension `n` of the dataset.
    pub fn state_dim(&self) -> usize {
        match self.kind {
            DataKind::Ellipse => 2,
            DataKind::Pusht => self.horizon * msfm_data::pusht::ACTION_DIM,
            DataKind::Square => self.horizon * msfm_data::robomimic::TOKEN_DIM,
        }
    }

    /// Condition dimension of the dataset (0: unconditioned).
    pub fn cond_dim(&self) -> usize {
        match self.kind {
            DataKind::Ellipse => 0,
            DataKind::Pusht => msfm_data::pusht::COND_DIM,
            DataKind::Square => 2 * self.obs_keys.iter().map(|(_, w)| w).sum::<usize>(),
        }
    }
}

fn default_count() -> usize {
    800
}
fn default_phi_start() -> f64 {
    -0.75 * std::f64::consts::PI
}
fn default_phi_end() -> f64 {
    0.5 * std::f64::consts::PI
}

/// Source distribution kind.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum PriorKind {
    /// Uniform on the box `[low, high]`.
    Uniform,
    /// `N(0, std² I)`.
    Gaussian,
}

/// `[prior]`: the source distribution `p₀`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PriorSection {
    /// Kind.
    pub kind: PriorKind,
    /// Uniform: lower corner.
    #[serde(default)]
    pub low: Vec<f64>,
    /// Uniform: upper corner.
    #[serde(default)]
    pub high: Vec<f64>,
    /// Gaussian: standard deviation.
    #[serde(default = "one")]
    pub std: f64,
}

fn one() -> f64 {
    1.0
}

/// Proxy selector.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum SelectorKind {
    /// Nearest anchor.
    NearestAnchor,
    /// Minimum normal residual.
    MinResidual,
    /// Joint condition/action distance.
    Joint,
}

/// Which geometry the field and the losses use.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum GeometryKind {
    /// The unknown manifold: local affine proxies fitted to the training targets (Algorithm 1).
    AffineProxies,
    /// The known manifold of token sequences: each token's 3×3 block lies on SO(3), the rest
    /// is unconstrained (Square).
    RotationBlocks,
}

fn affine_proxies() -> GeometryKind {
    GeometryKind::AffineProxies
}

/// `[geometry]`: the local affine proxy atlas (Algorithm 1) or the known SO(3) blocks.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GeometrySection {
    /// Which geometry.
    #[serde(default = "affine_proxies")]
    pub kind: GeometryKind,
    /// Proxies: neighbours per anchor.
    #[serde(default)]
    pub neighbours: usize,
    /// Fixed tangent dimension (set this or `energy`).
    #[serde(default)]
    pub rank: Option<usize>,
    /// Share of squared singular-value energy to keep (set this or `rank`).
    #[serde(default)]
    pub energy: Option<f64>,
    /// Proxies: the active-proxy selector.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selector: Option<SelectorKind>,
    /// Weight of the action term in the joint distance.
    #[serde(default = "one")]
    pub action_weight: f64,
}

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

/// Training path kind.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum PathKind {
    /// `x_t = (1 − t)x₀ + t x₁`.
    Linear,
    /// The affine-compatible path of the target's own proxy.
    AffineProxy,
    /// The SO(3) tubular path of Appendix A on every rotation block, linear elsewhere.
    So3Tubular,
}

/// `[path]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PathSection {
    /// Kind.
    pub kind: PathKind,
}

/// Network kind.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum ModelKind {
    /// A multilayer perceptron on `[x, t]`.
    Mlp,
    /// The temporal conditional U-Net (shared docs/unet.md).
    Unet,
}

/// Hidden activation.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum ActivationKind {
    /// tanh.
    Tanh,
    /// SiLU.
    Silu,
    /// Mish.
    Mish,
    /// ELU.
    Elu,
}

impl ActivationKind {
    /// The network crate's activation.
    pub fn activation(self) -> Activation {
        match self {
            Self::Tanh => Activation::Tanh,
            Self::Silu => Activation::Silu,
            Self::Mish => Activation::Mish,
            Self::Elu => Activation::Elu,
        }
    }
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

/// `[model]`. The MLP reads `hidden` and `activation`; the U-Net starts from `preset` (or from
/// nothing, then every field is required) and any field given here overrides it.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// Kind.
    pub kind: ModelKind,
    /// MLP: hidden widths.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub hidden: Vec<usize>,
    /// Activation (MLP: required; U-Net: overrides the preset).
    pub activation: Option<ActivationKind>,
    /// U-Net: the preset to start from.
    pub preset: Option<UnetPreset>,
    /// U-Net: channels per sequence step (the state is `horizon × channels`).
    pub channels: Option<usize>,
    /// U-Net: sequence length.
    pub horizon: Option<usize>,
    /// U-Net: channel width per level.
    pub widths: Option<Vec<usize>>,
    /// U-Net: kernel size.
    pub kernel: Option<usize>,
    /// U-Net: GroupNorm groups.
    pub groups: Option<usize>,
    /// U-Net: residual blocks per level.
    pub blocks_per_level: Option<usize>,
    /// U-Net: bottleneck residual blocks.
    pub mid_blocks: Option<usize>,
    /// U-Net: time-embedding width `d`.
    pub time_dim: Option<usize>,
    /// U-Net: time-MLP hidden width.
    pub time_hidden: Option<usize>,
    /// U-Net: the embedding sees `time_scale · t`.
    pub time_scale: Option<f64>,
    /// U-Net: condition-encoder output width (0 = raw condition into FiLM).
    pub cond_embed: Option<usize>,
    /// U-Net: zero-fed extra FiLM inputs (5 reproduces the paper's counts).
    pub film_extra_dims: Option<usize>,
}

impl ModelSection {
    /// The U-Net this section describes for a `state_dim`-dimensional state and a
    /// `cond_dim`-dimensional raw condition; errors name the `model.*` key.
    pub fn unet_config(&self, state_dim: usize, cond_dim: usize) -> Result<TemporalUnetConfig, TrainError> {
        let missing = |key: &str| invalid(&format!("model.{key}"), "(absent)", "required without model.preset");
        let mut config = match self.preset {
            Some(UnetPreset::Pusht) => TemporalUnetConfig::pusht(),
            Some(UnetPreset::Square) => TemporalUnetConfig::square(),
            None => {
                let channels = self.channels.ok_or_else(|| missing("channels"))?;
                TemporalUnetConfig::new(
                    channels,
                    channels,
                    self.horizon.ok_or_else(|| missing("horizon"))?,
                    self.widths.clone().ok_or_else(|| missing("widths"))?,
                    self.kernel.ok_or_else(|| missing("kernel"))?,
                    self.groups.ok_or_else(|| missing("groups"))?,
                    self.activation.ok_or_else(|| missing("activation"))?.activation(),
                    self.blocks_per_level.ok_or_else(|| missing("blocks_per_level"))?,
                    self.mid_blocks.ok_or_else(|| missing("mid_blocks"))?,
                    self.time_dim.ok_or_else(|| missing("time_dim"))?,
                    self.time_hidden.ok_or_else(|| missing("time_hidden"))?,
                    cond_dim,
                )
            }
        };
        if let Some(c) = self.channels {
            config.input_channels = c;
            config.output_channels = c;
        }
        macro_rules! set {
            ($($field:ident),*) => { $(if let Some(v) = self.$field.clone() { config.$field = v; })* };
        }
        set!(horizon, widths, kernel, groups, blocks_per_level, mid_blocks, time_dim, time_hidden, time_scale, film_extra_dims);
        if let Some(a) = self.activation {
            config.activation = a.activation();
        }
        if let Some(e) = self.cond_embed {
            config.cond_embed = (e > 0).then_some(e);
        }
        config.cond_dim = cond_dim;
        if config.cond_dim == 0 {
            config.cond_embed = None;
        }
        if config.input_channels * config.horizon != state_dim {
            return Err(invalid(
                "model.horizon",
                config.horizon,
                &format!("horizon × channels = {} × {} must equal the state dimension {state_dim}", config.horizon, config.input_channels),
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
            other => TrainError::Config { key: "model".into(), value: String::new(), reason: other.to_string() },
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
    /// Square: the integrated validation score of sampled plans (Appendix H): the first
    /// `score_actions` tokens of plans for `score_examples` validation examples ×
    /// `score_draws` draws, scored by (squared position error in σ_p units + squared geodesic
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

/// ODE step rule.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum SolverMethod {
    /// Euler.
    Euler,
    /// Midpoint.
    Midpoint,
    /// RK4.
    Rk4,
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
    pub method: SolverMethod,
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

fn invalid(key: &str, value: impl ToString, reason: &str) -> TrainError {
    TrainError::Config { key: key.to_string(), value: value.to_string(), reason: reason.to_string() }
}

impl ExperimentConfig {
    /// Reads `path`, applies `overrides` (`key.path=value`, the value in TOML syntax or a bare
    /// string) and validates the result.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self, TrainError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| TrainError::Io { path: path.to_path_buf(), message: e.to_string() })?;
        let mut table: toml::Table = toml::from_str(&text)
            .map_err(|e| TrainError::Parse { path: path.to_path_buf(), message: e.to_string() })?;
        for item in overrides {
            apply_override(&mut table, item)?;
        }
        let config: Self = table
            .try_into()
            .map_err(|e: toml::de::Error| TrainError::Parse { path: path.to_path_buf(), message: e.to_string() })?;
        config.validate()?;
        Ok(config)
    }

    /// The config as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_default()
    }

    /// Checks every value; the error names the key, the value and the rule.
    pub fn validate(&self) -> Result<(), TrainError> {
        let positive = |key: &str, v: f64| {
            if v > 0.0 && v.is_finite() { Ok(()) } else { Err(invalid(key, v, "must be positive and finite")) }
        };
        let nonneg = |key: &str, v: f64| {
            if v >= 0.0 && v.is_finite() { Ok(()) } else { Err(invalid(key, v, "must be >= 0 and finite")) }
        };
        let nonzero = |key: &str, v: usize| if v > 0 { Ok(()) } else { Err(invalid(key, v, "must be at least 1")) };
        if self.experiment.name.is_empty()
            || !self.experiment.name.chars().all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c))
        {
            return Err(invalid("experiment.name", &self.experiment.name, "use letters, digits, '_', '-' or '.'"));
        }
        let dim = self.data.state_dim();
        match self.prior.kind {
            PriorKind::Uniform => {
                if self.prior.low.len() != dim {
                    return Err(invalid("prior.low", format!("{:?}", self.prior.low), "needs one value per state dimension"));
                }
                if self.prior.high.len() != dim {
                    return Err(invalid("prior.high", format!("{:?}", self.prior.high), "needs one value per state dimension"));
                }
                for (l, h) in self.prior.low.iter().zip(&self.prior.high) {
                    if !(h > l) || !l.is_finite() || !h.is_finite() {
                        return Err(invalid("prior.high", format!("{:?}", self.prior.high), "must exceed prior.low in every coordinate"));
                    }
                }
            }
            PriorKind::Gaussian => positive("prior.std", self.prior.std)?,
        }
        match self.data.kind {
            DataKind::Ellipse => {
                if self.geometry.neighbours >= self.data.count {
                    return Err(invalid("geometry.neighbours", self.geometry.neighbours, "must be smaller than the number of data points"));
                }
            }
            DataKind::Pusht => {
                nonzero("data.horizon", self.data.horizon)?;
                if self.data.split == SplitKind::Random {
                    nonzero("data.val_episodes", self.data.val_episodes)?;
                    nonzero("data.test_episodes", self.data.test_episodes)?;
                }
            }
            DataKind::Square => {
                nonzero("data.horizon", self.data.horizon)?;
                if let Some(sigma) = self.data.sigma_p {
                    positive("data.sigma_p", sigma)?;
                }
                if self.data.obs_keys.is_empty() || self.data.obs_keys.iter().any(|(k, w)| k.is_empty() || *w == 0) {
                    return Err(invalid("data.obs_keys", format!("{:?}", self.data.obs_keys), "needs at least one [name, width] pair, widths >= 1"));
                }
                if self.sample.split == Split::Test {
                    return Err(invalid("sample.split", "test", "square_ph has no test partition (train/valid masks only); use \"val\""));
                }
            }
        }
        let rotations = self.geometry.kind == GeometryKind::RotationBlocks;
        if rotations != (self.data.kind == DataKind::Square) {
            return Err(invalid(
                "geometry.kind",
                if rotations { "rotation_blocks" } else { "affine_proxies" },
                "rotation_blocks is the known manifold of data.kind = \"square\"; other data use affine_proxies",
            ));
        }
        if (self.path.kind == PathKind::So3Tubular) != rotations && self.path.kind != PathKind::Linear {
            return Err(invalid("path.kind", format!("{:?}", self.path.kind), "so3_tubular needs rotation_blocks and affine_proxy needs affine_proxies"));
        }
        if self.path.kind == PathKind::AffineProxy && rotations {
            return Err(invalid("path.kind", "affine_proxy", "needs geometry.kind = affine_proxies"));
        }
        if self.train.select == Selection::IntegratedScore {
            if self.data.kind != DataKind::Square {
                return Err(invalid("train.select", "integrated_score", "scores decoded SO(3) tokens; it needs data.kind = \"square\""));
            }
            nonzero("train.score_examples", self.train.score_examples)?;
            nonzero("train.score_draws", self.train.score_draws)?;
            nonzero("train.score_actions", self.train.score_actions)?;
            if self.train.score_actions > self.data.horizon {
                return Err(invalid("train.score_actions", self.train.score_actions, "must not exceed data.horizon"));
            }
        }
        if !rotations {
            self.validate_proxies(dim)?;
        }
        nonneg("schedule.alpha0", self.schedule.alpha0)?;
        positive("schedule.beta", self.schedule.beta)?;
        match self.model.kind {
            ModelKind::Mlp => {
                if self.model.hidden.is_empty() || self.model.hidden.contains(&0) {
                    return Err(invalid("model.hidden", format!("{:?}", self.model.hidden), "needs at least one layer, all widths >= 1"));
                }
                if self.model.activation.is_none() {
                    return Err(invalid("model.activation", "(absent)", "the MLP needs an activation"));
                }
            }
            ModelKind::Unet => {
                self.model.unet_config(dim, self.data.cond_dim())?;
            }
        }
        positive("optimizer.lr", self.optimizer.lr)?;
        for (key, v) in [("optimizer.beta1", self.optimizer.beta1), ("optimizer.beta2", self.optimizer.beta2)] {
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
            return Err(invalid("train.warmup_steps", t.warmup_steps, "must be smaller than train.steps"));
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
        let delta_ok = match self.experiment.method {
            Method::Msfm => s.delta > 0.0 && s.delta < 1.0,
            Method::Fm => (0.0..1.0).contains(&s.delta),
        };
        if !delta_ok {
            return Err(invalid("sample.delta", s.delta, "must be in (0, 1) for msfm and [0, 1) for fm"));
        }
        Ok(())
    }

    fn validate_proxies(&self, dim: usize) -> Result<(), TrainError> {
        let positive = |key: &str, v: f64| {
            if v > 0.0 && v.is_finite() { Ok(()) } else { Err(invalid(key, v, "must be positive and finite")) }
        };
        if self.geometry.neighbours == 0 {
            return Err(invalid("geometry.neighbours", 0, "must be at least 1"));
        }
        match (self.geometry.rank, self.geometry.energy) {
            (Some(r), None) => {
                if r == 0 || r > dim {
                    return Err(invalid("geometry.rank", r, "must be between 1 and the state dimension"));
                }
            }
            (None, Some(e)) => {
                if !(e > 0.0 && e <= 1.0) {
                    return Err(invalid("geometry.energy", e, "must be in (0, 1]"));
                }
            }
            _ => return Err(invalid("geometry.rank", format!("{:?}", self.geometry.rank), "set exactly one of geometry.rank and geometry.energy")),
        }
        positive("geometry.action_weight", self.geometry.action_weight)?;
        match self.geometry.selector {
            None => Err(invalid("geometry.selector", "(absent)", "affine proxies need a selector")),
            Some(SelectorKind::Joint) if self.data.cond_dim() == 0 => {
                Err(invalid("geometry.selector", "joint", "needs a conditioned dataset; the ellipse has no condition"))
            }
            Some(_) => Ok(()),
        }
    }
}

/// Sets `a.b.c = value` in a TOML table, creating tables on the way.
fn apply_override(table: &mut toml::Table, item: &str) -> Result<(), TrainError> {
    let (key, raw) = item
        .split_once('=')
        .ok_or_else(|| invalid("--set", item, "expected key.path=value"))?;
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
        let entry = node.entry(part.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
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
    fn overrides_apply_and_unknown_keys_are_rejected() {
        let (_d, path) = write(MINIMAL);
        let c = ExperimentConfig::load(&path, &["train.steps=20".into(), "experiment.method=fm".into()]).unwrap();
        assert_eq!(c.train.steps, 20);
        assert_eq!(c.experiment.method, Method::Fm);
        let err = ExperimentConfig::load(&path, &["train.bogus=1".into()]).unwrap_err().to_string();
        assert!(err.contains("bogus"), "{err}");
        let err = ExperimentConfig::load(&path, &["optimizer.lr=-1".into()]).unwrap_err().to_string();
        assert!(err.contains("optimizer.lr") && err.contains("-1"), "{err}");
    }

    #[test]
    fn unet_sections_start_from_the_preset_and_name_bad_keys() {
        let (_d, path) = write(MINIMAL);
        let model = |m: &str| ExperimentConfig::load(&path, &[format!("model={m}")]).map(|c| c.model);
        let square = model(r#"{kind = "unet", preset = "square", channels = 2, horizon = 1, widths = [8], groups = 4}"#).unwrap();
        let unet = square.unet_config(2, 118).unwrap();
        assert_eq!((unet.widths.clone(), unet.kernel, unet.time_dim, unet.cond_embed), (vec![8], 3, 78, Some(74)));
        assert_eq!(square.unet_config(2, 0).unwrap().cond_embed, None);
        let err = model(r#"{kind = "unet", preset = "pusht"}"#).unwrap_err().to_string();
        assert!(err.contains("model.horizon") && err.contains("state dimension 2"), "{err}");
        let err = model(r#"{kind = "unet", channels = 2, horizon = 1}"#).unwrap_err().to_string();
        assert!(err.contains("model.widths"), "{err}");
        let err = model(r#"{kind = "unet", preset = "pusht", channels = 2, horizon = 1, widths = [12]}"#).unwrap_err().to_string();
        assert!(err.contains("model.widths") && err.contains("[12]"), "{err}");
        let err = model(r#"{kind = "unet", preset = "pusht", channels = 2, horizon = 1, widths = [16], bogus = 1}"#).unwrap_err().to_string();
        assert!(err.contains("bogus"), "{err}");
    }

    #[test]
    fn resolved_config_round_trips() {
        let (_d, path) = write(MINIMAL);
        let c = ExperimentConfig::load(&path, &[]).unwrap();
        let (_d2, again) = write(&c.to_toml());
        assert_eq!(ExperimentConfig::load(&again, &[]).unwrap(), c);
    }
}
