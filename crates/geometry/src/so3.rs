//! The rotation group SO(3) embedded in R^{3×3} (the paper's Appendix A).
//!
//! Points off the group are ambient matrices `X`; `Π(X)` is the nearest proper rotation in the
//! Frobenius norm, the tangent space at `R` is `R·so(3)` and the normal space is `R·Sym(3)`.

use nalgebra::{Matrix3, Vector3};

use crate::error::GeometryError;

/// A 3×3 matrix in f64.
pub type Mat3 = Matrix3<f64>;

/// Below this rotation angle the exp/log maps switch to their Taylor expansions.
const SMALL_ANGLE: f64 = 1e-6;
/// Within this distance of π the log map reads the axis from the symmetric part.
const NEAR_PI: f64 = 1e-3;

/// `skew(B) = (B − Bᵀ)/2`.
pub fn skew(b: &Mat3) -> Mat3 {
    (b - b.transpose()) * 0.5
}

/// `sym(B) = (B + Bᵀ)/2`.
pub fn sym(b: &Mat3) -> Mat3 {
    (b + b.transpose()) * 0.5
}

/// The skew matrix `[ω]×` with `[ω]× v = ω × v`.
pub fn hat(omega: &Vector3<f64>) -> Mat3 {
    Mat3::new(0.0, -omega.z, omega.y, omega.z, 0.0, -omega.x, -omega.y, omega.x, 0.0)
}

/// Inverse of [`hat`] on the skew part of `m`.
pub fn vee(m: &Mat3) -> Vector3<f64> {
    Vector3::new(m[(2, 1)] - m[(1, 2)], m[(0, 2)] - m[(2, 0)], m[(1, 0)] - m[(0, 1)]) * 0.5
}

/// Nearest proper rotation `Π_SO(3)(X) = U diag(1, 1, det(UVᵀ)) Vᵀ` for `X = UΣVᵀ`.
///
/// The determinant fix flips the singular direction with the *smallest* singular value, which is
/// what makes the result the Frobenius-nearest rotation when `X` is (close to) a reflection.
/// Where `X` is rank deficient the nearest rotation is not unique; the SVD's choice is returned,
/// which is still a proper rotation. Non-finite input is an error, never a NaN rotation.
pub fn projx(x: &Mat3) -> Result<Mat3, GeometryError> {
    if x.iter().any(|v| !v.is_finite()) {
        return Err(GeometryError::NonFinite { what: "SO(3) projection input" });
    }
    let svd = x.svd(true, true);
    let (u, v_t) = match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => (u, v_t),
        _ => return Err(GeometryError::SvdFailed { rows: 3, cols: 3 }),
    };
    let mut u = u;
    if (u * v_t).determinant() < 0.0 {
        let smallest = svd.singular_values.imin();
        u.column_mut(smallest).neg_mut();
    }
    Ok(u * v_t)
}

/// Tangent projector at a rotation: `P_R(Z) = R skew(RᵀZ)`.
pub fn proju(r: &Mat3, z: &Mat3) -> Mat3 {
    r * skew(&(r.transpose() * z))
}

/// Normal projector at a rotation: `Q_R(Z) = R sym(RᵀZ)`.
pub fn normal_projection(r: &Mat3, z: &Mat3) -> Mat3 {
    r * sym(&(r.transpose() * z))
}

/// Matrix exponential of a skew matrix, by Rodrigues' formula
/// `e^Ω = I + (sin θ/θ) Ω + ((1 − cos θ)/θ²) Ω²` with `θ = ‖vee(Ω)‖`.
pub fn exp_skew(omega: &Mat3) -> Mat3 {
    let theta = vee(omega).norm();
    let omega2 = omega * omega;
    let (a, b) = if theta < SMALL_ANGLE {
        (1.0 - theta * theta / 6.0, 0.5 - theta * theta / 24.0)
    } else {
        (theta.sin() / theta, (1.0 - theta.cos()) / (theta * theta))
    };
    Mat3::identity() + omega * a + omega2 * b
}

