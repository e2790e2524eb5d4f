//! The paper's Sections 3–4 as code: the contraction schedule and log time, conditional training
//! paths returning `(x_t, u_t)`, the FM and MSFM sampling fields on tensors, the loss
//! decomposition, and fixed-step solvers in `t` and `τ`.

mod error;
mod field;
mod loss;
mod path;
mod schedule;
mod solver;
pub mod tensor;

pub use error::FlowError;
pub use field::{
    FlowMatchingField, ManifoldStableField, Method, Network, VelocityField, apply_projector,
};
pub use loss::{
    LossWeights, flow_matching_loss, normal_residual, parallel_loss, rotation_parallel_loss,
};
pub use path::{
    PathGeometry, PathSample, TrainingPath, affine_proxy_path, linear_path, so3_tubular_path,
};
pub use schedule::{ContractionSchedule, TimeGrid, log_time, time_from_log};
pub use solver::{Solver, StepRule};
