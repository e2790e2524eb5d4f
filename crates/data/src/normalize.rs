//! Min-max normalisation to `[-1, 1]`, fitted on training rows only.
//!
//! The rule: each *feature* gets `x̂ = 2(x − low)/(high − low) − 1` with `low`/`high` the
//! training minimum and maximum of that feature. A row's value `j` belongs to feature
//! `j mod period`, so the eight steps of a Push-T horizon share the pusher's x and y scales.
//! Features listed as `fixed` keep `low = −1, high = 1` (the identity): `cos θ` and `sin θ` are
//! already in range and their joint geometry must not be distorted. A feature that is constant
//! on the training split carries no information there; it is centred with unit scale
//! (`low = v − 1, high = v + 1`, so `x̂ = x − v`) rather than divided by zero.

use serde::{Deserialize, Serialize};

use crate::error::DataError;

/// Per-feature affine map to `[-1, 1]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MinMax {
    /// Training minimum per feature.
    pub low: Vec<f64>,
    /// Training maximum per feature.
    pub high: Vec<f64>,
}

impl MinMax {
    /// Fits `period` features on `rows` (flattened), leaving the `fixed` features as identity.
    pub fn fit(
        rows: &[f64],
        period: usize,
        fixed: &[usize],
        what: &'static str,
    ) -> Result<Self, DataError> {
        let mut low = vec![f64::INFINITY; period];
        let mut high = vec![f64::NEG_INFINITY; period];
        for (j, &v) in rows.iter().enumerate() {
            let f = j % period;
            low[f] = low[f].min(v);
            high[f] = high[f].max(v);
        }
        for f in 0..period {
            if fixed.contains(&f) {
                (low[f], high[f]) = (-1.0, 1.0);
            } else if !(low[f].is_finite() && high[f].is_finite()) {
                return Err(DataError::Invalid {
                    field: what,
                    value: format!("feature {f}: min {} max {}", low[f], high[f]),
                    reason: "needs finite values on the training split to normalise",
                });
            } else if high[f] == low[f] {
                (low[f], high[f]) = (low[f] - 1.0, high[f] + 1.0);
            }
        }
        Ok(Self { low, high })
    }

    /// Normalises rows in place.
    pub fn apply(&self, rows: &mut [f64]) {
        let period = self.low.len();
        for (j, v) in rows.iter_mut().enumerate() {
            let f = j % period;
            *v = 2.0 * (*v - self.low[f]) / (self.high[f] - self.low[f]) - 1.0;
        }
    }

    /// Maps normalised rows back to raw units in place.
    pub fn invert(&self, rows: &mut [f64]) {
        let period = self.low.len();
        for (j, v) in rows.iter_mut().enumerate() {
            let f = j % period;
            *v = (*v + 1.0) * 0.5 * (self.high[f] - self.low[f]) + self.low[f];
        }
    }
}

/// The normalisation of a conditioned dataset: one map for the targets, one for the conditions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    /// Target features (Push-T: pusher x and y).
    pub target: MinMax,
    /// Condition features (Push-T: agent x, y, block x, y; cos and sin fixed).
    pub condition: MinMax,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fitted_rows_span_minus_one_to_one_and_invert_exactly() {
        let rows = vec![0.0, 10.0, 512.0, 20.0, 256.0, 15.0];
        let scale = MinMax::fit(&rows, 2, &[], "t").unwrap();
        let mut normalised = rows.clone();
        scale.apply(&mut normalised);
        assert_eq!(normalised, vec![-1.0, -1.0, 1.0, 1.0, 0.0, 0.0]);
        scale.invert(&mut normalised);
        assert_eq!(normalised, rows);
        let fixed = MinMax::fit(&[0.5, 3.0, -0.5, 4.0], 2, &[0], "c").unwrap();
        assert_eq!((fixed.low[0], fixed.high[0]), (-1.0, 1.0));
        let mut constant = vec![4.0, 4.0, 5.0];
        MinMax::fit(&constant[..2], 1, &[], "c").unwrap().apply(&mut constant);
        assert_eq!(constant, vec![0.0, 0.0, 1.0], "a constant feature is centred, unit scale");
        let err = MinMax::fit(&[], 1, &[], "data.targets").unwrap_err().to_string();
        assert!(err.contains("data.targets") && err.contains("feature 0"), "{err}");
    }
}
