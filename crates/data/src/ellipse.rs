//! The ellipse experiment's data (Appendix E): uniformly spaced angles on an arc of the ellipse
//! `(2 cos φ, sin φ)`.

use crate::error::DataError;
use crate::targets::TargetSet;

/// Which arc, and how densely it is sampled (`[data] kind = "ellipse"` in a config; absent keys
/// take the paper's values).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EllipseConfig {
    /// Number of points.
    pub count: usize,
    /// First angle (included).
    pub phi_start: f64,
    /// Last angle (excluded).
    pub phi_end: f64,
}

impl Default for EllipseConfig {
    /// The paper's arc: 800 angles on `[−3π/4, π/2)`.
    fn default() -> Self {
        Self {
            count: 800,
            phi_start: -0.75 * std::f64::consts::PI,
            phi_end: 0.5 * std::f64::consts::PI,
        }
    }
}

impl EllipseConfig {
    /// The points `(2 cos φ_k, sin φ_k)`, `φ_k = φ_start + k(φ_end − φ_start)/count`.
    pub fn generate(&self) -> Result<TargetSet, DataError> {
        if self.count < 2 {
            return Err(DataError::Invalid {
                field: "data.count",
                value: self.count.to_string(),
                reason: "need at least 2 points",
            });
        }
        if self.phi_end <= self.phi_start
            || !self.phi_start.is_finite()
            || !self.phi_end.is_finite()
        {
            return Err(DataError::Invalid {
                field: "data.phi_end",
                value: self.phi_end.to_string(),
                reason: "must be finite and greater than data.phi_start",
            });
        }
        let step = (self.phi_end - self.phi_start) / self.count as f64;
        let targets = (0..self.count)
            .flat_map(|k| {
                let phi = self.phi_start + k as f64 * step;
                [2.0 * phi.cos(), phi.sin()]
            })
            .collect();
        Ok(TargetSet { dim: 2, targets, conditions: Vec::new(), cond_dim: 0, mask: Vec::new() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_arc_matches_the_paper() {
        let set = EllipseConfig::default().generate().unwrap();
        assert_eq!(set.len(), 800);
        let first = set.target(0);
        assert!((first[0] - 2.0 * (-0.75 * std::f64::consts::PI).cos()).abs() < 1e-15);
        for i in 0..set.len() {
            let z = set.target(i);
            assert!(((z[0] / 2.0).powi(2) + z[1].powi(2) - 1.0).abs() < 1e-12);
        }
        // The end angle π/2 is excluded.
        assert!(set.target(799)[1] < 1.0);
    }

    #[test]
    fn bad_arcs_are_rejected() {
        let bad = EllipseConfig { phi_end: -3.0, ..EllipseConfig::default() };
        assert!(bad.generate().unwrap_err().to_string().contains("data.phi_end"));
    }
}
