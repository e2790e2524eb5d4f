//! Errors of the training crate.

use std::path::{Path, PathBuf};

use msfm_data::DataError;
use msfm_flow::FlowError;
use msfm_geometry::GeometryError;

/// What can go wrong configuring, training, checkpointing or sampling.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TrainError {
    /// A config value failed validation.
    #[error("config: {key} = {value}: {reason}")]
    Config {
        /// Dotted key.
        key: String,
        /// Offending value.
        value: String,
        /// The rule it breaks.
        reason: String,
    },
    /// A config file could not be parsed.
    #[error("config {}: {message}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message (it names the key and the line).
        message: String,
    },
    /// A file could not be read or written.
    #[error("{}: {message}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The OS message.
        message: String,
    },
    /// A run file (metrics, samples, evaluations) is not what its type says.
    #[error("{}: {message}", path.display())]
    RunFile {
        /// The file.
        path: PathBuf,
        /// What is wrong (the line, for JSON Lines).
        message: String,
    },
    /// A checkpoint is missing or unreadable.
    #[error("checkpoint {}: {message}", path.display())]
    Checkpoint {
        /// The checkpoint directory or file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// Training produced a non-finite loss.
    #[error("training diverged: {metric} = {value} at step {step}")]
    Diverged {
        /// Step.
        step: usize,
        /// Metric name.
        metric: &'static str,
        /// Value.
        value: f64,
    },
    /// The dataset could not be built.
    #[error(transparent)]
    Data(#[from] DataError),
    /// The geometry could not be built or evaluated.
    #[error(transparent)]
    Geometry(#[from] GeometryError),
    /// A path, field or solver failed.
    #[error(transparent)]
    Flow(#[from] FlowError),
}

impl TrainError {
    pub(crate) fn io(path: impl Into<PathBuf>, e: impl std::fmt::Display) -> Self {
        Self::Io { path: path.into(), message: e.to_string() }
    }
}

/// `value` as pretty JSON for the file `path`: a value serde cannot write is an error naming the
/// file, never an empty file in its place.
pub(crate) fn pretty_json<T: serde::Serialize + ?Sized>(
    path: &Path,
    value: &T,
) -> Result<String, TrainError> {
    serde_json::to_string_pretty(value).map_err(|e| TrainError::RunFile {
        path: path.to_path_buf(),
        message: format!("cannot be written as JSON: {e}"),
    })
}