/// Exponential map at `r`: `Exp_R(U) = R e^{RᵀU}` for a tangent `U = RΩ`.
pub fn expmap(r: &Mat3, u: &Mat3) -> Mat3 {
    r * exp_skew(&skew(&(r.transpose() * u)))
}

/// Principal logarithm of a rotation, a skew matrix with angle in `[0, π]`.
///
/// At angle π the logarithm is two-valued (±axis); the branch whose axis has a non-negative
/// component along the skew part of `R` is chosen, and where that part vanishes the axis is
/// taken with its largest component positive, so the result is deterministic.
pub fn log_rotation(r: &Mat3) -> Mat3 {
    let cos_theta = ((r.trace() - 1.0) * 0.5).clamp(-1.0, 1.0);
    let skew_part = vee(r); // = sin θ · axis
    // θ by atan2 of both parts, and sin θ as the skew part's own length: acos of the trace
    // loses digits near π (d acos/dx = 1/sin θ), and θ / sin(θ) of it was off by a relative
    // 1e-10 at 1.3 mrad short of π, where exp(log R) then missed R by 1.1e-9 (a case the
    // property test below found).
    let sin_theta = skew_part.norm();
    let theta = sin_theta.atan2(cos_theta);
    if theta < SMALL_ANGLE {
        // log R ≈ skew(R) (1 + θ²/6)
        return hat(&(skew_part * (1.0 + theta * theta / 6.0)));
    }
    if std::f64::consts::PI - theta > NEAR_PI {
        return hat(&(skew_part * (theta / sin_theta)));
    }
    // Near π, sin θ is tiny: read the axis from (R + Rᵀ)/2 = cos θ I + (1 − cos θ) n nᵀ.
    let nn = (sym(r) - Mat3::identity() * cos_theta) / (1.0 - cos_theta);
    let col = (0..3).max_by(|&a, &b| nn[(a, a)].total_cmp(&nn[(b, b)])).unwrap_or(0);
    let mut axis = nn.column(col).into_owned() / nn[(col, col)].max(f64::MIN_POSITIVE).sqrt();
    axis /= axis.norm();
    let alignment = axis.dot(&skew_part);
    if alignment < 0.0 || (alignment == 0.0 && axis[axis.iamax()] < 0.0) {
        axis = -axis;
    }
    hat(&(axis * theta))
}

/// Logarithm map at `r`: `Log_R(S) = R log(RᵀS)`, a tangent vector at `r`.
pub fn logmap(r: &Mat3, s: &Mat3) -> Mat3 {
    r * log_rotation(&(r.transpose() * s))
}

/// Geodesic distance `‖log(R₀ᵀR₁)‖_F / √2`, the rotation angle between the two rotations, as
/// `atan2(sin θ, cos θ)` from the skew and trace parts of `D = R₀ᵀR₁`: unlike `acos` of the
/// trace, it resolves angles of 1e-8 from matrices accurate to 1e-8.
pub fn geodesic_angle(r0: &Mat3, r1: &Mat3) -> f64 {
    let d = r0.transpose() * r1;
    vee(&d).norm().atan2((d.trace() - 1.0) * 0.5)
}

