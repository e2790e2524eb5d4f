//! Errors of closed-loop evaluation; each names the file, flag or value at fault.

use std::path::PathBuf;

/// What can go wrong evaluating a policy.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A file could not be read or written.
    #[error("{}: {message}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// A file is not what it should be.
    #[error("{}: {message}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A request that cannot be carried out.
    #[error("{what} = {value}: {reason}")]
    Invalid {
        /// The flag or field.
        what: String,
        /// Its value.
        value: String,
        /// Why it is refused.
        reason: String,
    },
    /// A range flag (`--seeds`, `--episodes`) that cannot be read or is out of bounds.
    #[error("{flag} {text:?}: {reason}")]
    Range {
        /// The flag.
        flag: String,
        /// What was given.
        text: String,
        /// Why it is refused.
        reason: String,
    },
    /// Loading or running the policy failed.
    #[error(transparent)]
    Train(#[from] msfm_train::TrainError),
    /// Reading the demonstrations failed.
    #[error(transparent)]
    Data(#[from] msfm_data::DataError),
    /// The simulator's reference files failed.
    #[error(transparent)]
    Sim(#[from] msfm_sim::SimError),
}

impl EvalError {
    pub(crate) fn invalid(what: &str, value: impl ToString, reason: impl Into<String>) -> Self {
        Self::Invalid { what: what.into(), value: value.to_string(), reason: reason.into() }
    }

    pub(crate) fn io(path: &std::path::Path, e: impl std::fmt::Display) -> Self {
        Self::Io { path: path.to_path_buf(), message: e.to_string() }
    }
}
