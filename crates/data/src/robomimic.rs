//! robomimic low-dim HDF5 files (`square_ph_low_dim.hdf5`): demonstrations in numeric order,
//! the observation built from an explicit key list, the train/valid masks, and the absolute
//! OSC_POSE goals reconstructed from the scaled delta commands (shared docs/robomimic_square.md
//! §2.6) with the token encoding of the paper's Square experiment (§5).

use std::collections::BTreeMap;
use std::path::Path;

use hdf5_pure::{AttrValue, File};
use msfm_geometry::so3::{
    self, Mat3, exp_skew, hat, projx, quaternion_xyzw_to_matrix, rotation_vector,
};
use nalgebra::Vector3;

use crate::error::DataError;

/// The 11 low-dim observation keys of Square with their widths, in the file's (h5py) order.
pub const SQUARE_OBS_KEYS: [(&str, usize); 11] = [
    ("object", 14),
    ("robot0_eef_pos", 3),
    ("robot0_eef_quat", 4),
    ("robot0_eef_vel_ang", 3),
    ("robot0_eef_vel_lin", 3),
    ("robot0_gripper_qpos", 2),
    ("robot0_gripper_qvel", 2),
    ("robot0_joint_pos", 7),
    ("robot0_joint_pos_cos", 7),
    ("robot0_joint_pos_sin", 7),
    ("robot0_joint_vel", 7),
];

/// OSC_POSE action width: position delta, rotation delta, gripper.
pub const ACTION_DIM: usize = 7;
/// Token width: translation (3), rotation (9, row-major), gripper (1).
pub const TOKEN_DIM: usize = 13;

/// `output_max` of the stored controller config: metres for position, radians for rotation.
const POSITION_SCALE: f64 = 0.05;
const ROTATION_SCALE: f64 = 0.5;

/// The fixed rotation from the hand body (whose quaternion the observation carries) to the
/// grip site (the controller's frame): `R_site = R_hand · C`, `C = Rz(−90°)`.
pub fn hand_to_site() -> Mat3 {
    Mat3::new(0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0)
}

/// One demonstration.
#[derive(Clone, Debug, PartialEq)]
pub struct Demo {
    /// Group name, `demo_<n>`.
    pub name: String,
    /// `T × 7` scaled delta commands in `[-1, 1]`.
    pub actions: Vec<f64>,
    /// `T × obs_dim` observations, concatenated in the order of the key list.
    pub observations: Vec<f64>,
    /// `T × 3` grip-site positions (`robot0_eef_pos`).
    pub eef_pos: Vec<f64>,
    /// `T × 4` hand-body quaternions, `(x, y, z, w)` (`robot0_eef_quat`).
    pub eef_quat: Vec<f64>,
}

impl Demo {
    /// Number of actions `T`.
    pub fn len(&self) -> usize {
        self.actions.len() / ACTION_DIM
    }

    /// Whether the demo has no steps.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// The grip-site pose `(p, R_site = R_hand · C)` at step `t`.
    pub fn site_pose(&self, t: usize) -> (Vector3<f64>, Mat3) {
        let q: [f64; 4] = self.eef_quat[4 * t..4 * t + 4].try_into().expect("4 values");
        let anchor = site_anchor(&self.eef_pos[3 * t..3 * t + 3], q);
        (anchor.position, anchor.rotation)
    }
}

/// An absolute OSC_POSE goal: grip-site position and orientation in the world frame, gripper.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Goal {
    /// Position (m).
    pub position: Vector3<f64>,
    /// Orientation.
    pub rotation: Mat3,
    /// Gripper command (+1 close, −1 open).
    pub gripper: f64,
}

impl Goal {
    /// `[p, rotvec(R), g]`, what the absolute OSC_POSE controller consumes.
    pub fn command(&self) -> [f64; 7] {
        let w = rotation_vector(&self.rotation);
        [self.position.x, self.position.y, self.position.z, w.x, w.y, w.z, self.gripper]
    }
}

