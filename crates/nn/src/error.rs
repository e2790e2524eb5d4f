//! Errors of the network crate.

/// A network config that cannot be built.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum NnError {
    /// A config field out of range or inconsistent with another.
    #[error("model: {field} = {value} is invalid: {reason}")]
    Invalid {
        /// The config field.
        field: &'static str,
        /// Its value as written.
        value: String,
        /// What a valid value looks like.
        reason: String,
    },
}

pub(crate) fn invalid(
    field: &'static str,
    value: impl std::fmt::Debug,
    reason: impl Into<String>,
) -> NnError {
    NnError::Invalid { field, value: format!("{value:?}"), reason: reason.into() }
}
