//! The joint selector within one plan: every field evaluation of a plan asks for the anchor
//! minimizing `D_i = ‖c − c_i‖² + w‖x − x_i*‖²` with the same observed condition `c` and a new
//! state `x`. The condition term is therefore computed once per plan, and since `D_i ≥ ‖c − c_i‖²`
//! a scan in increasing condition distance can stop at the first key whose condition term alone
//! exceeds the best `D` found. Near the data (all but the first few evaluations) that decides
//! the argmin among the [`SORTED_KEYS`] nearest conditions; far from it (Gaussian `x₀`) the
//! bound prunes little, and those rows are scanned against every key, several rows per pass
//! over the keys. Either way the result is the exact argmin, never an approximate neighbour.

use std::sync::atomic::{AtomicUsize, Ordering};

use rayon::prelude::*;

use crate::atlas::{AffineProxyAtlas, ProxyGeometry};
use crate::error::GeometryError;
use crate::frames::PlanGeometry;

/// Keys per row kept, sorted by condition distance.
const SORTED_KEYS: usize = 1024;

/// One row's nearest keys by condition distance, in order.
struct ConditionRow {
    /// `(‖c − c_i‖², i)` in increasing order (ties by index).
    nearest: Vec<(f64, u32)>,
    /// The smallest condition distance of the keys left out (infinite when none are).
    beyond: f64,
    /// The argmin of the previous evaluation: its `D` is a tight first bound for the next one.
    previous: AtomicUsize,
}

impl ConditionRow {
    fn new(atlas: &AffineProxyAtlas, condition: &[f64]) -> Self {
        let mut keys: Vec<(f64, u32)> = (0..atlas.len()).map(|i| (squared_distance(condition, atlas.condition(i)), i as u32)).collect();
        let order = |a: &(f64, u32), b: &(f64, u32)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
        let mut beyond = f64::INFINITY;
        if keys.len() > SORTED_KEYS {
            keys.select_nth_unstable_by(SORTED_KEYS, order);
            beyond = keys[SORTED_KEYS].0;
            keys.truncate(SORTED_KEYS);
        }
        keys.sort_unstable_by(order);
        Self { nearest: keys, beyond, previous: AtomicUsize::new(usize::MAX) }
    }

    /// The best of the sorted keys (and the previous argmin) at `point`, and whether the bound
    /// rules out every key beyond them, which makes it the exact argmin.
    fn search_sorted(&self, atlas: &AffineProxyAtlas, condition: &[f64], point: &[f64]) -> (Best, bool) {
        let weight = atlas.action_weight();
        let mut best = Best::NONE;
        let previous = self.previous.load(Ordering::Relaxed);
        if previous != usize::MAX {
            let condition_term = squared_distance(condition, atlas.condition(previous));
            best.offer(condition_term + weight * squared_distance(point, atlas.anchor(previous)), previous);
        }
        for &(condition_term, i) in &self.nearest {
            // Every later key has a condition term at least this large, so none can beat `best`.
            if condition_term > best.distance {
                break;
            }
            let i = i as usize;
            best.offer(condition_term + weight * squared_distance(point, atlas.anchor(i)), i);
        }
        (best, self.beyond > best.distance)
    }
}

/// The smallest joint distance seen so far and its key; ties go to the lower index, as in a
/// brute-force scan.
#[derive(Clone, Copy)]
struct Best {
    distance: f64,
    key: usize,
}

impl Best {
    const NONE: Self = Self { distance: f64::INFINITY, key: usize::MAX };

    fn offer(&mut self, distance: f64, key: usize) {
        if distance < self.distance || (distance == self.distance && key < self.key) {
            *self = Self { distance, key };
        }
    }
}

/// Rows whose sorted keys could not decide, scanned against every key together.
const SCAN_BLOCK: usize = 4;

/// Completes the search of up to [`SCAN_BLOCK`] rows over all keys in index order, each row
/// starting from its best so far: one pass over the keys serves the whole block, and a key
/// whose condition term alone exceeds a row's best skips that row's action term.
fn scan_all(atlas: &AffineProxyAtlas, points: &[&[f64]], conditions: &[&[f64]], best: &mut [Best]) {
    let weight = atlas.action_weight();
    for i in 0..atlas.len() {
        let (anchor, key_condition) = (atlas.anchor(i), atlas.condition(i));
        for ((point, condition), best) in points.iter().zip(conditions).zip(best.iter_mut()) {
            let condition_term = squared_distance(condition, key_condition);
            if condition_term <= best.distance {
                best.offer(condition_term + weight * squared_distance(point, anchor), i);
            }
        }
    }
}

/// `‖a − b‖²`, summed in four interleaved lanes so the compiler can keep them in one vector
/// register; every distance of this module goes through it, so all compare alike.
fn squared_distance(a: &[f64], b: &[f64]) -> f64 {
    let mut lanes = [0.0f64; 4];
    let (a4, b4) = (a.chunks_exact(4), b.chunks_exact(4));
    let tail: f64 = a4.remainder().iter().zip(b4.remainder()).map(|(x, y)| (x - y) * (x - y)).sum();
    for (x, y) in a4.zip(b4) {
        for lane in 0..4 {
            let d = x[lane] - y[lane];
            lanes[lane] += d * d;
        }
    }
    (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]) + tail
}

/// [`ProxyGeometry`] under the joint selector with each row's condition fixed for a plan.
pub(crate) struct JointPlan<'a> {
    geometry: &'a ProxyGeometry,
    conditions: Vec<f64>,
    rows: Vec<ConditionRow>,
}