/// The goals the robosuite 1.4.1 OSC_POSE controller set from a demo's delta commands:
/// `p_goal = p_site + 0.05·a[0:3]`, `R_goal = Exp(0.5·a[3:6])·R_site` (a world-frame delta,
/// left-multiplied) unless the rotation delta is exactly zero, when the previous goal stays
/// (at `t = 0`: the current orientation). Commands are clipped to `[-1, 1]` first.
pub fn absolute_goals(demo: &Demo) -> Vec<Goal> {
    let mut previous: Option<Mat3> = None;
    (0..demo.len())
        .map(|t| {
            let a: Vec<f64> = demo.actions[ACTION_DIM * t..ACTION_DIM * (t + 1)]
                .iter()
                .map(|v| v.clamp(-1.0, 1.0))
                .collect();
            let (p_site, r_site) = demo.site_pose(t);
            let position = p_site + Vector3::new(a[0], a[1], a[2]) * POSITION_SCALE;
            let delta = Vector3::new(a[3], a[4], a[5]) * ROTATION_SCALE;
            let rotation = if delta == Vector3::zeros() {
                previous.unwrap_or(r_site)
            } else {
                exp_skew(&hat(&delta)) * r_site
            };
            previous = Some(rotation);
            Goal { position, rotation, gripper: a[6] }
        })
        .collect()
}

/// The anchor of a plan at step `k`: the grip-site pose, to which tokens are relative.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Anchor {
    /// `p_a`.
    pub position: Vector3<f64>,
    /// `R_a = R_hand,a · C` (the hand-to-controller correction applied to the anchor).
    pub rotation: Mat3,
}

/// The grip-site pose of an observation: `robot0_eef_pos` (3 values) and the hand quaternion
/// `robot0_eef_quat` `(x, y, z, w)`, corrected by [`hand_to_site`].
pub fn site_anchor(eef_pos: &[f64], eef_quat: [f64; 4]) -> Anchor {
    Anchor {
        position: Vector3::from_column_slice(&eef_pos[..3]),
        rotation: quaternion_xyzw_to_matrix(&eef_quat) * hand_to_site(),
    }
}

/// Tokens of the `horizon` goals from anchor step `k`: `(R_aᵀ(p_h − p_a)/σ_p, vec(R_aᵀR_h), g_h)`
/// for `h = k + j`, padded past the episode end by repeating the last goal. Returns the
/// `horizon × 13` tokens and the mask (false for padding, which every loss excludes).
pub fn tokens(
    goals: &[Goal],
    anchor: &Anchor,
    k: usize,
    horizon: usize,
    sigma_p: f64,
) -> (Vec<f64>, Vec<bool>) {
    let mut values = Vec::with_capacity(horizon * TOKEN_DIM);
    let mut mask = Vec::with_capacity(horizon);
    let last = goals.len() - 1;
    for j in 0..horizon {
        let h = (k + j).min(last);
        mask.push(k + j <= last);
        let goal = &goals[h];
        let u = anchor.rotation.transpose() * (goal.position - anchor.position) / sigma_p;
        let m = anchor.rotation.transpose() * goal.rotation;
        values.extend(u.iter());
        values.extend(so3::to_row_major(&m));
        values.push(goal.gripper);
    }
    (values, mask)
}

/// The absolute command of one token against its anchor: `p = p_a + σ_p R_a u`,
/// `R = Π_SO(3)(R_a M)` (the one final projection), gripper clipped to `[-1, 1]`.
pub fn decode_token(token: &[f64], anchor: &Anchor, sigma_p: f64) -> Result<Goal, DataError> {
    let u = Vector3::new(token[0], token[1], token[2]);
    let m = so3::from_row_major(&token[3..12]);
    // The projection fails only on non-finite input.
    let rotation = projx(&(anchor.rotation * m)).map_err(|_| DataError::Invalid {
        field: "token",
        value: format!("{:?}", &token[3..12]),
        reason: "rotation block is not finite",
    })?;
    Ok(Goal {
        position: anchor.position + anchor.rotation * u * sigma_p,
        rotation,
        gripper: token[12].clamp(-1.0, 1.0),
    })
}

