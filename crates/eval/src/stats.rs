//! Interval estimates of closed-loop results.

/// The Wilson score interval of `k` successes in `n` at 95 %.
pub fn wilson(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (p, n, z) = (k as f64 / n as f64, n as f64, 1.959_963_984_540_054);
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    // At k = 0 or k = n the bound is exactly 0 or 1; rounding would leave 1e-17.
    let low = if k == 0 { 0.0 } else { (centre - half).max(0.0) };
    let high = if k as f64 == n { 1.0 } else { (centre + half).min(1.0) };
    (low, high)
}

/// The mean of `values` with its normal 95 % interval `mean ± 1.96 s/√n` (sample standard
/// deviation; one value gives a zero-width interval, none a NaN mean).
pub fn mean_interval(values: &[f64]) -> (f64, (f64, f64)) {
    let n = values.len();
    let mean = values.iter().sum::<f64>() / n.max(1) as f64;
    let sd = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n.max(2) - 1) as f64).sqrt();
    let half = 1.96 * sd / (n.max(1) as f64).sqrt();
    (if n == 0 { f64::NAN } else { mean }, (mean - half, mean + half))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_interval_matches_known_values() {
        let (low, high) = wilson(37, 50);
        assert!((low - 0.6045).abs() < 1e-4 && (high - 0.8413).abs() < 1e-4, "{low} {high}");
        assert_eq!(wilson(0, 10).0, 0.0);
        assert_eq!(wilson(10, 10).1, 1.0);
    }

    #[test]
    fn mean_interval_uses_the_sample_deviation() {
        let (mean, (low, high)) = mean_interval(&[1.0, 2.0, 3.0]);
        assert_eq!(mean, 2.0);
        assert!((high - mean - 1.96 / 3f64.sqrt()).abs() < 1e-12 && (mean - low - (high - mean)).abs() < 1e-12);
        assert!(mean_interval(&[]).0.is_nan());
    }
}
