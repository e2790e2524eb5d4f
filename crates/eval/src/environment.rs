//! The world a policy acts in, as the rollout loop sees it.

use msfm_data::pusht::condition_of;
use msfm_sim::{PushT, SUCCESS_COVERAGE, State};

use crate::error::EvalError;

/// Where an episode starts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Reset<'a> {
    /// The environment's own seeded reset (gym's `reset(seed=…)`).
    Seed(u64),
    /// An explicit initial state in the environment's state layout.
    State(&'a [f64]),
}

/// What one executed action led to.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Outcome {
    /// The reward after the action.
    pub reward: f64,
    /// Task progress in `[0, 1]` (Push-T: the coverage of the goal).
    pub coverage: f64,
    /// The episode ended (the environment's own termination).
    pub terminated: bool,
}

/// A world the closed loop runs in: reset, observe, act, and the protocol's disturbances.
pub trait Environment {
    /// Starts an episode.
    fn reset(&mut self, to: Reset<'_>) -> Result<(), EvalError>;

    /// The raw condition the policy plans from (its layout is the policy's condition layout).
    fn observe(&self) -> Result<Vec<f64>, EvalError>;

    /// Executes one action (one decoded command of a plan).
    fn step(&mut self, action: &[f64]) -> Result<Outcome, EvalError>;

    /// Whether an episode whose best reward was `max_reward` succeeded.
    fn success(&self, max_reward: f64) -> bool;

    /// Moves the manipulated object by `delta`; returns where it ended up.
    fn disturb(&mut self, delta: &[f64]) -> Result<Vec<f64>, EvalError>;

    /// Task progress now, before any action (Push-T: coverage).
    fn coverage(&self) -> f64;

    /// Values of one executed action: the leading values of each decoded plan.
    fn action_width(&self) -> usize;
}

/// The native Push-T simulator (`msfm_sim`): state `[agent x, agent y, block x, block y, block
/// angle]`, actions absolute pusher targets in pixels, success at max reward ≥ 0.95,
/// termination at coverage > 0.95 (gym-pusht's rule).
pub struct NativePushT {
    env: PushT,
}

/// Push-T's success threshold on the max reward.
const SUCCESS_REWARD: f64 = 0.95;

impl NativePushT {
    /// A simulator at `state`.
    pub fn new(state: State) -> Self {
        Self { env: PushT::new(state) }
    }
}

fn exactly<const N: usize>(what: &str, values: &[f64]) -> Result<[f64; N], EvalError> {
    values.try_into().map_err(|_| {
        EvalError::invalid(what, format!("{values:?}"), format!("Push-T needs {N} values"))
    })
}

impl Environment for NativePushT {
    fn reset(&mut self, to: Reset<'_>) -> Result<(), EvalError> {
        match to {
            Reset::State(state) => {
                self.env = PushT::new(exactly("initial state", state)?);
                Ok(())
            }
            Reset::Seed(seed) => Err(EvalError::invalid(
                "reset seed",
                seed,
                "the native simulator resets to explicit states; eval_protocol.json gives each seed's state",
            )),
        }
    }

    fn observe(&self) -> Result<Vec<f64>, EvalError> {
        Ok(condition_of(self.env.state()).to_vec())
    }

    fn step(&mut self, action: &[f64]) -> Result<Outcome, EvalError> {
        let out = self.env.step(exactly("action", action)?);
        Ok(Outcome {
            reward: out.reward,
            coverage: out.coverage,
            terminated: out.coverage > SUCCESS_COVERAGE,
        })
    }

    fn success(&self, max_reward: f64) -> bool {
        max_reward >= SUCCESS_REWARD
    }

    fn disturb(&mut self, delta: &[f64]) -> Result<Vec<f64>, EvalError> {
        Ok(self.env.disturb(exactly("disturbance", delta)?).to_vec())
    }

    fn coverage(&self) -> f64 {
        self.env.coverage()
    }

    fn action_width(&self) -> usize {
        2
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const START: State = [200.0, 150.0, 300.0, 320.0, 0.4];

    #[test]
    fn native_push_t_is_the_simulator_behind_the_trait() {
        let mut env = NativePushT::new([0.0, 0.0, 256.0, 256.0, 0.0]);
        env.reset(Reset::State(&START)).unwrap();
        let mut reference = PushT::new(START);
        assert_eq!(env.observe().unwrap(), condition_of(START).to_vec());
        assert_eq!(env.coverage(), reference.coverage());
        for target in [[250.0, 200.0], [280.0, 260.0], [300.0, 300.0]] {
            let out = env.step(&target).unwrap();
            let want = reference.step(target);
            assert_eq!((out.reward, out.coverage), (want.reward, want.coverage));
            assert_eq!(out.terminated, want.coverage > SUCCESS_COVERAGE);
        }
        assert_eq!(env.observe().unwrap(), condition_of(reference.state()).to_vec());
        assert_eq!(env.disturb(&[10.0, -5.0]).unwrap(), reference.disturb([10.0, -5.0]).to_vec());
        assert!(env.success(0.95) && !env.success(0.9499));
        assert_eq!(env.action_width(), 2);
    }

    #[test]
    fn wrong_widths_and_seeded_resets_are_errors() {
        let mut env = NativePushT::new(START);
        assert!(env.step(&[1.0, 2.0, 3.0]).unwrap_err().to_string().contains("action"));
        assert!(env.disturb(&[1.0]).unwrap_err().to_string().contains("disturbance"));
        assert!(
            env.reset(Reset::State(&[1.0; 4])).unwrap_err().to_string().contains("initial state")
        );
        assert!(env.reset(Reset::Seed(3)).unwrap_err().to_string().contains("explicit states"));
    }
}