/// A robomimic low-dim file in memory (Square PH is about 30,000 steps of 59 observations).
#[derive(Clone, Debug)]
pub struct RobomimicFile {
    /// Demonstrations sorted by their number (`demo_2` before `demo_10`).
    pub demos: Vec<Demo>,
    /// `data.attrs["total"]`.
    pub total: usize,
    /// `data.attrs["env_args"]`, parsed.
    pub env_args: serde_json::Value,
    /// Filter keys under `mask/` (NUL padding stripped).
    pub masks: BTreeMap<String, Vec<String>>,
    /// Width of the concatenated observation.
    pub obs_dim: usize,
    /// Where it was read from.
    pub path: std::path::PathBuf,
}

fn format_error(path: &Path, message: impl Into<String>) -> DataError {
    DataError::Format { path: path.to_path_buf(), message: message.into() }
}

fn demo_number(name: &str) -> Option<u64> {
    name.strip_prefix("demo_")?.parse().ok()
}

fn integer(value: &AttrValue) -> Option<i64> {
    match value {
        AttrValue::I64(v) => Some(*v),
        AttrValue::I32(v) => Some(i64::from(*v)),
        AttrValue::U64(v) => i64::try_from(*v).ok(),
        AttrValue::U32(v) => Some(i64::from(*v)),
        _ => None,
    }
}

impl RobomimicFile {
    /// Reads every demo with the observation keys `obs_keys` (name, width), checking shapes,
    /// finiteness, attributes and masks; errors name the demo and the key.
    pub fn open(path: &Path, obs_keys: &[(String, usize)]) -> Result<Self, DataError> {
        if !path.is_file() {
            return Err(DataError::Io {
                path: path.to_path_buf(),
                message: "no such file (put the HDF5 file under <data root>/robomimic/, see data/README.md; point at another data root with data.root or $MSFM_DATA)".into(),
            });
        }
        let h5 = |e: hdf5_pure::Error| format_error(path, e.to_string());
        let file = File::open_streaming(path).map_err(h5)?;
        let data =
            file.group("data").map_err(|e| format_error(path, format!("group data: {e}")))?;
        let attrs = data.attrs().map_err(h5)?;
        let total = attrs.get("total").and_then(integer).ok_or_else(|| {
            format_error(path, "data attribute total is missing or not an integer")
        })? as usize;
        // h5py writes a `str` as variable-length UTF-8; accept ASCII and fixed-length too.
        let env_args = match attrs.get("env_args") {
            Some(
                AttrValue::VarLenString(s)
                | AttrValue::VarLenAsciiString(s)
                | AttrValue::String(s)
                | AttrValue::AsciiString(s)
                | AttrValue::StringSized { value: s, .. }
                | AttrValue::AsciiStringSized { value: s, .. },
            ) => serde_json::from_str(s.trim_end_matches('\0')).map_err(|e| {
                format_error(path, format!("data attribute env_args is not JSON: {e}"))
            })?,
            _ => {
                return Err(format_error(
                    path,
                    "data attribute env_args is missing or not a string",
                ));
            }
        };
        let mut names: Vec<(u64, String)> = data
            .groups()
            .map_err(h5)?
            .into_iter()
            .filter_map(|name| demo_number(&name).map(|n| (n, name)))
            .collect();
        names.sort_unstable();
        if names.is_empty() {
            return Err(format_error(path, "no data/demo_<n> groups"));
        }
        let obs_dim = obs_keys.iter().map(|(_, w)| w).sum();
        let mut demos = Vec::with_capacity(names.len());
        for (_, name) in &names {
            demos.push(Self::read_demo(path, &data, name, obs_keys)?);
        }
        let steps: usize = demos.iter().map(Demo::len).sum();
        if steps != total {
            return Err(format_error(
                path,
                format!("data attribute total = {total}, but the demos hold {steps} actions"),
            ));
        }
        let mut masks = BTreeMap::new();
        if let Ok(group) = file.group("mask") {
            for key in group.datasets().map_err(h5)? {
                let dataset = group.dataset(&key).map_err(h5)?;
                let entries: Vec<String> = dataset
                    .read_string()
                    .map_err(|e| format_error(path, format!("mask/{key}: {e}")))?
                    .into_iter()
                    .map(|s| s.trim_end_matches('\0').to_string())
                    .collect();
                if let Some(unknown) = entries.iter().find(|e| !names.iter().any(|(_, n)| n == *e))
                {
                    return Err(format_error(
                        path,
                        format!("mask/{key} names {unknown}, which is not a demo"),
                    ));
                }
                masks.insert(key, entries);
            }
        }
        Ok(Self { demos, total, env_args, masks, obs_dim, path: path.to_path_buf() })
    }

