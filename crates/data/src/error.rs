//! Errors of the data crate.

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
}
