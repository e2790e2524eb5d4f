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

/// The data root when none is given: `../shared/data` when it exists beside the checkout, else
/// `data/`.
pub fn default_root() -> std::path::PathBuf {
    let shared = std::path::Path::new("../shared/data");
    if shared.is_dir() { shared.to_path_buf() } else { "data".into() }
}
