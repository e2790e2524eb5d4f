//! The unified notation of the paper's "Algorithms" subsection: at every state `x` a geometry
//! supplies a tangent projector `P(x)` and a normal residual `r(x)` (with `Q = I − P`).

use crate::error::GeometryError;
use crate::so3::{self, Mat3};

/// `(P(x), r(x))` for a batch of rows, flattened row-major.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Frames {
    /// Row dimension `n`.
    pub dim: usize,
    /// `rows × n × n`: `P(x)` of each row.
    pub projectors: Vec<f64>,
    /// `rows × n`: `r(x)` of each row.
    pub residuals: Vec<f64>,
    /// The active proxy of each row (unknown manifold) or empty (known manifold).
    pub proxies: Vec<usize>,
}

impl Frames {
    /// Empty frames for `rows` rows of dimension `dim`.
    pub fn with_capacity(dim: usize, rows: usize) -> Self {
        Self {
            dim,
            projectors: Vec::with_capacity(rows * dim * dim),
            residuals: Vec::with_capacity(rows * dim),
            proxies: Vec::with_capacity(rows),
        }
    }

    /// Appends one row's projector and residual (and its proxy index, if any).
    pub fn push(&mut self, projector: &[f64], residual: &[f64], proxy: usize) {
        self.projectors.extend_from_slice(projector);
        self.residuals.extend_from_slice(residual);
        self.proxies.push(proxy);
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.residuals.len() / self.dim.max(1)
    }

    /// `‖r(x)‖` of each row: the distance to the manifold (or the active proxy).
    pub fn residual_norms(&self) -> Vec<f64> {
        self.residuals
            .chunks(self.dim)
            .map(|r| r.iter().map(|v| v * v).sum::<f64>().sqrt())
            .collect()
    }

    /// The MSFM field `v = c·P w − a·r` row by row (eqs. known_vector_field and
    /// proxy_vector_field), with the tangent factor `c` and normal rate `a` given separately so
    /// one function serves flow time (`c = 1`, `a = α(t)`) and log time (`c = 1 − t`,
    /// `a = (1 − t)α(t)`).
    pub fn velocity(&self, w: &[f64], c: f64, a: f64) -> Vec<f64> {
        let n = self.dim;
        let mut v = Vec::with_capacity(w.len());
        for (row, wr) in w.chunks(n).enumerate() {
            let p = &self.projectors[row * n * n..(row + 1) * n * n];
            let r = &self.residuals[row * n..(row + 1) * n];
            for i in 0..n {
                let pw: f64 = p[i * n..(i + 1) * n].iter().zip(wr).map(|(x, y)| x * y).sum();
                v.push(c * pw - a * r[i]);
            }
        }
        v
    }

    /// `Qu + αr` of each row, for the normal residual of the loss decomposition.
    pub fn normal_mismatch(&self, u: &[f64], alpha: &[f64]) -> Vec<f64> {
        let n = self.dim;
        let mut out = Vec::with_capacity(u.len());
        for (row, (ur, a)) in u.chunks(n).zip(alpha).enumerate() {
            let p = &self.projectors[row * n * n..(row + 1) * n * n];
            let r = &self.residuals[row * n..(row + 1) * n];
            for i in 0..n {
                let pu: f64 = (0..n).map(|j| p[i * n + j] * ur[j]).sum();
                out.push(ur[i] - pu + a * r[i]);
            }
        }
        out
    }
}

/// A geometry in the unified notation: known (projection) or unknown (proxies).
pub trait Geometry: Send + Sync {
    /// Row dimension `n`.
    fn dim(&self) -> usize;

    /// `(P(x), r(x))` for each row of `points` (`rows × n`); `conditions` are the observed
    /// conditions of each row where the geometry uses them.
    fn frames(&self, points: &[f64], conditions: Option<&[f64]>) -> Result<Frames, GeometryError>;

    /// `v = c·P(x)w − a·r(x)` for each row (see [`Frames::velocity`]). Geometries whose
    /// projector has structure override this so that no dense `n × n` matrix is formed.
    fn velocity(
        &self,
        points: &[f64],
        conditions: Option<&[f64]>,
        w: &[f64],
        c: f64,
        a: f64,
    ) -> Result<Vec<f64>, GeometryError> {
        Ok(self.frames(points, conditions)?.velocity(w, c, a))
    }

