//! Errors of serving; each names what failed.

/// What can go wrong starting or running the server.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// A socket, thread or runtime failed.
    #[error("{what}: {message}")]
    Io {
        /// What failed (the address, the listener, the planner).
        what: String,
        /// The OS message.
        message: String,
    },
    /// The policy could not be loaded.
    #[error(transparent)]
    Train(#[from] msfm_train::TrainError),
}
