//! The analytic ellipse `(z₁/2)² + z₂² = 1` of the paper's synthetic experiment, used only to
//! evaluate generated samples (the model never sees it).

/// The analytic ellipse residual `|(z₁/2)² + z₂² − 1|` (Appendix E).
pub fn ellipse_residual(z: &[f64]) -> f64 {
    ((z[0] / 2.0).powi(2) + z[1].powi(2) - 1.0).abs()
}

/// Point `(2 cos φ, sin φ)` on the ellipse.
pub fn ellipse_point(phi: f64) -> [f64; 2] {
    [2.0 * phi.cos(), phi.sin()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_on_the_ellipse_have_zero_residual() {
        for phi in [-2.0, 0.0, 0.7, 1.5] {
            assert!(ellipse_residual(&ellipse_point(phi)) < 1e-15);
        }
        assert!((ellipse_residual(&[0.0, 0.0]) - 1.0).abs() < 1e-15);
    }
}
