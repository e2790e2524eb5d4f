//! Conditional training paths: given `(x₀, x₁, t)` each returns `(x_t, u_t)` with `u_t = ẋ_t`.
//!
//! Paths run on the host in f64, batched over rows of dimension `n`, because the sampled
//! `(x₀, x₁, t)` come from the host RNG and the SO(3) path needs an SVD per block.

use msfm_geometry::so3::{self, So3TubularPath};
use serde::{Deserialize, Serialize};

use crate::error::FlowError;
use crate::schedule::ContractionSchedule;

/// A batch of path points and target velocities, `rows × n` each.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PathSample {
    /// `x_t`.
    pub xt: Vec<f64>,
    /// `u_t = ẋ_t`.
    pub ut: Vec<f64>,
}

/// Which conditional path supplies the regression targets (`path.kind` in a config).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrainingPath {
    /// `x_t = (1 − t)x₀ + t x₁`, `u_t = x₁ − x₀` (the FM baseline, and MSFM's linear special case).
    Linear,
    /// The affine-compatible path for a fixed proxy containing `x₁` (eq. affine_compatible_path).
    AffineProxy,
    /// The SO(3) tubular path on each rotation block of the geometry (Appendix A), linear
    /// elsewhere.
    So3Tubular,
}

fn check(what: &'static str, expected: usize, got: usize) -> Result<(), FlowError> {
    if expected == got { Ok(()) } else { Err(FlowError::Shape { what, expected, got }) }
}

/// `x_t = (1 − t)x₀ + t x₁`, `u_t = x₁ − x₀`, one `t` per row.
pub fn linear_path(x0: &[f64], x1: &[f64], t: &[f64], dim: usize) -> Result<PathSample, FlowError> {
    check("x1", x0.len(), x1.len())?;
    check("t", x0.len() / dim.max(1), t.len())?;
    let mut sample = PathSample::default();
    for ((a, b), &ti) in x0.chunks(dim).zip(x1.chunks(dim)).zip(t) {
        for (&p, &q) in a.iter().zip(b) {
            sample.xt.push((1.0 - ti) * p + ti * q);
            sample.ut.push(q - p);
        }
    }
    Ok(sample)
}

/// For a fixed proxy with tangent projector `P_i` containing `x₁`: `s₀ = P_i(x₀ − x₁)`,
/// `r₀ = Q_i(x₀ − x₁)`, `x_t = x₁ + (1 − t)s₀ + q⊥(t)r₀` and `u_t = −s₀ − α(t)q⊥(t)r₀`.
///
/// `projectors` holds one row-major `n × n` projector per row.
pub fn affine_proxy_path(
    x0: &[f64],
    x1: &[f64],
    t: &[f64],
    projectors: &[f64],
    dim: usize,
    schedule: &ContractionSchedule,
) -> Result<PathSample, FlowError> {
    check("x1", x0.len(), x1.len())?;
    let rows = x0.len() / dim.max(1);
    check("t", rows, t.len())?;
    check("projectors", rows * dim * dim, projectors.len())?;
    let mut sample = PathSample::default();
    for row in 0..rows {
        let a = &x0[row * dim..(row + 1) * dim];
        let b = &x1[row * dim..(row + 1) * dim];
        let p = &projectors[row * dim * dim..(row + 1) * dim * dim];
        let diff: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
        let (q, aq) = (schedule.q_perp(t[row]), schedule.alpha_q_perp(t[row]));
        for i in 0..dim {
            let s0: f64 = (0..dim).map(|j| p[i * dim + j] * diff[j]).sum();
            let r0 = diff[i] - s0;
            sample.xt.push(b[i] + (1.0 - t[row]) * s0 + q * r0);
            sample.ut.push(-s0 - aq * r0);
        }
    }
    Ok(sample)
}