impl<'a> JointPlan<'a> {
    /// Sorts each row's keys by condition distance; `conditions` holds rows of the atlas's
    /// condition width.
    pub(crate) fn new(geometry: &'a ProxyGeometry, conditions: Vec<f64>) -> Result<Self, GeometryError> {
        let atlas = &geometry.atlas;
        let width = atlas.cond_dim();
        if width == 0 || !conditions.len().is_multiple_of(width) {
            return Err(GeometryError::Shape { what: "query conditions", expected: width, got: conditions.len() });
        }
        let rows = conditions.par_chunks(width).map(|c| ConditionRow::new(atlas, c)).collect();
        Ok(Self { geometry, conditions, rows })
    }

    /// The active proxy of each row of `points`.
    pub(crate) fn select(&self, points: &[f64]) -> Result<Vec<usize>, GeometryError> {
        let atlas = &self.geometry.atlas;
        let (n, width) = (atlas.dim(), atlas.cond_dim());
        if points.len() != self.rows.len() * n {
            return Err(GeometryError::Shape { what: "query points", expected: self.rows.len() * n, got: points.len() });
        }
        let condition = |r: usize| &self.conditions[r * width..(r + 1) * width];
        let point = |r: usize| &points[r * n..(r + 1) * n];
        let sorted: Vec<(Best, bool)> =
            self.rows.par_iter().enumerate().map(|(r, row)| row.search_sorted(atlas, condition(r), point(r))).collect();
        let open: Vec<usize> = (0..sorted.len()).filter(|&r| !sorted[r].1).collect();
        let mut best: Vec<Best> = sorted.into_iter().map(|(b, _)| b).collect();
        let completed: Vec<Best> = open
            .par_chunks(SCAN_BLOCK)
            .flat_map_iter(|block| {
                let mut block_best: Vec<Best> = block.iter().map(|&r| best[r]).collect();
                let points: Vec<&[f64]> = block.iter().map(|&r| point(r)).collect();
                let conditions: Vec<&[f64]> = block.iter().map(|&r| condition(r)).collect();
                scan_all(atlas, &points, &conditions, &mut block_best);
                block_best
            })
            .collect();
        for (&r, b) in open.iter().zip(completed) {
            best[r] = b;
        }
        for (row, b) in self.rows.iter().zip(&best) {
            row.previous.store(b.key, Ordering::Relaxed);
        }
        Ok(best.into_iter().map(|b| b.key).collect())
    }
}

impl PlanGeometry for JointPlan<'_> {
    fn velocity(&self, points: &[f64], w: &[f64], c: f64, a: f64) -> Result<Vec<f64>, GeometryError> {
        let active = self.select(points)?;
        Ok(self.geometry.frames_at(points, &active).velocity(w, c, a))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::atlas::{AtlasConfig, RankRule, Selector};
    use crate::frames::Geometry;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::sync::Arc;

    fn geometry(count: usize, seed: u64, action_weight: f64) -> ProxyGeometry {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let anchors: Vec<f64> = (0..count * 4).map(|_| rng.random_range(-1.0..1.0)).collect();
        // Few distinct conditions, so that many keys tie in the condition term.
        let conditions: Vec<f64> = (0..count * 2).map(|_| f64::from(rng.random_range(0..3u8))).collect();
        let config = AtlasConfig { neighbours: 8, rank: RankRule::Fixed(2), action_weight };
        let atlas = AffineProxyAtlas::build(anchors, 4, Some((conditions, 2)), &config).unwrap();
        ProxyGeometry { atlas: Arc::new(atlas), selector: Selector::Joint }
    }

    fn brute_force(atlas: &AffineProxyAtlas, point: &[f64], condition: &[f64]) -> usize {
        let d =
            |i: usize| squared_distance(condition, atlas.condition(i)) + atlas.action_weight() * squared_distance(point, atlas.anchor(i));
        (0..atlas.len()).min_by(|&a, &b| d(a).total_cmp(&d(b)).then(a.cmp(&b))).unwrap()
    }

    #[test]
    fn pruned_selection_is_the_brute_force_argmin_along_a_plan() {
        // More keys than the sorted head, and a heavy action term, so that far from the data the
        // winner often lies beyond the head and the scan of the rest is exercised too.
        let geometry = geometry(3 * SORTED_KEYS, 5, 10.0);
        let atlas = &geometry.atlas;
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let rows = 7;
        let conditions: Vec<f64> = (0..rows * 2).map(|_| rng.random_range(-0.5..2.5)).collect();
        let plan = JointPlan::new(&geometry, conditions.clone()).unwrap();
        // States that start far from the data (the bound prunes nothing) and move onto anchors.
        let targets: Vec<f64> = (0..rows).flat_map(|_| atlas.anchor(rng.random_range(0..atlas.len())).to_vec()).collect();
        let mut x: Vec<f64> = (0..rows * 4).map(|_| rng.random_range(-20.0..20.0)).collect();
        for _ in 0..16 {
            let expected: Vec<usize> = x.chunks(4).zip(conditions.chunks(2)).map(|(p, c)| brute_force(atlas, p, c)).collect();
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
        let x: Vec<f64> = (0..5 * 4).map(|_| rng.random_range(-1.0..1.0)).collect();
        let w: Vec<f64> = (0..5 * 4).map(|_| rng.random_range(-1.0..1.0)).collect();
        let plan = geometry.plan(Some(conditions.clone())).unwrap();
        assert_eq!(plan.velocity(&x, &w, 0.5, 2.0).unwrap(), geometry.velocity(&x, Some(&conditions), &w, 0.5, 2.0).unwrap());
        assert!(plan.velocity(&x[..8], &w[..8], 0.5, 2.0).is_err());
        assert!(geometry.plan(Some(conditions[..3].to_vec())).is_err());
        assert!(geometry.plan(None).is_err());
    }
}
