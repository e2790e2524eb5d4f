//! The trainer's integration tests, one test target: bundles and checkpoints, the Square task's
//! deployment, and the step-by-step `Trainer` against `train()`.

mod bundle;
mod square_task;
mod trainer;
