//! Datasets as samples: target rows `x₁` (and, for policies, the conditions observed with them).

mod ellipse;
mod error;
mod normalize;
pub mod pusht;
pub mod robomimic;
mod targets;

pub use ellipse::EllipseConfig;
pub use error::DataError;
pub use normalize::{MinMax, Normalization};
pub use pusht::{EpisodeSplit, Horizons, PushtReplay};
pub use targets::TargetSet;
