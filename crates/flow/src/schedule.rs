//! The contraction schedule of Section 4.4, the log-time change of variables (Appendix D) and
//! the time variable a solver's uniform grid is laid in.

use crate::error::FlowError;

/// `α(t) = α₀ + β/(1 − t)` with `α₀ ≥ 0`, `β > 0`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ContractionSchedule {
    /// Constant rate `α₀`.
    pub alpha0: f64,
    /// Singular rate `β`.
    pub beta: f64,
}

impl ContractionSchedule {
    /// Validated schedule.
    pub fn new(alpha0: f64, beta: f64) -> Result<Self, FlowError> {
        if !(alpha0 >= 0.0 && alpha0.is_finite()) {
            return Err(FlowError::Schedule { name: "alpha0", value: alpha0 });
        }
        if !(beta > 0.0 && beta.is_finite()) {
            return Err(FlowError::Schedule { name: "beta", value: beta });
        }
        Ok(Self { alpha0, beta })
    }

    /// `α(t) = α₀ + β/(1 − t)` (eq. singular_schedule).
    pub fn alpha(&self, t: f64) -> f64 {
        self.alpha0 + self.beta / (1.0 - t)
    }

    /// `q⊥(t) = exp(−∫₀ᵗ α) = e^{−α₀t}(1 − t)^β`.
    pub fn q_perp(&self, t: f64) -> f64 {
        (-self.alpha0 * t).exp() * (1.0 - t).powf(self.beta)
    }

    /// `q̇⊥(t) = −α(t) q⊥(t) = −e^{−α₀t}(α₀(1 − t) + β)(1 − t)^{β−1}`, bounded form near `t = 1`.
    pub fn dq_perp(&self, t: f64) -> f64 {
        -(-self.alpha0 * t).exp()
            * (self.alpha0 * (1.0 - t) + self.beta)
            * (1.0 - t).powf(self.beta - 1.0)
    }

    /// `α(t) q⊥(t)`, the normal target speed factor of the affine path, bounded near `t = 1`.
    pub fn alpha_q_perp(&self, t: f64) -> f64 {
        -self.dq_perp(t)
    }

    /// `(1 − t) α(t) = α₀ e^{−τ} + β` at log time `τ` (Appendix D): bounded for all `τ`.
    pub fn scaled_alpha(&self, tau: f64) -> f64 {
        self.alpha0 * (-tau).exp() + self.beta
    }
}

/// Log time `τ = −log(1 − t)`.
pub fn log_time(t: f64) -> f64 {
    -(-t).ln_1p()
}

/// Flow time `t = 1 − e^{−τ}` from log time.
pub fn time_from_log(tau: f64) -> f64 {
    -(-tau).exp_m1()
}

/// Which time variable the uniform grid is laid in.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TimeGrid {
    /// Uniform steps in `t` from 0 to `end`.
    Flow {
        /// Final flow time (1 for FM).
        end: f64,
    },
    /// Uniform steps in `τ` from 0 to `−log δ`, i.e. `t` from 0 to `1 − δ`.
    Log {
        /// Terminal gap `δ`.
        delta: f64,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn q_perp_solves_its_ode() {
        let s = ContractionSchedule::new(0.7, 1.3).unwrap();
        for t in [0.0, 0.2, 0.5, 0.9, 0.999] {
            let h = 1e-6;
            let fd =
                (s.q_perp(t + h) - s.q_perp(t - h.min(t.max(1e-12)))) / (h + h.min(t.max(1e-12)));
            assert!((fd - s.dq_perp(t)).abs() < 1e-4 * (1.0 + s.dq_perp(t).abs()));
            assert!((s.dq_perp(t) + s.alpha(t) * s.q_perp(t)).abs() < 1e-9);
            let tau = log_time(t);
            assert!((time_from_log(tau) - t).abs() < 1e-15);
            assert!((s.scaled_alpha(tau) - (1.0 - t) * s.alpha(t)).abs() < 1e-9);
        }
        assert_eq!(s.q_perp(0.0), 1.0);
    }

    #[test]
    fn invalid_parameters_are_rejected() {
        assert!(ContractionSchedule::new(-1.0, 1.0).is_err());
        assert!(ContractionSchedule::new(0.0, 0.0).is_err());
        assert!(ContractionSchedule::new(f64::NAN, 1.0).is_err());
    }
}
