//! An episodic replay, whatever file it came from: one state row and one action row per step,
//! the episode ends, and the complete action horizons built from them.

use std::path::{Path, PathBuf};

use crate::error::DataError;
use crate::pusht;
use crate::targets::TargetSet;

/// Per-step states and actions of consecutive episodes, in memory, validated.
#[derive(Clone, Debug, PartialEq)]
pub struct Replay {
    /// `steps × state_width` states.
    pub states: Vec<f32>,
    /// `steps × action_width` actions.
    pub actions: Vec<f32>,
    /// Exclusive end step of each episode, increasing, the last equal to the step count.
    pub episode_ends: Vec<usize>,
    /// Values per state row.
    pub state_width: usize,
    /// Values per action row.
    pub action_width: usize,
}

/// Where a replay's columns were read from, so that a bad value names its file and column.
#[derive(Clone, Copy, Debug)]
pub struct Source<'a> {
    /// The file or directory the columns came from.
    pub path: &'a Path,
    /// The state column's name in it.
    pub states: &'a str,
    /// The action column's name in it.
    pub actions: &'a str,
}

impl Source<'_> {
    fn error(&self, message: String) -> DataError {
        DataError::Format { path: PathBuf::from(self.path), message }
    }
}

/// The condition a policy sees of a recorded state.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Condition {
    /// The state row as recorded.
    State,
    /// Push-T's `(p_a, p_b, cos θ_b, sin θ_b)` of `[agent x, agent y, block x, block y, θ_b]`.
    Pusht,
}

impl Condition {
    /// Values of the condition of a state row of `state_width` values.
    pub fn width(self, state_width: usize) -> usize {
        match self {
            Self::State => state_width,
            Self::Pusht => pusht::COND_DIM,
        }
    }

    fn extend(self, state: &[f32], into: &mut Vec<f64>) {
        match self {
            Self::State => into.extend(state.iter().map(|&v| f64::from(v))),
            Self::Pusht => {
                into.extend(pusht::condition_of(std::array::from_fn(|k| f64::from(state[k]))))
            }
        }
    }
}

impl Replay {
    /// Checks that both columns hold whole rows of their widths for the same steps, that the
    /// episode ends increase strictly up to exactly the step count, and that every value is
    /// finite.
    pub fn new(
        states: Vec<f32>,
        actions: Vec<f32>,
        episode_ends: Vec<usize>,
        (state_width, action_width): (usize, usize),
        source: Source<'_>,
    ) -> Result<Self, DataError> {
        for (name, values, width) in
            [(source.states, &states, state_width), (source.actions, &actions, action_width)]
        {
            if width == 0 || values.len() % width != 0 {
                return Err(source.error(format!(
                    "{name} holds {} values, not whole rows of {width}",
                    values.len()
                )));
            }
        }
        let steps = states.len() / state_width;
        if actions.len() / action_width != steps {
            return Err(source.error(format!(
                "{} has {} rows but {} has {steps}",
                source.actions,
                actions.len() / action_width,
                source.states
            )));
        }
        let mut previous = 0;
        for (e, &end) in episode_ends.iter().enumerate() {
            if end <= previous || end > steps {
                return Err(source.error(format!(
                    "episode_ends[{e}] = {end}: ends must increase strictly and stay within the {steps} steps"
                )));
            }
            previous = end;
        }
        if previous != steps {
            return Err(source.error(format!(
                "the last episode ends at {previous}, but there are {steps} steps"
            )));
        }
        for (name, values) in [(source.states, &states), (source.actions, &actions)] {
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(source.error(format!("{name}: non-finite value at flat index {i}")));
            }
        }
        Ok(Self { states, actions, episode_ends, state_width, action_width })
    }

    /// Number of episodes.
    pub fn episodes(&self) -> usize {
        self.episode_ends.len()
    }

    /// Steps `[start, end)` of episode `e`.
    pub fn episode_range(&self, e: usize) -> std::ops::Range<usize> {
        let start = if e == 0 { 0 } else { self.episode_ends[e - 1] };
        start..self.episode_ends[e]
    }

    /// The state row of step `t`.
    pub fn state(&self, t: usize) -> &[f32] {
        &self.states[t * self.state_width..(t + 1) * self.state_width]
    }

    /// The complete horizons of `episodes`: for every step `t` with `horizon` actions left in its
    /// episode, the `condition` of `state[t]` and the target `action[t..t + horizon]` (flattened
    /// step by step). Incomplete horizons at episode ends are dropped. Raw (unnormalised) values.
    pub fn horizons(&self, episodes: &[usize], horizon: usize, condition: Condition) -> Horizons {
        let width = self.action_width;
        let mut set = TargetSet {
            dim: horizon * width,
            targets: Vec::new(),
            conditions: Vec::new(),
            cond_dim: condition.width(self.state_width),
            mask: Vec::new(),
        };
        let mut steps = Vec::new();
        let mut dropped = 0;
        for &e in episodes {
            let range = self.episode_range(e);
            for t in range.clone() {
                if t + horizon > range.end {
                    dropped += 1;
                    continue;
                }
                condition.extend(self.state(t), &mut set.conditions);
                set.targets.extend(
                    self.actions[t * width..(t + horizon) * width].iter().map(|&v| f64::from(v)),
                );
                steps.push(t);
            }
        }
        Horizons { set, steps, dropped }
    }
}

/// Complete horizons of some episodes.
#[derive(Clone, Debug, PartialEq)]
pub struct Horizons {
    /// Targets (`horizon × action width`) and their conditions.
    pub set: TargetSet,
    /// The step each sample starts at.
    pub steps: Vec<usize>,
    /// Steps whose horizon would cross the episode end.
    pub dropped: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn source() -> Source<'static> {
        Source { path: Path::new("demo.parquet"), states: "observation.state", actions: "action" }
    }

    #[test]
    fn horizons_stay_inside_their_episode_and_carry_the_state_then() {
        // Two episodes of 3 and 2 steps; states are 1-d, actions 2-d.
        let replay = Replay::new(
            vec![0.0, 1.0, 2.0, 10.0, 11.0],
            vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 10.0, 10.5, 11.0, 11.5],
            vec![3, 5],
            (1, 2),
            source(),
        )
        .unwrap();
        let h = replay.horizons(&[0, 1], 2, Condition::State);
        assert_eq!(h.steps, [0, 1, 3]);
        assert_eq!(h.dropped, 2);
        assert_eq!(h.set.target(1), [1.0, 1.5, 2.0, 2.5]);
        assert_eq!(h.set.condition(2), [10.0]);
    }

    #[test]
    fn ragged_mismatched_or_badly_ended_columns_are_refused_naming_the_column() {
        let err = |states: Vec<f32>, actions: Vec<f32>, ends: Vec<usize>| {
            Replay::new(states, actions, ends, (2, 1), source()).unwrap_err().to_string()
        };
        let e = err(vec![0.0; 3], vec![0.0; 1], vec![1]);
        assert!(e.contains("demo.parquet") && e.contains("observation.state holds 3"), "{e}");
        let e = err(vec![0.0; 4], vec![0.0; 3], vec![2]);
        assert!(e.contains("action has 3 rows but observation.state has 2"), "{e}");
        let e = err(vec![0.0; 4], vec![0.0; 2], vec![1]);
        assert!(e.contains("the last episode ends at 1, but there are 2 steps"), "{e}");
        let e = err(vec![0.0, f32::NAN, 0.0, 0.0], vec![0.0; 2], vec![2]);
        assert!(e.contains("observation.state: non-finite value at flat index 1"), "{e}");
    }
}