    /// `‖r(x)‖` of each row.
    fn distances(
        &self,
        points: &[f64],
        conditions: Option<&[f64]>,
    ) -> Result<Vec<f64>, GeometryError> {
        Ok(self.frames(points, conditions)?.residual_norms())
    }

    /// `Q(x)u + α r(x)` of each row (one `α` per row).
    fn normal_mismatch(
        &self,
        points: &[f64],
        conditions: Option<&[f64]>,
        u: &[f64],
        alpha: &[f64],
    ) -> Result<Vec<f64>, GeometryError> {
        Ok(self.frames(points, conditions)?.normal_mismatch(u, alpha))
    }

    /// The geometry of one plan, whose rows keep their observed `conditions` through every
    /// field evaluation: a selector that uses them does the work that depends on the
    /// conditions alone here, once, instead of at each evaluation.
    fn plan(
        &self,
        conditions: Option<Vec<f64>>,
    ) -> Result<Box<dyn PlanGeometry + '_>, GeometryError> {
        Ok(Box::new(FixedConditions { geometry: self, conditions }))
    }
}

/// A geometry with each row's condition fixed (see [`Geometry::plan`]).
pub trait PlanGeometry: Send + Sync {
    /// `v = c·P(x)w − a·r(x)` for each row, as [`Geometry::velocity`].
    fn velocity(
        &self,
        points: &[f64],
        w: &[f64],
        c: f64,
        a: f64,
    ) -> Result<Vec<f64>, GeometryError>;
}

/// A plan of a geometry with nothing to precompute: every evaluation is a stateless one.
pub(crate) struct FixedConditions<'a, G: ?Sized> {
    pub(crate) geometry: &'a G,
    pub(crate) conditions: Option<Vec<f64>>,
}

impl<G: Geometry + ?Sized> PlanGeometry for FixedConditions<'_, G> {
    fn velocity(
        &self,
        points: &[f64],
        w: &[f64],
        c: f64,
        a: f64,
    ) -> Result<Vec<f64>, GeometryError> {
        self.geometry.velocity(points, self.conditions.as_deref(), w, c, a)
    }
}

/// A known manifold made of SO(3) blocks: rows of dimension `n` in which each listed offset starts
/// a row-major 3×3 rotation block and every other coordinate is unconstrained (`P = I`, `r = 0`).
#[derive(Clone, Debug)]
pub struct RotationBlocks {
    dim: usize,
    offsets: Vec<usize>,
}

impl RotationBlocks {
    /// Rows of `dim` values with 3×3 rotation blocks starting at `offsets`.
    pub fn new(dim: usize, offsets: Vec<usize>) -> Result<Self, GeometryError> {
        let mut covered = vec![false; dim];
        for &offset in &offsets {
            if offset + 9 > dim || covered[offset..offset + 9].iter().any(|&c| c) {
                return Err(GeometryError::Block { offset, dim });
            }
            covered[offset..offset + 9].iter_mut().for_each(|c| *c = true);
        }
        Ok(Self { dim, offsets })
    }

    /// `count` tokens of `token_dim` values, each with one rotation block at `offset`
    /// (Square: 64 tokens of 13 with the block at 3).
    pub fn tokens(count: usize, token_dim: usize, offset: usize) -> Result<Self, GeometryError> {
        Self::new(count * token_dim, (0..count).map(|j| j * token_dim + offset).collect())
    }

    /// Where each rotation block starts within a row.
    pub fn offsets(&self) -> &[usize] {
        &self.offsets
    }

    fn check(&self, what: &'static str, values: &[f64]) -> Result<usize, GeometryError> {
        if !values.len().is_multiple_of(self.dim) {
            return Err(GeometryError::Shape { what, expected: self.dim, got: values.len() });
        }
        Ok(values.len() / self.dim)
    }

    /// Calls `each(row, offset, M, R = Π(M))` for every block of every row.
    fn for_blocks(
        &self,
        points: &[f64],
        mut each: impl FnMut(usize, usize, &Mat3, &Mat3),
    ) -> Result<(), GeometryError> {
        let rows = self.check("points", points)?;
        for row in 0..rows {
            for &offset in &self.offsets {
                let at = row * self.dim + offset;
                let m = so3::from_row_major(&points[at..at + 9]);
                each(row, offset, &m, &so3::projx(&m)?);
            }
        }
        Ok(())
    }

