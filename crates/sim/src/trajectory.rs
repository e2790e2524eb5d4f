//! The `pusht-traj/1` exchange format (JSON lines, one episode per line; shared
//! data/pusht/golden/FORMAT.md) and the teacher-forced check it enables.

use std::path::Path;

use serde::Deserialize;

use crate::error::SimError;
use crate::pusht::{PushT, State, Velocities};

/// One episode of another simulator.
#[derive(Clone, Debug, Deserialize)]
pub struct Trajectory {
    /// Its name.
    pub id: String,
    /// The state right after reset (pose convention: the T's origin really is there).
    pub init_state: State,
    /// PD targets.
    pub actions: Vec<[f64; 2]>,
    /// The state after each action.
    pub states: Vec<State>,
    /// The velocities after each action, when recorded.
    #[serde(default)]
    pub vels: Option<Vec<Velocities>>,
    /// Block teleports made during the episode, applied at the same steps on replay.
    #[serde(default)]
    pub disturbances: Vec<Teleport>,
}

/// `{"step": k, "block_xy": [x, y]}`: after `k` actions and before action `k` the block origin
/// was moved to `(x, y)` (already clipped) and brought to rest.
#[derive(Clone, Copy, Debug, Deserialize, PartialEq)]
pub struct Teleport {
    /// Actions executed before it.
    pub step: usize,
    /// Where the block origin went.
    pub block_xy: [f64; 2],
    /// A new block angle, which this reader refuses rather than drop (no file here has one).
    #[serde(default)]
    pub theta: Option<f64>,
}

/// Reads a `pusht-traj/1` file; blank lines and `#` comments are skipped.
pub fn read_trajectories(path: &Path) -> Result<Vec<Trajectory>, SimError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| SimError::Io { path: path.to_path_buf(), message: e.to_string() })?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() || line.starts_with('#') {
            continue;
        }
        let format =
            |message: String| SimError::Format { path: path.to_path_buf(), line: i + 1, message };
        let trajectory: Trajectory =
            serde_json::from_str(line).map_err(|e| format(e.to_string()))?;
        if trajectory.states.len() != trajectory.actions.len() {
            return Err(format(format!(
                "{} states for {} actions",
                trajectory.states.len(),
                trajectory.actions.len()
            )));
        }
        if trajectory.vels.as_ref().is_some_and(|v| v.len() != trajectory.actions.len()) {
            return Err(format("vels must have one row per action".into()));
        }
        if let Some((k, d)) = trajectory
            .disturbances
            .iter()
            .enumerate()
            .find(|(_, d)| d.theta.is_some() || d.step >= trajectory.actions.len())
        {
            let why = if d.theta.is_some() {
                "rotating disturbances are not applied by this simulator"
            } else {
                "comes after the last action"
            };
            return Err(format(format!("disturbances[{k}] (step {}): {why}", d.step)));
        }
        out.push(trajectory);
    }
    Ok(out)
}

/// The one-step T-origin error of every action: the simulator runs the episode, but before
/// each action its poses and velocities are set to the trajectory's (its contact history is
/// its own). Needs `vels`; `None` without them.
pub fn teacher_forced_errors(trajectory: &Trajectory) -> Option<Vec<f64>> {
    let vels = trajectory.vels.as_ref()?;
    let mut env = PushT::new(trajectory.init_state);
    let mut errors = Vec::with_capacity(trajectory.actions.len());
    for (t, &action) in trajectory.actions.iter().enumerate() {
        if t > 0 {
            env.set_state(trajectory.states[t - 1], vels[t - 1]);
        }
        for d in trajectory.disturbances.iter().filter(|d| d.step == t) {
            env.place_block(d.block_xy);
        }
        let (s, want) = (env.step(action).state, trajectory.states[t]);
        errors.push(((s[2] - want[2]).powi(2) + (s[3] - want[3]).powi(2)).sqrt());
    }
    Some(errors)
}
