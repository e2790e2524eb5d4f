//! The small rules config values are checked by, and the limits on sizes; each refusal names
//! the key, the value and the rule.

use crate::error::TrainError;

pub(crate) fn invalid(key: &str, value: impl ToString, reason: &str) -> TrainError {
    TrainError::Config {
        key: key.to_string(),
        value: value.to_string(),
        reason: reason.to_string(),
    }
}

pub(crate) fn positive(key: &str, v: f64) -> Result<(), TrainError> {
    if v > 0.0 && v.is_finite() {
        Ok(())
    } else {
        Err(invalid(key, v, "must be positive and finite"))
    }
}

pub(crate) fn nonzero(key: &str, v: usize) -> Result<(), TrainError> {
    if v > 0 { Ok(()) } else { Err(invalid(key, v, "must be at least 1")) }
}

/// The largest layer width, time width or horizon a config may ask for: 64 times the widest
/// preset, and small enough that no product of two such sizes can overflow.
pub const SHAPE_LIMIT: usize = 1 << 16;

/// The most solver steps per plan (`sample.steps`, `msfm sample --steps`).
pub const STEPS_LIMIT: usize = 1 << 20;

/// The most Gaussian draws per scored example.
pub(crate) const DRAWS_LIMIT: usize = 1 << 10;

pub(crate) fn at_most(key: &str, v: usize, limit: usize) -> Result<(), TrainError> {
    if v <= limit { Ok(()) } else { Err(invalid(key, v, &format!("must be at most {limit}"))) }
}

pub(crate) fn nonneg(key: &str, v: f64) -> Result<(), TrainError> {
    if v >= 0.0 && v.is_finite() { Ok(()) } else { Err(invalid(key, v, "must be >= 0 and finite")) }
}
