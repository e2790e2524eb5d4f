//! The experiment configuration's schema: every section and key, with its defaults. Reading a
//! file, `--set` overrides and validation are `crate::resolve`'s, which sits above the tasks;
//! the resolved config is saved into the run directory.
//!
//! Sections that choose between alternatives are tagged by their `kind` key, each variant holding
//! only its own keys; the enums of the lower crates (`Method`, `StepRule`, `TrainingPath`,
//! `Selector`, `Activation`) are the values, and the U-Net section overrides
//! `TemporalUnetConfig`'s own fields by name.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

pub use msfm_data::EllipseConfig;
pub use msfm_flow::{Method, StepRule, TrainingPath};
pub use msfm_geometry::Selector;
pub use msfm_nn::Activation;

use crate::error::TrainError;

mod data;
mod model;
mod rules;

pub use data::{
    CANONICAL_ROTATION_WEIGHT, Layout, LerobotSection, PushtSection, SplitKind, SquareSection,
};
pub use model::{MlpSection, ModelSection, UnetPreset, UnetSection};
pub(crate) use rules::{DRAWS_LIMIT, at_most, invalid, nonneg, nonzero, positive};
pub use rules::{SHAPE_LIMIT, STEPS_LIMIT};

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
    /// A local LeRobot dataset: horizons of its action column conditioned on its state column.
    Lerobot(LerobotSection),
    /// robomimic Square (PH, low-dim; Appendix H): 64-token absolute-goal horizons on
    /// `(R³ × SO(3) × R)^64`, conditioned on two successive 59-dim observations.
    Square(SquareSection),
}

impl DataSection {
    /// The task's name, as `data.kind` spells it.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Ellipse(_) => "ellipse",
            Self::Pusht(_) => "pusht",
            Self::Lerobot(_) => "lerobot",
            Self::Square(_) => "square",
        }
    }

    /// The section with `root` as its data root (none: the default).
    pub fn with_root(&self, root: Option<PathBuf>) -> Self {
        match self {
            Self::Ellipse(_) => self.clone(),
            Self::Pusht(p) => Self::Pusht(PushtSection { root, ..p.clone() }),
            Self::Lerobot(l) => Self::Lerobot(LerobotSection { root, ..l.clone() }),
            Self::Square(q) => Self::Square(SquareSection { root, ..q.clone() }),
        }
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

impl ExperimentConfig {
    /// The config as TOML; a value TOML cannot hold is an error, never an empty file.
    pub fn to_toml(&self) -> Result<String, TrainError> {
        toml::to_string_pretty(self).map_err(|e| TrainError::Config {
            key: "experiment".into(),
            value: self.experiment.name.clone(),
            reason: format!("the config cannot be written as TOML: {e}"),
        })
    }
}

fn default_schedule() -> ScheduleSection {
    ScheduleSection { alpha0: 0.0, beta: 1.0 }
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
        let pusht = msfm_testkit::config("pusht_msfm.toml");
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
