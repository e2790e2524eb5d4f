//! The joint selector within one plan: every field evaluation of a plan asks for the anchor
//! minimizing `D_i = ‖c − c_i‖² + w‖x − x_i*‖²` with the same observed condition `c` and a state
//! `x` that moves a little between evaluations.
//!
//! `√D_i` is the Euclidean distance from `[c, √w x]` to the key `[c_i, √w x_i*]`, so with `c`
//! fixed it moves by at most `√w‖x' − x‖` when the state moves from `x` to `x'`. Each row keeps
//! its last search's answer `i*` at `x` and a lower bound `ρ` on `√D_j(x)` of every other key;
//! at `x'` every other key has `√D_j(x') ≥ ρ − √w‖x' − x‖`, so when `√D_{i*}(x')` is below
//! that, `i*` is still the strict argmin and the row needs no search. Otherwise the row is
//! searched again, starting from `i*`. Either way the result is the exact argmin.

use std::sync::Mutex;

use rayon::prelude::*;

use crate::atlas::{AffineProxyAtlas, Selector, search_in_parallel};
use crate::error::GeometryError;
use crate::frames::PlanGeometry;
use crate::search::squared_distance;

/// Relative slack of a certificate's comparison, far above the rounding of its square roots
/// and sums.
const CERTIFICATE_MARGIN: f64 = 1e-9;

/// An atlas under the joint selector with each row's condition fixed for a plan.
pub(crate) struct JointPlan<'a> {
    atlas: &'a AffineProxyAtlas,
    conditions: Vec<f64>,
    /// Each row's last search (`None` before the first).
    rows: Mutex<Vec<Option<Certificate>>>,
}

/// A row's last search: the answer `key` at `x`, and `radius`, a lower bound on `√D` of every
/// other key at `x`.
#[derive(Clone, Debug)]
struct Certificate {
    key: usize,
    x: Vec<f64>,
    radius: f64,
}

impl<'a> JointPlan<'a> {
    /// `conditions` holds rows of the atlas's condition width.
    pub(crate) fn new(
        atlas: &'a AffineProxyAtlas,
        conditions: &[f64],
    ) -> Result<Self, GeometryError> {
        let width = atlas.cond_dim();
        if width == 0 || !conditions.len().is_multiple_of(width) {
            return Err(GeometryError::Shape {
                what: "query conditions",
                expected: width,
                got: conditions.len(),
            });
        }
        let rows = Mutex::new(vec![None; conditions.len() / width]);
        Ok(Self { atlas, conditions: conditions.to_vec(), rows })
    }

    /// The active proxy of each row of `points`.
    pub(crate) fn select(&self, points: &[f64]) -> Result<Vec<usize>, GeometryError> {
        let atlas = self.atlas;
        let (n, c) = (atlas.dim(), atlas.cond_dim());
        let mut rows = self.rows.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if points.len() != rows.len() * n {
            return Err(GeometryError::Shape {
                what: "query points",
                expected: rows.len() * n,
                got: points.len(),
            });
        }
        let distance = atlas.key_distance(Selector::Joint);
        let scale = distance.weight.sqrt();
        let select = |(b, (x, row)): (usize, (&[f64], &mut Option<Certificate>))| {
            let condition = &self.conditions[b * c..(b + 1) * c];
            if let Some(last) = row.as_ref() {
                let moved = scale * squared_distance(x, &last.x).sqrt();
                let own = distance.of_key(last.key, condition, x).sqrt();
                if own * (1.0 + CERTIFICATE_MARGIN)
                    < (last.radius - moved) * (1.0 - CERTIFICATE_MARGIN)
                {
                    return last.key;
                }
            }
            let (key, others) =
                atlas.joint_nearest_with_others(condition, x, row.as_ref().map(|last| last.key));
            *row = Some(Certificate { key, x: x.to_vec(), radius: others.max(0.0).sqrt() });
            key
        };
        let active: Vec<usize> = if search_in_parallel(rows.len()) {
            points.par_chunks(n).zip(rows.par_iter_mut()).enumerate().map(select).collect()
        } else {
            points.chunks(n).zip(rows.iter_mut()).enumerate().map(select).collect()
        };
        // Only a state with a NaN coordinate compares with no key at all.
        if active.contains(&usize::MAX) {
            return Err(GeometryError::NonFinite { what: "plan states" });
        }
        Ok(active)
    }
}

