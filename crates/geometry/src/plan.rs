//! The joint selector within one plan: every field evaluation of a plan asks for the anchor
//! minimizing `D_i = ‖c − c_i‖² + w‖x − x_i*‖²` with the same observed condition `c` and a state
//! `x` that moves a little between evaluations. Each row's search starts from its previous
//! argmin, whose `D` at the new state is nearly the answer and so prunes the tree's boxes
//! from the first one on; the result is still the exact argmin.

use std::sync::atomic::{AtomicUsize, Ordering};

use crate::atlas::{ProxyGeometry, Selector};
use crate::error::GeometryError;
use crate::frames::PlanGeometry;

/// [`ProxyGeometry`] under the joint selector with each row's condition fixed for a plan.
pub(crate) struct JointPlan<'a> {
    geometry: &'a ProxyGeometry,
    conditions: Vec<f64>,
    /// Each row's argmin at the previous evaluation (`usize::MAX` before the first).
    previous: Vec<AtomicUsize>,
}

impl<'a> JointPlan<'a> {
    /// `conditions` holds rows of the atlas's condition width.
    pub(crate) fn new(geometry: &'a ProxyGeometry, conditions: &[f64]) -> Result<Self, GeometryError> {
        let width = geometry.atlas.cond_dim();
        if width == 0 || !conditions.len().is_multiple_of(width) {
            return Err(GeometryError::Shape { what: "query conditions", expected: width, got: conditions.len() });
        }
        let previous = (0..conditions.len() / width).map(|_| AtomicUsize::new(usize::MAX)).collect();
        Ok(Self { geometry, conditions: conditions.to_vec(), previous })
    }

    /// The active proxy of each row of `points`.
    pub(crate) fn select(&self, points: &[f64]) -> Result<Vec<usize>, GeometryError> {
        let n = self.geometry.atlas.dim();
        if points.len() != self.previous.len() * n {
            return Err(GeometryError::Shape { what: "query points", expected: self.previous.len() * n, got: points.len() });
        }
        let start = |b: usize| Some(self.previous[b].load(Ordering::Relaxed)).filter(|&key| key != usize::MAX);
        let active = self.geometry.atlas.nearest_keys(Selector::Joint, points, &self.conditions, &start).map_err(|e| match e {
            GeometryError::NonFinite { .. } => GeometryError::NonFinite { what: "plan states" },
            other => other,
        })?;
        for (slot, &key) in self.previous.iter().zip(&active) {
            slot.store(key, Ordering::Relaxed);
        }
        Ok(active)
    }
}

impl PlanGeometry for JointPlan<'_> {
    fn velocity(&self, points: &[f64], w: &[f64], c: f64, a: f64) -> Result<Vec<f64>, GeometryError> {
        let active = self.select(points)?;
        self.geometry.velocity_at(points, &active, w, c, a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::atlas::{AffineProxyAtlas, AtlasConfig, RankRule};
    use crate::frames::Geometry;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::sync::Arc;

    fn geometry(count: usize, seed: u64, action_weight: f64) -> ProxyGeometry {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let anchors: Vec<f64> = (0..count * 6).map(|_| rng.random_range(-1.0..1.0)).collect();
        // Few distinct conditions, so that many keys tie in the condition term.
        let conditions: Vec<f64> = (0..count * 2).map(|_| f64::from(rng.random_range(0..3u8))).collect();
        let config = AtlasConfig { neighbours: 8, rank: RankRule::Fixed(2), action_weight };
        let atlas = AffineProxyAtlas::build(anchors, 6, Some((conditions, 2)), &config).unwrap();
        ProxyGeometry { atlas: Arc::new(atlas), selector: Selector::Joint }
    }

    fn brute_force(atlas: &AffineProxyAtlas, point: &[f64], condition: &[f64]) -> usize {
        let distance = atlas.key_distance(Selector::Joint);
        let d = |i: usize| distance.of_key(i, condition, point);
        (0..atlas.len()).min_by(|&a, &b| d(a).total_cmp(&d(b)).then(a.cmp(&b))).unwrap()
    }

    #[test]
    fn pruned_selection_is_the_brute_force_argmin_along_a_plan() {
        // On one thread the rows are searched in turn, on more in parallel.
        for threads in [1, 2] {
            rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(assert_pruned_selection_is_brute_force);
        }
    }

    fn assert_pruned_selection_is_brute_force() {
        // A heavy action term and states that start far from the data, where the condition term
        // alone prunes little.
        let geometry = geometry(3000, 5, 10.0);
        let atlas = &geometry.atlas;
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let rows = 7;
        let conditions: Vec<f64> = (0..rows * 2).map(|_| rng.random_range(-0.5..2.5)).collect();
        let plan = JointPlan::new(&geometry, &conditions).unwrap();
        // States that start far from the data (the bound prunes nothing) and move onto anchors.
        let targets: Vec<f64> = (0..rows).flat_map(|_| atlas.anchor(rng.random_range(0..atlas.len())).to_vec()).collect();
        let mut x: Vec<f64> = (0..rows * 6).map(|_| rng.random_range(-20.0..20.0)).collect();
        for _ in 0..16 {
            let expected: Vec<usize> = x.chunks(6).zip(conditions.chunks(2)).map(|(p, c)| brute_force(atlas, p, c)).collect();
            assert_eq!(plan.select(&x).unwrap(), expected);
            for (xi, ti) in x.iter_mut().zip(&targets) {
                *xi += 0.4 * (ti - *xi);
            }
        }
    }

    #[test]
    fn a_plan_matches_the_stateless_selector_and_checks_shapes() {
        let geometry = geometry(300, 7, 0.1);
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let conditions: Vec<f64> = (0..5 * 2).map(|_| rng.random_range(0.0..2.0)).collect();
        let x: Vec<f64> = (0..5 * 6).map(|_| rng.random_range(-1.0..1.0)).collect();
        let w: Vec<f64> = (0..5 * 6).map(|_| rng.random_range(-1.0..1.0)).collect();
        let plan = geometry.plan(Some(conditions.clone())).unwrap();
        assert_eq!(plan.velocity(&x, &w, 0.5, 2.0).unwrap(), geometry.velocity(&x, Some(&conditions), &w, 0.5, 2.0).unwrap());
        assert!(plan.velocity(&x[..12], &w[..12], 0.5, 2.0).is_err());
        let diverged: Vec<f64> = x.iter().enumerate().map(|(k, v)| if k == 7 { f64::NAN } else { *v }).collect();
        assert!(plan.velocity(&diverged, &w, 0.5, 2.0).unwrap_err().to_string().contains("plan states"));
        assert!(geometry.plan(Some(conditions[..3].to_vec())).is_err());
        assert!(geometry.plan(None).is_err());
    }
}
