//! Closed-loop evaluation: a policy acting in a world through the [`Environment`] trait, the
//! receding-horizon rollout loop, evaluation protocols, their statistics (Wilson intervals) and
//! the simulator's replay fidelity figures.
//!
//! A new world is one [`Environment`] implementation: the native Push-T simulator is
//! [`NativePushT`]; a simulator that only exists elsewhere (gym-pusht, robosuite) is an
//! environment whose methods talk to it.

mod environment;
mod error;
pub mod pusht;
mod range;
pub mod replay;
mod rollout;
mod stats;

pub use environment::{Environment, NativePushT, Outcome, Reset};
pub use error::EvalError;
pub use range::parse_range;
pub use rollout::{EpisodeRecord, EpisodeSpec, Moved, Rollout, plan_seed, plan_sources, rollout};
pub use stats::{mean_interval, student_t_975, wilson};