/// The rotation vector (axis · angle, angle in `[0, π]`) of a rotation matrix, through its unit
/// quaternion by Shepperd's method, which stays well conditioned at angles near π (where
/// the skew part of `R` vanishes).
pub fn rotation_vector(r: &Mat3) -> Vector3<f64> {
    let trace = r.trace();
    let diagonal = [r[(0, 0)], r[(1, 1)], r[(2, 2)]];
    // (w, x, y, z) from the largest of 1 + tr, 1 + 2R_ii − tr.
    let (w, x, y, z) = if trace >= diagonal.iter().copied().fold(f64::NEG_INFINITY, f64::max) {
        let s = (1.0 + trace).sqrt() * 2.0;
        (
            0.25 * s,
            (r[(2, 1)] - r[(1, 2)]) / s,
            (r[(0, 2)] - r[(2, 0)]) / s,
            (r[(1, 0)] - r[(0, 1)]) / s,
        )
    } else if diagonal[0] >= diagonal[1] && diagonal[0] >= diagonal[2] {
        let s = (1.0 + 2.0 * diagonal[0] - trace).sqrt() * 2.0;
        (
            (r[(2, 1)] - r[(1, 2)]) / s,
            0.25 * s,
            (r[(0, 1)] + r[(1, 0)]) / s,
            (r[(0, 2)] + r[(2, 0)]) / s,
        )
    } else if diagonal[1] >= diagonal[2] {
        let s = (1.0 + 2.0 * diagonal[1] - trace).sqrt() * 2.0;
        (
            (r[(0, 2)] - r[(2, 0)]) / s,
            (r[(0, 1)] + r[(1, 0)]) / s,
            0.25 * s,
            (r[(1, 2)] + r[(2, 1)]) / s,
        )
    } else {
        let s = (1.0 + 2.0 * diagonal[2] - trace).sqrt() * 2.0;
        (
            (r[(1, 0)] - r[(0, 1)]) / s,
            (r[(0, 2)] + r[(2, 0)]) / s,
            (r[(1, 2)] + r[(2, 1)]) / s,
            0.25 * s,
        )
    };
    // q and −q are the same rotation; w ≥ 0 gives the angle in [0, π].
    let sign = if w < 0.0 { -1.0 } else { 1.0 };
    let v = Vector3::new(x, y, z) * sign;
    let norm = v.norm();
    if norm < SMALL_ANGLE {
        return v * 2.0;
    }
    v * (2.0 * norm.atan2(w * sign) / norm)
}

/// The rotation matrix of a unit quaternion given as `(x, y, z, w)` (robosuite's order).
pub fn quaternion_xyzw_to_matrix(q: &[f64; 4]) -> Mat3 {
    let [x, y, z, w] = *q;
    let n = (x * x + y * y + z * z + w * w).sqrt();
    let (x, y, z, w) = (x / n, y / n, z / n, w / n);
    Mat3::new(
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - z * w),
        2.0 * (x * z + y * w),
        2.0 * (x * y + z * w),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - x * w),
        2.0 * (x * z - y * w),
        2.0 * (y * z + x * w),
        1.0 - 2.0 * (x * x + y * y),
    )
}

/// The Appendix A tubular path from an ambient source `X₀` to a target rotation `R₁`.
///
/// With `R₀ = Π(X₀)`, `S₀ = R₀ᵀ(X₀ − R₀)` (symmetric) and `Ω = log(R₀ᵀR₁)`:
/// base `R_t = R₀ e^{tΩ}`, normal part `r_t = q⊥(t) R₀ e^{tΩ/2} S₀ e^{tΩ/2}` and `X_t = R_t + r_t`.
#[derive(Clone, Debug)]
pub struct So3TubularPath {
    r0: Mat3,
    s0: Mat3,
    omega: Mat3,
}

impl So3TubularPath {
    /// Builds the path from an ambient source matrix and a target rotation.
    pub fn new(x0: &Mat3, r1: &Mat3) -> Result<Self, GeometryError> {
        let r0 = projx(x0)?;
        let s0 = sym(&(r0.transpose() * (x0 - r0)));
        let omega = log_rotation(&(r0.transpose() * r1));
        Ok(Self { r0, s0, omega })
    }

    /// The projected source rotation `R₀`.
    pub fn r0(&self) -> &Mat3 {
        &self.r0
    }

    /// The initial normal offset in the body frame, `S₀ = R₀ᵀ(X₀ − R₀)`.
    pub fn s0(&self) -> &Mat3 {
        &self.s0
    }

    /// Base point on the geodesic, `R_t = R₀ e^{tΩ}`.
    pub fn base(&self, t: f64) -> Mat3 {
        self.r0 * exp_skew(&(self.omega * t))
    }

