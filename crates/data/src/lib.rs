//! Datasets as samples: target rows `x₁` (and, for policies, the conditions observed with them).

mod ellipse;
mod error;
pub mod lerobot;
mod normalize;
pub mod npy;
pub mod pusht;
mod replay;
pub mod robomimic;
mod targets;

pub use ellipse::EllipseConfig;
pub use error::DataError;
pub use normalize::{MinMax, Normalization};
pub use pusht::EpisodeSplit;
pub use replay::{Condition, Horizons, Replay, Source};
pub use targets::TargetSet;

/// The data root when none is given: `$MSFM_DATA` if set; else `../shared/data` beside the
/// checkout this msfm was built from when it exists, else that checkout's `data/`; the same two
/// relative to the current directory only when the checkout is gone (a binary copied
/// elsewhere). Resolving against the checkout, not the current directory, lets `msfm` run from
/// anywhere.
pub fn default_root() -> std::path::PathBuf {
    use std::path::{Path, PathBuf};
    if let Some(root) = std::env::var_os("MSFM_DATA") {
        return PathBuf::from(root);
    }
    let built_in = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let checkout = std::fs::canonicalize(&built_in).ok().filter(|c| c.join("Cargo.toml").is_file());
    let base = checkout.unwrap_or_else(|| PathBuf::from("."));
    let shared = base.join("../shared/data");
    if shared.is_dir() {
        std::fs::canonicalize(&shared).unwrap_or(shared)
    } else {
        base.join("data")
    }
}
