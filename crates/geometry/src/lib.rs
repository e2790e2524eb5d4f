//! Manifolds and proxies as plain f64 maths on the host: the SO(3) group with its projectors,
//! exponential/logarithm and the Appendix A tubular path; local affine proxies (Algorithm 1) with
//! their selectors; and the unified `(P(x), r(x))` notation both share.
//!
//! Nothing here knows about tensors, networks or training.

mod atlas;
mod ellipse;
mod error;
mod frames;
mod pca;
mod plan;
mod proxy;
mod search;
pub mod so3;

pub use atlas::{AffineProxyAtlas, AtlasConfig, RankRule, RankStatistics, Selector};
pub use ellipse::{ellipse_point, ellipse_residual};
pub use error::GeometryError;
pub use frames::{Frames, Geometry, PlanGeometry, RotationBlocks};
pub use proxy::ProxyGeometry;
