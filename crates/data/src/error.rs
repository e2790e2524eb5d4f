//! Errors of the data crate.

use std::path::PathBuf;

/// What can go wrong loading or generating a dataset.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DataError {
    /// A dataset parameter out of range.
    #[error("data: {field} = {value} is invalid: {reason}")]
    Invalid {
        /// The config field.
        field: &'static str,
        /// Its value as written.
        value: String,
        /// What a valid value looks like.
        reason: &'static str,
    },
    /// A file or directory could not be read.
    #[error("{}: {message}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The OS message or what is missing.
        message: String,
    },
    /// A file was read but its content is wrong (the message names the array, key or chunk).
    #[error("{}: {message}", path.display())]
    Format {
        /// The file, array or chunk.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}
