//! Open-loop replay of a recorded episode: start from its first state, apply its actions, and
//! measure how far the simulated states drift from the recorded ones and what reward it
//! reaches.

use serde::Serialize;

use crate::pusht::{PushT, State};
use crate::trajectory::Teleport;

/// What replaying one episode gives.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EpisodeReplay {
    /// Actions executed.
    pub steps: usize,
    /// Largest distance between the simulated and the recorded T origin (px).
    pub max_block_error: f64,
    /// Largest T angle difference, wrapped to `(−π, π]` (rad).
    pub max_angle_error: f64,
    /// Largest pusher position difference (px).
    pub max_agent_error: f64,
    /// Coverage after the last action.
    pub final_coverage: f64,
    /// Largest coverage over the episode.
    pub max_coverage: f64,
    /// Largest reward over the episode.
    pub max_reward: f64,
}

/// Wraps an angle difference to `(−π, π]`.
fn angle_difference(a: f64, b: f64) -> f64 {
    let tau = 2.0 * std::f64::consts::PI;
    let d = (a - b).rem_euclid(tau);
    if d > std::f64::consts::PI { d - tau } else { d }
}

/// Replays `actions` from `init`, moving the block where `teleports` say; `recorded[t]` is the
/// state recorded after action `t` (it may be shorter than `actions`: a dataset does not store
/// the state after its last action).
pub fn replay(
    init: State,
    actions: &[[f64; 2]],
    recorded: &[State],
    teleports: &[Teleport],
) -> EpisodeReplay {
    let mut env = PushT::new(init);
    let mut out = EpisodeReplay {
        steps: actions.len(),
        max_block_error: 0.0,
        max_angle_error: 0.0,
        max_agent_error: 0.0,
        final_coverage: 0.0,
        max_coverage: 0.0,
        max_reward: 0.0,
    };
    for (t, &action) in actions.iter().enumerate() {
        for d in teleports.iter().filter(|d| d.step == t) {
            env.place_block(d.block_xy);
        }
        let step = env.step(action);
        out.final_coverage = step.coverage;
        out.max_coverage = out.max_coverage.max(step.coverage);
        out.max_reward = out.max_reward.max(step.reward);
        if let Some(want) = recorded.get(t) {
            let s = step.state;
            out.max_block_error = out
                .max_block_error
                .max(((s[2] - want[2]).powi(2) + (s[3] - want[3]).powi(2)).sqrt());
            out.max_agent_error = out
                .max_agent_error
                .max(((s[0] - want[0]).powi(2) + (s[1] - want[1]).powi(2)).sqrt());
            out.max_angle_error = out.max_angle_error.max(angle_difference(s[4], want[4]).abs());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angle_differences_wrap() {
        assert!((angle_difference(0.1, 2.0 * std::f64::consts::PI - 0.1) - 0.2).abs() < 1e-12);
        assert!((angle_difference(-0.1, 0.1) + 0.2).abs() < 1e-12);
    }

    #[test]
    fn replaying_its_own_trajectory_has_no_error() {
        let init = [200.0, 200.0, 256.0, 300.0, 0.3];
        let actions: Vec<[f64; 2]> =
            (0..30).map(|t| [200.0 + 3.0 * t as f64, 260.0 + 2.0 * t as f64]).collect();
        let mut env = PushT::new(init);
        let recorded: Vec<State> = actions.iter().map(|&a| env.step(a).state).collect();
        let out = replay(init, &actions, &recorded, &[]);
        assert_eq!(
            (out.max_block_error, out.max_agent_error, out.max_angle_error),
            (0.0, 0.0, 0.0)
        );
        assert!(out.max_coverage >= out.final_coverage && out.max_reward <= 1.0);
        let moved = replay([200.0, 200.0, 256.0, 301.0, 0.3], &actions, &recorded, &[]);
        assert!(moved.max_block_error >= 1.0 - 1e-9, "a shifted start shows: {moved:?}");
    }

    #[test]
    fn teleports_are_replayed_where_they_happened() {
        let init = [200.0, 200.0, 256.0, 300.0, 0.3];
        let actions: Vec<[f64; 2]> = (0..20).map(|t| [100.0 + t as f64, 100.0]).collect();
        let teleport = Teleport { step: 8, block_xy: [300.0, 350.0], theta: None };
        let mut env = PushT::new(init);
        let recorded: Vec<State> = actions
            .iter()
            .enumerate()
            .map(|(t, &a)| {
                if t == teleport.step {
                    env.place_block(teleport.block_xy);
                }
                env.step(a).state
            })
            .collect();
        assert_eq!(replay(init, &actions, &recorded, &[teleport]).max_block_error, 0.0);
        assert!(replay(init, &actions, &recorded, &[]).max_block_error > 50.0, "ignoring it shows");
    }
}
