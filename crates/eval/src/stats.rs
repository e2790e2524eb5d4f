//! Interval estimates of closed-loop results.

/// The 97.5 % quantile of the standard normal distribution.
const NORMAL_975: f64 = 1.959_963_984_540_054;

/// The Wilson score interval of `k` successes in `n` at 95 %.
pub fn wilson(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (p, n, z) = (k as f64 / n as f64, n as f64, NORMAL_975);
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    // At k = 0 or k = n the bound is exactly 0 or 1; rounding would leave 1e-17.
    let low = if k == 0 { 0.0 } else { (centre - half).max(0.0) };
    let high = if k as f64 == n { 1.0 } else { (centre + half).min(1.0) };
    (low, high)
}

/// The mean of `values` with its 95 % interval `mean ± t·s/√n`: Student's t with `n − 1`
/// degrees of freedom and the sample standard deviation, so that three seeds get the wide
/// interval three values deserve (t = 4.30, not 1.96). One value gives a zero-width interval,
/// none a NaN mean.
pub fn mean_interval(values: &[f64]) -> (f64, (f64, f64)) {
    let n = values.len();
    let mean = values.iter().sum::<f64>() / n.max(1) as f64;
    let sd =
        (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n.max(2) - 1) as f64).sqrt();
    let half = if n < 2 { 0.0 } else { student_t_975(n - 1) * sd / (n as f64).sqrt() };
    (if n == 0 { f64::NAN } else { mean }, (mean - half, mean + half))
}

/// The 97.5 % quantile of Student's t with `df ≥ 1` degrees of freedom: tabulated to 30, then
/// the Cornish–Fisher expansion about the normal quantile (within 1e-4 beyond 30).
pub fn student_t_975(df: usize) -> f64 {
    const TABLE: [f64; 30] = [
        12.706_205, 4.302_653, 3.182_446, 2.776_445, 2.570_582, 2.446_912, 2.364_624, 2.306_004,
        2.262_157, 2.228_139, 2.200_985, 2.178_813, 2.160_369, 2.144_787, 2.131_450, 2.119_905,
        2.109_816, 2.100_922, 2.093_024, 2.085_963, 2.079_614, 2.073_873, 2.068_658, 2.063_899,
        2.059_539, 2.055_529, 2.051_831, 2.048_407, 2.045_230, 2.042_272,
    ];
    if (1..=30).contains(&df) {
        return TABLE[df - 1];
    }
    let (z, v) = (NORMAL_975, df as f64);
    z + (z.powi(3) + z) / (4.0 * v)
        + (5.0 * z.powi(5) + 16.0 * z.powi(3) + 3.0 * z) / (96.0 * v * v)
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
    fn t_quantiles_match_the_tables_and_approach_the_normal() {
        // t(0.975) at 40, 60 and 120 degrees of freedom from standard tables.
        for (df, t) in [(40, 2.021_075), (60, 2.000_298), (120, 1.979_930)] {
            assert!((student_t_975(df) - t).abs() < 1e-4, "df {df}: {}", student_t_975(df));
        }
        assert!((student_t_975(30) - student_t_975(31)) > 0.0 && student_t_975(31) - 2.04 < 1e-3);
        assert!((student_t_975(100_000) - 1.959_964).abs() < 1e-4);
    }

    #[test]
    fn mean_interval_uses_the_sample_deviation() {
        let (mean, (low, high)) = mean_interval(&[1.0, 2.0, 3.0]);
        assert_eq!(mean, 2.0);
        assert!(
            (high - mean - 4.302_653 / 3f64.sqrt()).abs() < 1e-12
                && (mean - low - (high - mean)).abs() < 1e-12
        );
        assert_eq!(mean_interval(&[0.4]), (0.4, (0.4, 0.4)));
        assert!(mean_interval(&[]).0.is_nan());
    }
}