impl PlanGeometry for JointPlan<'_> {
    fn velocity(
        &self,
        points: &[f64],
        w: &[f64],
        c: f64,
        a: f64,
    ) -> Result<Vec<f64>, GeometryError> {
        let active = self.select(points)?;
        self.atlas.velocity_at(points, &active, w, c, a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::atlas::{AtlasConfig, RankRule};
    use crate::frames::Geometry;
    use crate::proxy::ProxyGeometry;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::sync::Arc;

    fn geometry(count: usize, seed: u64, action_weight: f64) -> ProxyGeometry {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let anchors: Vec<f64> = (0..count * 6).map(|_| rng.random_range(-1.0..1.0)).collect();
        // Few distinct conditions, so that many keys tie in the condition term.
        let conditions: Vec<f64> =
            (0..count * 2).map(|_| f64::from(rng.random_range(0..3u8))).collect();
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
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(assert_pruned_selection_is_brute_force);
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
        let plan = JointPlan::new(&geometry.atlas, &conditions).unwrap();
        // States that start far from the data (the bound prunes nothing) and move onto anchors.
        let targets: Vec<f64> = (0..rows)
            .flat_map(|_| atlas.anchor(rng.random_range(0..atlas.len())).to_vec())
            .collect();
        let mut x: Vec<f64> = (0..rows * 6).map(|_| rng.random_range(-20.0..20.0)).collect();
        for _ in 0..16 {
            let expected: Vec<usize> = x
                .chunks(6)
                .zip(conditions.chunks(2))
                .map(|(p, c)| brute_force(atlas, p, c))
                .collect();
            assert_eq!(plan.select(&x).unwrap(), expected);
            for (xi, ti) in x.iter_mut().zip(&targets) {
                *xi += 0.4 * (ti - *xi);
            }
        }
    }

    #[test]
    fn rows_that_move_little_keep_their_key_by_certificate_and_it_is_still_the_argmin() {
        let geometry = geometry(3000, 9, 0.5);
        let atlas = &geometry.atlas;
        let mut rng = ChaCha8Rng::seed_from_u64(10);
        let rows = 6;
        let conditions: Vec<f64> =
            (0..rows * 2).map(|_| f64::from(rng.random_range(0..3u8))).collect();
        let plan = JointPlan::new(&geometry.atlas, &conditions).unwrap();
        let mut x: Vec<f64> = (0..rows)
            .flat_map(|_| atlas.anchor(rng.random_range(0..atlas.len())).to_vec())
            .collect();
        let (mut certified, mut searched) = (0, 0);
        for _ in 0..60 {
            let expected: Vec<usize> = x
                .chunks(6)
                .zip(conditions.chunks(2))
                .map(|(p, c)| brute_force(atlas, p, c))
                .collect();
            assert_eq!(plan.select(&x).unwrap(), expected);
            // A row searched at this state keeps it; a certified one keeps the earlier state.
            for (row, p) in plan.rows.lock().unwrap().iter().zip(x.chunks(6)) {
                if row.as_ref().unwrap().x == p { searched += 1 } else { certified += 1 }
            }
            x.iter_mut().for_each(|v| *v += rng.random_range(-0.004..0.004));
        }
        assert!(certified > 100 && searched > rows, "{certified} certified, {searched} searched");
    }

    #[test]
    fn a_plan_matches_the_stateless_selector_and_checks_shapes() {
        let geometry = geometry(300, 7, 0.1);
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let conditions: Vec<f64> = (0..5 * 2).map(|_| rng.random_range(0.0..2.0)).collect();
        let x: Vec<f64> = (0..5 * 6).map(|_| rng.random_range(-1.0..1.0)).collect();
        let w: Vec<f64> = (0..5 * 6).map(|_| rng.random_range(-1.0..1.0)).collect();
        let plan = geometry.plan(Some(conditions.clone())).unwrap();
        assert_eq!(
            plan.velocity(&x, &w, 0.5, 2.0).unwrap(),
            geometry.velocity(&x, Some(&conditions), &w, 0.5, 2.0).unwrap()
        );
        assert!(plan.velocity(&x[..12], &w[..12], 0.5, 2.0).is_err());
        let diverged: Vec<f64> =
            x.iter().enumerate().map(|(k, v)| if k == 7 { f64::NAN } else { *v }).collect();
        assert!(
            plan.velocity(&diverged, &w, 0.5, 2.0).unwrap_err().to_string().contains("plan states")
        );
        assert!(geometry.plan(Some(conditions[..3].to_vec())).is_err());
        assert!(geometry.plan(None).is_err());
    }
}