    fn read_demo(
        path: &Path,
        data: &hdf5_pure::Group,
        name: &str,
        obs_keys: &[(String, usize)],
    ) -> Result<Demo, DataError> {
        let group =
            data.group(name).map_err(|e| format_error(path, format!("data/{name}: {e}")))?;
        let read = |key: &str, width: usize, rows: Option<usize>| -> Result<Vec<f64>, DataError> {
            let at = format!("data/{name}/{key}");
            let dataset =
                group.dataset(key).map_err(|_| format_error(path, format!("{at} is missing")))?;
            let shape = dataset.shape().map_err(|e| format_error(path, format!("{at}: {e}")))?;
            let shape_ok = shape.len() == 2
                && shape[1] as usize == width
                && rows.is_none_or(|r| shape[0] as usize == r);
            if !shape_ok {
                let expected = rows.map_or(format!("[T, {width}]"), |r| format!("[{r}, {width}]"));
                return Err(format_error(
                    path,
                    format!("{at}: shape {shape:?}, expected {expected}"),
                ));
            }
            let values =
                dataset.read_f64().map_err(|e| format_error(path, format!("{at}: {e}")))?;
            // A damaged file can declare one shape and store fewer values.
            if (shape[0] as usize).checked_mul(width) != Some(values.len()) {
                return Err(format_error(
                    path,
                    format!(
                        "{at}: shape {shape:?} does not match the {} values the file holds",
                        values.len()
                    ),
                ));
            }
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(format_error(
                    path,
                    format!("{at}: non-finite value at row {}, column {}", i / width, i % width),
                ));
            }
            Ok(values)
        };
        let actions = read("actions", ACTION_DIM, None)?;
        let steps = actions.len() / ACTION_DIM;
        let available = group
            .group("obs")
            .and_then(|g| g.datasets())
            .map_err(|e| format_error(path, format!("data/{name}/obs: {e}")))?;
        let mut columns = Vec::with_capacity(obs_keys.len());
        for (key, width) in obs_keys {
            if !available.contains(key) {
                return Err(format_error(
                    path,
                    format!(
                        "data/{name}/obs/{key}: unknown observation key (the file has {available:?})"
                    ),
                ));
            }
            columns.push(read(&format!("obs/{key}"), *width, Some(steps))?);
        }
        let eef_pos = read("obs/robot0_eef_pos", 3, Some(steps))?;
        let eef_quat = read("obs/robot0_eef_quat", 4, Some(steps))?;
        let obs_dim: usize = obs_keys.iter().map(|(_, w)| w).sum();
        let mut observations = Vec::with_capacity(steps * obs_dim);
        for t in 0..steps {
            for ((_, width), column) in obs_keys.iter().zip(&columns) {
                observations.extend_from_slice(&column[t * width..(t + 1) * width]);
            }
        }
        Ok(Demo { name: name.to_string(), actions, observations, eef_pos, eef_quat })
    }

    /// The demos a mask names, in file order.
    pub fn masked(&self, mask: &str) -> Result<Vec<&Demo>, DataError> {
        let names = self.masks.get(mask).ok_or_else(|| {
            let present: Vec<&str> = self.masks.keys().map(String::as_str).collect();
            format_error(
                &self.path,
                format!("mask/{mask}: no such filter key (the file has {})", present.join(", ")),
            )
        })?;
        Ok(self.demos.iter().filter(|d| names.contains(&d.name)).collect())
    }
}

