//! Errors of the geometry crate.

/// What can go wrong building or evaluating a geometry.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum GeometryError {
    /// An input contained NaN or infinity.
    #[error("geometry: {what} contains a non-finite value")]
    NonFinite {
        /// Which input.
        what: &'static str,
    },
    /// An SVD did not converge.
    #[error("geometry: SVD of a {rows}×{cols} matrix failed")]
    SvdFailed {
        /// Rows of the matrix.
        rows: usize,
        /// Columns of the matrix.
        cols: usize,
    },
    /// A flat buffer had the wrong length.
    #[error("geometry: {what} has length {got}, expected a multiple of (or exactly) {expected}")]
    Shape {
        /// Which buffer.
        what: &'static str,
        /// The expected row width or length.
        expected: usize,
        /// The length found.
        got: usize,
    },
    /// The neighbour count does not fit the data.
    #[error("geometry: neighbours = {neighbours} must be in 1..{points} (the number of points)")]
    Neighbours {
        /// Requested neighbours.
        neighbours: usize,
        /// Number of points.
        points: usize,
    },
    /// A fixed rank outside `1..=dim`.
    #[error("geometry: rank = {rank} must be in 1..={dim}")]
    Rank {
        /// Requested rank.
        rank: usize,
        /// Ambient dimension.
        dim: usize,
    },
    /// An energy share outside `(0, 1]`.
    #[error("geometry: energy = {energy} must be in (0, 1]")]
    Energy {
        /// Requested share.
        energy: f64,
    },
    /// A non-positive joint-distance weight.
    #[error("geometry: action_weight = {weight} must be positive and finite")]
    Weight {
        /// Requested weight.
        weight: f64,
    },
    /// A rotation block that does not fit in the point.
    #[error("geometry: rotation block at offset {offset} does not fit in dimension {dim}")]
    Block {
        /// Offset of the block.
        offset: usize,
        /// Point dimension.
        dim: usize,
    },
    /// An atlas cache file could not be read or written.
    #[error("atlas cache {}: {message}", path.display())]
    Cache {
        /// The cache file.
        path: std::path::PathBuf,
        /// What went wrong.
        message: String,
    },
}