    /// Point and analytic velocity `(X_t, U_t = Ẋ_t)` given `q⊥(t)` and its derivative, with the
    /// normal offset `r_t = q⊥(t) R₀ e^{tΩ/2} S₀ e^{tΩ/2}` (Appendix A, eq. so3_normal_path).
    ///
    /// `U_t = R_tΩ + q̇⊥ R₀ E S₀ E + q⊥ R₀ (Ω E S₀ E + E S₀ E Ω)/2` with `E = e^{tΩ/2}`, using that
    /// `Ω` commutes with its own exponential.
    pub fn point_and_velocity(&self, t: f64, q_perp: f64, dq_perp: f64) -> (Mat3, Mat3) {
        let base = self.base(t);
        let half = exp_skew(&(self.omega * (0.5 * t)));
        let core = half * self.s0 * half;
        let x_t = base + self.r0 * core * q_perp;
        let u_t = base * self.omega
            + self.r0 * core * dq_perp
            + self.r0 * (self.omega * core + core * self.omega) * (0.5 * q_perp);
        (x_t, u_t)
    }
}

/// Row-major flattening of a 3×3 matrix into the 9-vector layout used by ambient states.
pub fn to_row_major(m: &Mat3) -> [f64; 9] {
    let mut out = [0.0; 9];
    for i in 0..3 {
        for j in 0..3 {
            out[3 * i + j] = m[(i, j)];
        }
    }
    out
}

