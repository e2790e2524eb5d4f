//! The unknown-manifold geometry: an atlas of affine proxies with the selector that picks the
//! active one, as a [`Geometry`]; under the joint selector each plan keeps its own search
//! state ([`JointPlan`]).

use crate::atlas::{AffineProxyAtlas, Selector};
use crate::error::GeometryError;
use crate::frames::{FixedConditions, Frames, Geometry, PlanGeometry};
use crate::plan::JointPlan;

/// An atlas with the selector that picks the active proxy: the unknown-manifold geometry.
#[derive(Clone, Debug)]
pub struct ProxyGeometry {
    /// The proxies.
    pub atlas: std::sync::Arc<AffineProxyAtlas>,
    /// How the active proxy is chosen.
    pub selector: Selector,
}

impl ProxyGeometry {
    /// `Qu + αr` of each row of `points` under the proxies `indices` (rows of `u` alike, one
    /// `α` per row), as `u − (P u − α r)`: [`AffineProxyAtlas::proxy_velocity`] with `w = u`,
    /// `c = 1`, `a = α` taken from `u`, with no projector formed.
    pub fn normal_mismatch_at(
        &self,
        points: &[f64],
        indices: &[usize],
        u: &[f64],
        alpha: &[f64],
    ) -> Result<Vec<f64>, GeometryError> {
        let n = self.atlas.dim();
        if u.len() != points.len() || points.len() != indices.len() * n {
            return Err(GeometryError::Shape {
                what: "u",
                expected: indices.len() * n,
                got: u.len(),
            });
        }
        if alpha.len() != indices.len() {
            return Err(GeometryError::Shape {
                what: "alpha",
                expected: indices.len(),
                got: alpha.len(),
            });
        }
        let mut mismatch = Vec::with_capacity(u.len());
        for (((x, ur), &i), &a) in points.chunks(n).zip(u.chunks(n)).zip(indices).zip(alpha) {
            let start = mismatch.len();
            self.atlas.proxy_velocity(i, x, ur, 1.0, a, &mut mismatch);
            mismatch[start..].iter_mut().zip(ur).for_each(|(v, u)| *v = u - *v);
        }
        Ok(mismatch)
    }

    /// The tangent projectors `P_i` of `indices`, `indices.len() × n × n`.
    pub fn projectors_at(&self, indices: &[usize]) -> Vec<f64> {
        let mut projectors = Vec::with_capacity(indices.len() * self.atlas.dim().pow(2));
        indices.iter().for_each(|&i| self.atlas.push_projector(i, &mut projectors));
        projectors
    }

    /// The frames of `points` (rows of `n`) under the proxies `indices`, however they were
    /// selected.
    pub fn frames_at(&self, points: &[f64], indices: &[usize]) -> Frames {
        let n = self.atlas.dim();
        let mut frames = Frames::with_capacity(n, indices.len());
        let mut projector = Vec::with_capacity(n * n);
        for (row, &i) in points.chunks(n).zip(indices) {
            projector.clear();
            self.atlas.push_projector(i, &mut projector);
            frames.push(&projector, &self.atlas.residual(i, row), i);
        }
        frames
    }
}

impl Geometry for ProxyGeometry {
    fn dim(&self) -> usize {
        self.atlas.dim()
    }

    fn frames(&self, points: &[f64], conditions: Option<&[f64]>) -> Result<Frames, GeometryError> {
        let indices = self.atlas.select(points, conditions, self.selector)?;
        Ok(self.frames_at(points, &indices))
    }

    fn velocity(
        &self,
        points: &[f64],
        conditions: Option<&[f64]>,
        w: &[f64],
        c: f64,
        a: f64,
    ) -> Result<Vec<f64>, GeometryError> {
        let indices = self.atlas.select(points, conditions, self.selector)?;
        self.atlas.velocity_at(points, &indices, w, c, a)
    }

    fn normal_mismatch(
        &self,
        points: &[f64],
        conditions: Option<&[f64]>,
        u: &[f64],
        alpha: &[f64],
    ) -> Result<Vec<f64>, GeometryError> {
        let indices = self.atlas.select(points, conditions, self.selector)?;
        self.normal_mismatch_at(points, &indices, u, alpha)
    }

    fn plan(
        &self,
        conditions: Option<Vec<f64>>,
    ) -> Result<Box<dyn PlanGeometry + '_>, GeometryError> {
        if self.selector != Selector::Joint || self.atlas.cond_dim() == 0 {
            return Ok(Box::new(FixedConditions { geometry: self, conditions }));
        }
        let Some(conditions) = conditions else {
            return Err(GeometryError::Shape {
                what: "query conditions",
                expected: self.atlas.cond_dim(),
                got: 0,
            });
        };
        Ok(Box::new(JointPlan::new(&self.atlas, &conditions)?))
    }
}