    /// `Π(M)` of every block, `rows × blocks × 9` row-major: what the tangent projection of
    /// the training loss needs on the device.
    pub fn rotations(&self, points: &[f64]) -> Result<Vec<f64>, GeometryError> {
        let mut out = Vec::with_capacity(points.len() / self.dim * self.offsets.len() * 9);
        self.for_blocks(points, |_, _, _, r| out.extend(so3::to_row_major(r)))?;
        Ok(out)
    }

    /// `Q_R U + α(M − R)` per block given the nearest rotations `R` of every block (as
    /// [`RotationBlocks::rotations`] returns them), so a caller that needs both pays for one SVD
    /// per block; zero on the unconstrained coordinates.
    pub fn normal_mismatch_at(
        &self,
        points: &[f64],
        rotations: &[f64],
        u: &[f64],
        alpha: &[f64],
    ) -> Result<Vec<f64>, GeometryError> {
        let rows = self.check("points", points)?;
        if u.len() != points.len() {
            return Err(GeometryError::Shape { what: "u", expected: points.len(), got: u.len() });
        }
        if rotations.len() != rows * self.offsets.len() * 9 || alpha.len() != rows {
            return Err(GeometryError::Shape {
                what: "rotations",
                expected: rows * self.offsets.len() * 9,
                got: rotations.len(),
            });
        }
        let mut out = vec![0.0; u.len()];
        let mut blocks = rotations.chunks(9);
        for (row, &a) in alpha.iter().enumerate() {
            for &offset in &self.offsets {
                let at = row * self.dim + offset;
                let r = so3::from_row_major(blocks.next().expect("checked length"));
                let m = so3::from_row_major(&points[at..at + 9]);
                let mismatch =
                    so3::normal_projection(&r, &so3::from_row_major(&u[at..at + 9])) + (m - r) * a;
                out[at..at + 9].copy_from_slice(&so3::to_row_major(&mismatch));
            }
        }
        Ok(out)
    }

    /// `‖M − Π(M)‖_F` of every block, `rows × blocks`: the pre-projection rotation deviation.
    pub fn block_deviations(&self, points: &[f64]) -> Result<Vec<f64>, GeometryError> {
        let mut out = Vec::with_capacity(points.len() / self.dim * self.offsets.len());
        self.for_blocks(points, |_, _, m, r| out.push((m - r).norm()))?;
        Ok(out)
    }
}

impl Geometry for RotationBlocks {
    fn dim(&self) -> usize {
        self.dim
    }

    fn frames(&self, points: &[f64], _conditions: Option<&[f64]>) -> Result<Frames, GeometryError> {
        let n = self.dim;
        if !points.len().is_multiple_of(n) {
            return Err(GeometryError::Shape { what: "points", expected: n, got: points.len() });
        }
        let mut frames = Frames::with_capacity(n, points.len() / n);
        let mut projector = vec![0.0; n * n];
        let mut residual = vec![0.0; n];
        for row in points.chunks(n) {
            projector.iter_mut().for_each(|v| *v = 0.0);
            residual.iter_mut().for_each(|v| *v = 0.0);
            for i in 0..n {
                projector[i * n + i] = 1.0;
            }
            for &offset in &self.offsets {
                let x = so3::from_row_major(&row[offset..offset + 9]);
                let r = so3::projx(&x)?;
                residual[offset..offset + 9].copy_from_slice(&so3::to_row_major(&(x - r)));
                // Column k of the block is P_R applied to the k-th basis matrix.
                for k in 0..9 {
                    let mut e = [0.0; 9];
                    e[k] = 1.0;
                    let column = so3::to_row_major(&so3::proju(&r, &so3::from_row_major(&e)));
                    for (i, value) in column.iter().enumerate() {
                        projector[(offset + i) * n + offset + k] = *value;
                    }
                }
            }
            frames.push(&projector, &residual, 0);
        }
        frames.proxies.clear();
        Ok(frames)
    }