/// Inverse of [`to_row_major`].
pub fn from_row_major(v: &[f64]) -> Mat3 {
    Mat3::from_fn(|i, j| v[3 * i + j])
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn matrix() -> impl Strategy<Value = Mat3> {
        proptest::array::uniform9(-2.0f64..2.0).prop_map(|a| from_row_major(&a))
    }

    fn rotation() -> impl Strategy<Value = Mat3> {
        proptest::array::uniform3(-3.0f64..3.0).prop_map(|w| exp_skew(&hat(&Vector3::from(w))))
    }

    fn is_rotation(r: &Mat3) -> bool {
        (r.transpose() * r - Mat3::identity()).norm() < 1e-10
            && (r.determinant() - 1.0).abs() < 1e-10
    }

    #[test]
    fn reflection_projects_to_proper_rotation() {
        let reflection = Mat3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        let r = projx(&(reflection * 0.9)).unwrap();
        assert!(is_rotation(&r));
        // Nearest rotation to diag(.9,.9,-.9) flips the smallest (here: tied) direction.
        assert!((r.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn degenerate_inputs_still_give_rotations() {
        for x in [Mat3::zeros(), Mat3::from_diagonal(&Vector3::new(1.0, 0.0, 0.0))] {
            assert!(is_rotation(&projx(&x).unwrap()));
        }
        assert!(projx(&Mat3::from_element(f64::NAN)).is_err());
    }

    #[test]
    fn log_at_pi_is_deterministic_and_inverts_exp() {
        for axis in [Vector3::x(), Vector3::y(), Vector3::new(1.0, 1.0, 0.0).normalize()] {
            let r = exp_skew(&hat(&(axis * std::f64::consts::PI)));
            let back = exp_skew(&log_rotation(&r));
            assert!((back - r).norm() < 1e-9, "{back} vs {r}");
            let angle = vee(&log_rotation(&r)).norm();
            assert!((angle - std::f64::consts::PI).abs() < 1e-9);
        }
    }

    #[test]
    fn rotation_vectors_near_pi_and_quaternions_round_trip() {
        for (axis, angle) in [
            (Vector3::new(1.0, 1.0, 0.0).normalize(), 3.09),
            (Vector3::z(), std::f64::consts::PI - 1e-9),
        ] {
            let r = exp_skew(&hat(&(axis * angle)));
            let back = exp_skew(&hat(&rotation_vector(&r)));
            assert!((back - r).norm() < 1e-12, "{back} vs {r}");
            assert!((rotation_vector(&r).norm() - angle).abs() < 1e-9);
        }
        // Rz(−90°) as robosuite's xyzw quaternion.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let c = quaternion_xyzw_to_matrix(&[0.0, 0.0, -h, h]);
        assert!((c - Mat3::new(0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0)).norm() < 1e-15);
        // A 1e-8 rad rotation is resolved, not rounded to ~1e-4 as acos of the trace would be.
        let tiny = exp_skew(&hat(&Vector3::new(1e-8, 0.0, 0.0)));
        assert!((geodesic_angle(&Mat3::identity(), &tiny) - 1e-8).abs() < 1e-15);
    }

    proptest! {
        #[test]
        fn rotation_vector_inverts_the_exponential(w in proptest::array::uniform3(-1.8f64..1.8)) {
            let r = exp_skew(&hat(&Vector3::from(w)));
            let back = exp_skew(&hat(&rotation_vector(&r)));
            prop_assert!((back - r).norm() < 1e-10);
        }

        #[test]
        fn projection_is_rotation_and_idempotent(x in matrix()) {
            let r = projx(&x).unwrap();
            prop_assert!(is_rotation(&r));
            prop_assert!((projx(&r).unwrap() - r).norm() < 1e-9);
        }

        #[test]
        fn projectors_are_complementary_and_orthogonal(r in rotation(), z in matrix()) {
            let p = proju(&r, &z);
            let q = normal_projection(&r, &z);
            prop_assert!((p + q - z).norm() < 1e-12);
            prop_assert!((proju(&r, &p) - p).norm() < 1e-12);
            prop_assert!(proju(&r, &q).norm() < 1e-12);
            prop_assert!(p.dot(&q).abs() < 1e-12);
        }

        #[test]
        fn residual_is_normal(x in matrix()) {
            let r = projx(&x).unwrap();
            let off = x - r;
            prop_assert!((normal_projection(&r, &off) - off).norm() < 1e-9);
        }

        #[test]
        fn log_inverts_exp(w in proptest::array::uniform3(-1.8f64..1.8)) {
            let omega = hat(&Vector3::from(w));
            let r = exp_skew(&omega);
            prop_assert!((log_rotation(&r) - omega).norm() < 1e-9);
            let base = exp_skew(&hat(&Vector3::new(0.3, -0.2, 0.5)));
            let u = base * omega;
            prop_assert!((logmap(&base, &expmap(&base, &u)) - u).norm() < 1e-9);
        }

        #[test]
        fn tubular_path_is_compatible(x0 in matrix(), r1 in rotation(), t in 0.0f64..0.999) {
            let path = So3TubularPath::new(&x0, &r1).unwrap();
            // Schedule α = 1/(1 − t): q⊥ = 1 − t, q̇⊥ = −1.
            let (q, dq, alpha) = (1.0 - t, -1.0, 1.0 / (1.0 - t));
            let (x_t, u_t) = path.point_and_velocity(t, q, dq);
            let base = path.base(t);
            let r_t = x_t - base;
            prop_assert!((normal_projection(&base, &r_t) - r_t).norm() < 1e-9);
            prop_assert!((r_t.norm() - q * path.s0().norm()).abs() < 1e-9);
            prop_assert!((normal_projection(&base, &u_t) + r_t * alpha).norm() < 1e-9 * alpha.max(1.0));
            // The path ends on the target.
            let (x_end, _) = path.point_and_velocity(1.0, 0.0, dq);
            prop_assert!((x_end - r1).norm() < 1e-9);
        }

        #[test]
        fn tubular_velocity_matches_finite_differences(x0 in matrix(), r1 in rotation(), t in 0.05f64..0.9) {
            let path = So3TubularPath::new(&x0, &r1).unwrap();
            let (alpha0, beta) = (0.5, 1.5);
            let q = |s: f64| (-alpha0 * s).exp() * (1.0 - s).powf(beta);
            let dq = |s: f64| -(alpha0 + beta / (1.0 - s)) * q(s);
            let h = 1e-5;
            let (_, u_t) = path.point_and_velocity(t, q(t), dq(t));
            let (xp, _) = path.point_and_velocity(t + h, q(t + h), dq(t + h));
            let (xm, _) = path.point_and_velocity(t - h, q(t - h), dq(t - h));
            let fd = (xp - xm) / (2.0 * h);
            prop_assert!((fd - u_t).norm() < 1e-6 * (1.0 + u_t.norm()), "fd {fd} vs {u_t}");
        }
    }
}