/// The Appendix A path on every rotation block (target blocks must be rotations), linear on the
/// remaining coordinates.
pub fn so3_tubular_path(
    x0: &[f64],
    x1: &[f64],
    t: &[f64],
    offsets: &[usize],
    dim: usize,
    schedule: &ContractionSchedule,
) -> Result<PathSample, FlowError> {
    let mut sample = linear_path(x0, x1, t, dim)?;
    for (row, &ti) in t.iter().enumerate() {
        for &offset in offsets {
            let at = row * dim + offset;
            let source = so3::from_row_major(&x0[at..at + 9]);
            let target = so3::from_row_major(&x1[at..at + 9]);
            let path = So3TubularPath::new(&source, &target)?;
            let (xt, ut) = path.point_and_velocity(ti, schedule.q_perp(ti), schedule.dq_perp(ti));
            sample.xt[at..at + 9].copy_from_slice(&so3::to_row_major(&xt));
            sample.ut[at..at + 9].copy_from_slice(&so3::to_row_major(&ut));
        }
    }
    Ok(sample)
}

/// What a path needs of the geometry besides `(x₀, x₁, t)`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PathGeometry<'a> {
    /// One row-major `n × n` tangent projector of each target's proxy
    /// ([`TrainingPath::AffineProxy`]).
    pub target_projectors: Option<&'a [f64]>,
    /// Where each row-major 3×3 rotation block starts within a row ([`TrainingPath::So3Tubular`]).
    pub rotation_offsets: &'a [usize],
}

impl TrainingPath {
    /// Samples the path with what it needs of the geometry.
    pub fn sample(
        &self,
        x0: &[f64],
        x1: &[f64],
        t: &[f64],
        dim: usize,
        schedule: &ContractionSchedule,
        geometry: PathGeometry<'_>,
    ) -> Result<PathSample, FlowError> {
        match self {
            Self::Linear => linear_path(x0, x1, t, dim),
            Self::AffineProxy => {
                let projectors = geometry.target_projectors.ok_or(FlowError::Shape {
                    what: "target projectors of the affine proxy path",
                    expected: x0.len() * dim,
                    got: 0,
                })?;
                affine_proxy_path(x0, x1, t, projectors, dim, schedule)
            }
            Self::So3Tubular => {
                so3_tubular_path(x0, x1, t, geometry.rotation_offsets, dim, schedule)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn affine_path_reduces_to_linear_for_unit_beta() {
        let schedule = ContractionSchedule::new(0.0, 1.0).unwrap();
        let p = [1.0, 0.0, 0.0, 0.0];
        let (x0, x1, t) = ([0.3, -1.2, 2.0, 0.5], [1.0, 0.5, -1.0, 0.25], [0.3, 0.8]);
        let a = affine_proxy_path(&x0, &x1, &t, &[p, p].concat(), 2, &schedule).unwrap();
        let l = linear_path(&x0, &x1, &t, 2).unwrap();
        for (x, y) in a.xt.iter().chain(&a.ut).zip(l.xt.iter().chain(&l.ut)) {
            assert!((x - y).abs() < 1e-12);
        }
    }

    #[test]
    fn affine_path_velocity_matches_finite_differences() {
        let schedule = ContractionSchedule::new(0.5, 2.0).unwrap();
        let s = 0.6f64.sqrt();
        let c = 0.4f64.sqrt();
        let p = [s * s, s * c, c * s, c * c];
        let (x0, x1) = ([0.3, -1.2], [1.0, 0.5]);
        let h = 1e-6;
        for t in [0.1, 0.5, 0.9] {
            let at = |tt: f64| affine_proxy_path(&x0, &x1, &[tt], &p, 2, &schedule).unwrap();
            let (plus, minus, mid) = (at(t + h), at(t - h), at(t));
            for i in 0..2 {
                let fd = (plus.xt[i] - minus.xt[i]) / (2.0 * h);
                assert!((fd - mid.ut[i]).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn mismatched_lengths_are_errors() {
        assert!(linear_path(&[0.0; 4], &[0.0; 2], &[0.5, 0.5], 2).is_err());
        assert!(
            TrainingPath::AffineProxy
                .sample(
                    &[0.0; 2],
                    &[0.0; 2],
                    &[0.5],
                    2,
                    &ContractionSchedule::new(0.0, 1.0).unwrap(),
                    PathGeometry::default()
                )
                .is_err()
        );
    }
}