    /// Per block `c·P_R(W) − a(M − R)` with `R = Π(M)` (eq. known_vector_field); `c·w`
    /// elsewhere.
    fn velocity(
        &self,
        points: &[f64],
        _conditions: Option<&[f64]>,
        w: &[f64],
        c: f64,
        a: f64,
    ) -> Result<Vec<f64>, GeometryError> {
        if w.len() != points.len() {
            return Err(GeometryError::Shape { what: "w", expected: points.len(), got: w.len() });
        }
        let mut v: Vec<f64> = w.iter().map(|x| c * x).collect();
        self.for_blocks(points, |row, offset, m, r| {
            let at = row * self.dim + offset;
            let tangent = so3::proju(r, &so3::from_row_major(&w[at..at + 9]));
            v[at..at + 9].copy_from_slice(&so3::to_row_major(&(tangent * c - (m - r) * a)));
        })?;
        Ok(v)
    }

    fn distances(
        &self,
        points: &[f64],
        _conditions: Option<&[f64]>,
    ) -> Result<Vec<f64>, GeometryError> {
        let mut squares = vec![0.0; self.check("points", points)?];
        self.for_blocks(points, |row, _, m, r| squares[row] += (m - r).norm_squared())?;
        Ok(squares.into_iter().map(f64::sqrt).collect())
    }

    /// Per block `Q_R U + α(M − R)`; zero on the unconstrained coordinates.
    fn normal_mismatch(
        &self,
        points: &[f64],
        _conditions: Option<&[f64]>,
        u: &[f64],
        alpha: &[f64],
    ) -> Result<Vec<f64>, GeometryError> {
        self.normal_mismatch_at(points, &self.rotations(points)?, u, alpha)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_block_frames_satisfy_projector_identities() {
        let geometry = RotationBlocks::new(13, vec![3]).unwrap();
        let row: Vec<f64> = (0..13)
            .map(|i| {
                ((i * 7 % 5) as f64 - 2.0) * 0.4 + if [3, 7, 11].contains(&i) { 1.0 } else { 0.0 }
            })
            .collect();
        let frames = geometry.frames(&row, None).unwrap();
        let n = 13;
        let p = &frames.projectors;
        for r in 0..n {
            for c in 0..n {
                let p2: f64 = (0..n).map(|k| p[r * n + k] * p[k * n + c]).sum();
                assert!((p2 - p[r * n + c]).abs() < 1e-12, "P² = P at ({r},{c})");
            }
        }
        // P r = 0 and the unconstrained coordinates have zero residual.
        for i in 0..n {
            let pr: f64 = (0..n).map(|k| p[i * n + k] * frames.residuals[k]).sum();
            assert!(pr.abs() < 1e-12);
        }
        assert!(frames.residuals[..3].iter().chain(&frames.residuals[12..]).all(|v| *v == 0.0));
    }

    #[test]
    fn structured_rotation_maths_equals_the_dense_frames() {
        let geometry = RotationBlocks::tokens(3, 13, 3).unwrap();
        let n = 39;
        let values = |seed: usize| -> Vec<f64> {
            (0..2 * n).map(|i| (((i + seed) * 37 % 23) as f64 - 11.0) / 9.0).collect()
        };
        let mut points = values(1);
        for row in points.chunks_mut(n) {
            for &offset in geometry.offsets() {
                for d in [0, 4, 8] {
                    row[offset + d] += 1.0;
                }
            }
        }
        let (w, alpha) = (values(5), [0.7, 3.0]);
        let frames = geometry.frames(&points, None).unwrap();
        let close = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12);
        assert!(close(
            &geometry.velocity(&points, None, &w, 0.3, 2.0).unwrap(),
            &frames.velocity(&w, 0.3, 2.0)
        ));
        assert!(close(&geometry.distances(&points, None).unwrap(), &frames.residual_norms()));
        assert!(close(
            &geometry.normal_mismatch(&points, None, &w, &alpha).unwrap(),
            &frames.normal_mismatch(&w, &alpha)
        ));
        let deviations = geometry.block_deviations(&points).unwrap();
        assert_eq!(deviations.len(), 6);
        let row0: f64 = deviations[..3].iter().map(|d| d * d).sum::<f64>().sqrt();
        assert!((row0 - frames.residual_norms()[0]).abs() < 1e-12);
        assert_eq!(geometry.rotations(&points).unwrap().len(), 6 * 9);
    }

    #[test]
    fn overlapping_blocks_are_rejected() {
        assert!(RotationBlocks::new(13, vec![3, 5]).is_err());
        assert!(RotationBlocks::new(10, vec![3]).is_err());
    }
}
