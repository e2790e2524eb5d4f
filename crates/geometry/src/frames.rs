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
        self.residuals.chunks(self.dim).map(|r| r.iter().map(|v| v * v).sum::<f64>().sqrt()).collect()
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
}

impl Geometry for RotationBlocks {
    fn dim(&self) -> usize {
        self.dim
    }

    fn frames(&self, points: &[f64], _conditions: Option<&[f64]>) -> Result<Frames, GeometryError> {
        let n = self.dim;
        if points.len() % n != 0 {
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
}

/// `Π(X)` applied to each rotation block of a row, for decoding generated tokens.
pub fn project_blocks(row: &[f64], offsets: &[usize]) -> Result<Vec<f64>, GeometryError> {
    let mut out = row.to_vec();
    for &offset in offsets {
        let r: Mat3 = so3::projx(&so3::from_row_major(&row[offset..offset + 9]))?;
        out[offset..offset + 9].copy_from_slice(&so3::to_row_major(&r));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_block_frames_satisfy_projector_identities() {
        let geometry = RotationBlocks::new(13, vec![3]).unwrap();
        let row: Vec<f64> = (0..13).map(|i| ((i * 7 % 5) as f64 - 2.0) * 0.4 + if [3, 7, 11].contains(&i) { 1.0 } else { 0.0 }).collect();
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
    fn overlapping_blocks_are_rejected() {
        assert!(RotationBlocks::new(13, vec![3, 5]).is_err());
        assert!(RotationBlocks::new(10, vec![3]).is_err());
    }
}
