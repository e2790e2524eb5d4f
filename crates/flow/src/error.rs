//! Errors of the flow crate.

use msfm_geometry::GeometryError;

/// What can go wrong in paths, fields and solvers.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FlowError {
    /// A schedule parameter out of range.
    #[error("flow: schedule {name} = {value} is out of range (alpha0 >= 0, beta > 0, both finite)")]
    Schedule {
        /// Parameter name.
        name: &'static str,
        /// Offending value.
        value: f64,
    },
    /// Buffers whose lengths disagree.
    #[error("flow: {what}: expected length {expected}, got {got}")]
    Shape {
        /// Which buffer.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Length found.
        got: usize,
    },
    /// A solver setting out of range.
    #[error("flow: solver {name} = {value} is out of range")]
    Solver {
        /// Setting name.
        name: &'static str,
        /// Offending value.
        value: f64,
    },
    /// The geometry could not be evaluated.
    #[error(transparent)]
    Geometry(#[from] GeometryError),
    /// A tensor could not be read back to the host.
    #[error("flow: reading a tensor back failed: {0}")]
    Readback(String),
}