/// The default observation key list, as owned pairs.
pub fn square_obs_keys() -> Vec<(String, usize)> {
    SQUARE_OBS_KEYS.iter().map(|(k, w)| (k.to_string(), *w)).collect()
}

/// One sample per (demo, anchor step): the `horizon × 13` tokens, their mask, the anchor and
/// the condition `[o_{k−1}, o_k]` (the first step repeats itself).
#[derive(Clone, Debug)]
pub struct TokenSamples {
    /// Tokens (`horizon × 13` per row), conditions (`2 · obs_dim`) and the token mask
    /// (`horizon` flags per row, false for padding past the episode end).
    pub set: crate::TargetSet,
    /// The anchor of each row (decoding needs it).
    pub anchors: Vec<Anchor>,
    /// Which demo (index into the list given) and step each row anchors at.
    pub origin: Vec<(usize, usize)>,
}

/// The anchor at step `k` of a demo: its grip-site pose.
pub fn anchor_at(demo: &Demo, k: usize) -> Anchor {
    let (position, rotation) = demo.site_pose(k);
    Anchor { position, rotation }
}

/// `σ_p` from training demos: the root mean square, over every valid token of every anchor and
/// the three axes, of the anchor-frame goal offset `R_aᵀ(p_h − p_a)` (metres), so that the
/// scaled translation tokens have unit mean square, like the rotation and gripper entries.
pub fn sigma_p_rule(demos: &[&Demo], horizon: usize) -> f64 {
    let (mut sum, mut count) = (0.0, 0usize);
    for demo in demos {
        let goals = absolute_goals(demo);
        for k in 0..demo.len() {
            let anchor = anchor_at(demo, k);
            for goal in &goals[k..(k + horizon).min(goals.len())] {
                sum += (anchor.rotation.transpose() * (goal.position - anchor.position))
                    .norm_squared();
                count += 3;
            }
        }
    }
    (sum / count.max(1) as f64).sqrt()
}

/// The token samples of `demos` with `horizon` tokens each and translation scale `sigma_p`.
pub fn token_samples(demos: &[&Demo], horizon: usize, sigma_p: f64) -> TokenSamples {
    let obs_dim = demos.first().map_or(0, |d| d.observations.len() / d.len().max(1));
    let mut set = crate::TargetSet {
        dim: horizon * TOKEN_DIM,
        targets: Vec::new(),
        conditions: Vec::new(),
        cond_dim: 2 * obs_dim,
        mask: Vec::new(),
    };
    let (mut anchors, mut origin) = (Vec::new(), Vec::new());
    for (d, demo) in demos.iter().enumerate() {
        let goals = absolute_goals(demo);
        for k in 0..demo.len() {
            let anchor = anchor_at(demo, k);
            let (values, valid) = tokens(&goals, &anchor, k, horizon, sigma_p);
            set.targets.extend(values);
            let previous = k.saturating_sub(1);
            set.conditions.extend_from_slice(
                &demo.observations[previous * obs_dim..(previous + 1) * obs_dim],
            );
            set.conditions.extend_from_slice(&demo.observations[k * obs_dim..(k + 1) * obs_dim]);
            set.mask.extend(valid);
            anchors.push(anchor);
            origin.push((d, k));
        }
    }
    TokenSamples { set, anchors, origin }
}
