//! The `[data]` sections of the datasets that read files, Push-T and Square: their keys and
//! defaults. What each key means for loading, validation and deployment is its task's
//! (`crate::task`), which implements `TaskSection` for it.

use std::path::PathBuf;

use msfm_data::robomimic;
use serde::{Deserialize, Serialize};

/// How the episodes of the replay are split.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum SplitKind {
    /// The episode lists in `data.split_file`.
    File,
    /// A seeded random split with `data.val_episodes` and `data.test_episodes`.
    Random,
}

/// `[data] kind = "pusht"`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PushtSection {
    /// Where datasets live (default `../shared/data` when it exists, else `data/`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub root: Option<PathBuf>,
    /// Actions per horizon.
    #[serde(default = "default_actions")]
    pub horizon: usize,
    /// How episodes are split.
    #[serde(default = "default_split")]
    pub split: SplitKind,
    /// The split file, relative to the data root unless absolute.
    #[serde(default = "default_split_file")]
    pub split_file: PathBuf,
    /// Random split: validation episodes.
    #[serde(default)]
    pub val_episodes: usize,
    /// Random split: test episodes.
    #[serde(default)]
    pub test_episodes: usize,
    /// Random split: its seed.
    #[serde(default)]
    pub split_seed: u64,
}

fn default_actions() -> usize {
    8
}
fn default_split() -> SplitKind {
    SplitKind::File
}
fn default_split_file() -> PathBuf {
    "pusht/split_episodes.json".into()
}

/// How the state and action columns of a LeRobot dataset are read.
#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// The state conditions the policy as recorded, and plans decode to actions as they are.
    #[default]
    State,
    /// Push-T's: a `[agent x, agent y, block x, block y, θ_b]` state conditions as
    /// `(p_a, p_b, cos θ_b, sin θ_b)`, and plans decode to pusher targets clipped to the
    /// 512-pixel workspace, exactly as `kind = "pusht"` reads the zarr replay.
    Pusht,
}

/// `[data] kind = "lerobot"`: a local LeRobot dataset (format v3.0), one float32 state column
/// and one float32 action column.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LerobotSection {
    /// Where datasets live (default `../shared/data` when it exists, else `data/`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub root: Option<PathBuf>,
    /// The dataset directory (holding `meta/info.json`), relative to the data root unless
    /// absolute.
    pub path: PathBuf,
    /// The state column.
    #[serde(default = "default_state_column")]
    pub state: String,
    /// The action column.
    #[serde(default = "default_action_column")]
    pub action: String,
    /// How the columns are read.
    #[serde(default)]
    pub layout: Layout,
    /// Values of the state column (its `meta/info.json` shape); `layout = "pusht"` implies 5.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state_width: Option<usize>,
    /// Values of the action column; `layout = "pusht"` implies 2.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_width: Option<usize>,
    /// Actions per horizon.
    #[serde(default = "default_actions")]
    pub horizon: usize,
    /// How episodes are split.
    #[serde(default = "default_lerobot_split")]
    pub split: SplitKind,
    /// `split = "file"`: the split file, relative to the data root unless absolute.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub split_file: Option<PathBuf>,
    /// Random split: validation episodes.
    #[serde(default)]
    pub val_episodes: usize,
    /// Random split: test episodes.
    #[serde(default)]
    pub test_episodes: usize,
    /// Random split: its seed.
    #[serde(default)]
    pub split_seed: u64,
}

fn default_state_column() -> String {
    msfm_data::lerobot::DEFAULT_STATE.into()
}
fn default_action_column() -> String {
    msfm_data::lerobot::DEFAULT_ACTION.into()
}
fn default_lerobot_split() -> SplitKind {
    SplitKind::Random
}

/// `[data] kind = "square"`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SquareSection {
    /// Where datasets live (default `../shared/data` when it exists, else `data/`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub root: Option<PathBuf>,
    /// The HDF5 file, relative to the data root unless absolute.
    #[serde(default = "default_path")]
    pub path: PathBuf,
    /// Tokens per horizon.
    #[serde(default = "default_tokens")]
    pub horizon: usize,
    /// The observation keys and widths, concatenated in this order.
    #[serde(default = "robomimic::square_obs_keys")]
    pub obs_keys: Vec<(String, usize)>,
    /// The translation scale `σ_p` in metres (absent: the training-data rule,
    /// `msfm_data::robomimic::sigma_p_rule`; the paper's value is 0.106773).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma_p: Option<f64>,
    /// The filter key under `mask/` of the training demos.
    #[serde(default = "default_train_mask")]
    pub train_mask: String,
    /// The filter key of the validation demos.
    #[serde(default = "default_val_mask")]
    pub val_mask: String,
    /// The loss weight of each rotation-matrix entry against 1 for the position and gripper
    /// entries: the paper's canonical ½ unless set (an ablation key, not a tuning knob).
    #[serde(
        default = "default_rotation_weight",
        skip_serializing_if = "is_canonical_rotation_weight"
    )]
    pub rotation_weight: f64,
}

fn default_path() -> PathBuf {
    "robomimic/square_ph_low_dim.hdf5".into()
}
fn default_tokens() -> usize {
    8
}
fn default_train_mask() -> String {
    "train".into()
}
fn default_val_mask() -> String {
    "valid".into()
}
fn default_rotation_weight() -> f64 {
    CANONICAL_ROTATION_WEIGHT
}
// Kept out of the resolved config at its default, so runs from before the key resume unchanged.
fn is_canonical_rotation_weight(weight: &f64) -> bool {
    *weight == CANONICAL_ROTATION_WEIGHT
}

/// The canonical factor on rotation-matrix errors (Appendix H): `½‖ΔM‖²_F` is the squared
/// geodesic distance to first order.
pub const CANONICAL_ROTATION_WEIGHT: f64 = 0.5;
