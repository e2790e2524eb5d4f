//! Datasets as samples: target rows `x₁` (and, for policies, the conditions observed with them).

mod ellipse;
mod error;
mod targets;

pub use ellipse::EllipseConfig;
pub use error::DataError;
pub use targets::TargetSet;
