//! The joint selector within one plan: every field evaluation of a plan asks for the anchor
//! minimizing `D_i = ‖c − c_i‖² + w‖x − x_i*‖²` with the same observed condition `c` and a new
//! state `x`. The condition term is therefore computed once per plan, and since `D_i ≥ ‖c − c_i‖²`
//! a scan in increasing condition distance can stop at the first key whose condition term alone
//! exceeds the best `D` found. Near the data (all but the first few evaluations) that decides
//! the argmin among the [`SORTED_KEYS`] nearest conditions; far from it (Gaussian `x₀`) the
//! condition bound prunes little, and those rows scan every key with a second bound from the
//! anchors' principal directions ([`ActionSketch`]), which is nearly tight there. Either way the
//! result is the exact argmin, never an approximate neighbour.

use std::sync::atomic::{AtomicUsize, Ordering};

use nalgebra::DMatrix;
use rayon::prelude::*;

use crate::atlas::{AffineProxyAtlas, ProxyGeometry, leading_directions};
use crate::error::GeometryError;
use crate::frames::PlanGeometry;

/// Keys per row kept, sorted by condition distance.
const SORTED_KEYS: usize = 1024;

/// One row's condition distances, with the nearest keys in order.
struct ConditionRow {
    /// `‖c − c_i‖²` of every key `i`.
    distances: Vec<f64>,
    /// `(‖c − c_i‖², i)` of the nearest keys in increasing order (ties by index).
    nearest: Vec<(f64, u32)>,
    /// The smallest condition distance of the keys left out (infinite when none are).
    beyond: f64,
    /// The argmin of the previous evaluation: its `D` is a tight first bound for the next one.
    previous: AtomicUsize,
}

impl ConditionRow {
    fn new(atlas: &AffineProxyAtlas, condition: &[f64]) -> Self {
        let distances: Vec<f64> = (0..atlas.len()).map(|i| squared_distance(condition, atlas.condition(i))).collect();
        let mut keys: Vec<(f64, u32)> = distances.iter().zip(0u32..).map(|(&d, i)| (d, i)).collect();
        let order = |a: &(f64, u32), b: &(f64, u32)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
        let mut beyond = f64::INFINITY;
        if keys.len() > SORTED_KEYS {
            keys.select_nth_unstable_by(SORTED_KEYS, order);
            beyond = keys[SORTED_KEYS].0;
            keys.truncate(SORTED_KEYS);
            keys.shrink_to_fit();
        }
        keys.sort_unstable_by(order);
        Self { distances, nearest: keys, beyond, previous: AtomicUsize::new(usize::MAX) }
    }

    /// The best of the sorted keys (and the previous argmin) at `point`, and whether the bound
    /// rules out every key beyond them, which makes it the exact argmin.
    fn search_sorted(&self, atlas: &AffineProxyAtlas, point: &[f64]) -> (Best, bool) {
        let weight = atlas.action_weight();
        let mut best = Best::NONE;
        let previous = self.previous.load(Ordering::Relaxed);
        if previous != usize::MAX {
            best.offer(self.distances[previous] + weight * squared_distance(point, atlas.anchor(previous)), previous);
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

    /// Completes the search over every key in index order, starting from `best`. A key is
    /// skipped when its condition term alone, or the bound `‖c − c_i‖² + w(‖p − p_i‖² +
    /// (ρ − ρ_i)²)` of the [`ActionSketch`], exceeds the best distance found; only the keys that
    /// survive both get the full `n`-dimensional distance.
    fn scan_all(&self, atlas: &AffineProxyAtlas, point: &[f64], mut best: Best) -> Best {
        let weight = atlas.action_weight();
        let sketch = atlas.sketch();
        let (coordinates, rest) = sketch.project(point);
        for (i, &condition_term) in self.distances.iter().enumerate() {
            if condition_term > best.distance {
                continue;
            }
            let (key_coordinates, key_rest) = sketch.key(i);
            let bound = condition_term + weight * (squared_distance(&coordinates, key_coordinates) + (rest - key_rest).powi(2));
            // The bound is exact up to rounding; the margin keeps every key it cannot rule out
            // by more than that.
            if bound > best.distance + BOUND_MARGIN * (1.0 + best.distance) {
                continue;
            }
            best.offer(condition_term + weight * squared_distance(point, atlas.anchor(i)), i);
        }
        best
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

/// Relative slack of the sketch bound, far above its rounding error (about 1e-15) and far below
/// any distance gap that decides a proxy.
const BOUND_MARGIN: f64 = 1e-9;

/// Principal directions of the anchors kept by the sketch (fewer when `n` is smaller).
const SKETCH_RANK: usize = 4;

/// The anchors in the frame of their leading principal directions `U` (`n × r`, orthonormal):
/// `p_i = Uᵀ(x_i* − μ)` and the length `ρ_i = ‖(I − UUᵀ)(x_i* − μ)‖` of the rest. Since
/// `‖x − x_i*‖² = ‖p(x) − p_i‖² + ‖r(x) − r_i‖² ≥ ‖p(x) − p_i‖² + (ρ(x) − ρ_i)²`, `r + 1` numbers
/// per key bound the distance from below; far from the data, where the state's own component
/// outside the anchors' span dominates, the bound is nearly tight.
#[derive(Clone, Debug, Default)]
pub(crate) struct ActionSketch {
    mean: Vec<f64>,
    /// `r`, the number of directions.
    rank: usize,
    /// `r` rows of `n`: the principal directions.
    directions: Vec<f64>,
    /// `N × r` coordinates `p_i`.
    coordinates: Vec<f64>,
    /// `ρ_i` of every key.
    rest: Vec<f64>,
}

impl ActionSketch {
    /// The sketch of `anchors` (`N` rows of `dim`).
    pub(crate) fn new(anchors: &[f64], dim: usize) -> Self {
        let count = anchors.len() / dim.max(1);
        if count == 0 {
            return Self::default();
        }
        let mut mean = vec![0.0; dim];
        for a in anchors.chunks(dim) {
            mean.iter_mut().zip(a).for_each(|(m, v)| *m += v / count as f64);
        }
        let centred = DMatrix::from_fn(dim, count, |r, c| anchors[c * dim + r] - mean[r]);
        let rank = SKETCH_RANK.min(dim);
        let (_, mut directions) = leading_directions(&centred);
        directions.truncate(rank * dim);
        let mut sketch = Self { mean, rank, directions, coordinates: Vec::with_capacity(count * rank), rest: Vec::with_capacity(count) };
        for a in anchors.chunks(dim) {
            let (p, rho) = sketch.project(a);
            sketch.coordinates.extend(p);
            sketch.rest.push(rho);
        }
        sketch
    }

    /// `(p(x), ρ(x))`; the rest is formed as a vector, not as `‖x − μ‖² − ‖p‖²`, which would
    /// lose its digits to cancellation when `ρ` is small.
    fn project(&self, x: &[f64]) -> (Vec<f64>, f64) {
        let centred: Vec<f64> = x.iter().zip(&self.mean).map(|(v, m)| v - m).collect();
        let p: Vec<f64> = self.directions.chunks(self.mean.len()).map(|u| u.iter().zip(&centred).map(|(a, b)| a * b).sum()).collect();
        let mut rest = centred;
        for (u, c) in self.directions.chunks(self.mean.len()).zip(&p) {
            rest.iter_mut().zip(u).for_each(|(r, u)| *r -= c * u);
        }
        (p, rest.iter().map(|v| v * v).sum::<f64>().sqrt())
    }

    /// `(p_i, ρ_i)` of key `i`.
    fn key(&self, i: usize) -> (&[f64], f64) {
        let r = self.rank;
        (&self.coordinates[i * r..(i + 1) * r], self.rest[i])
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
    rows: Vec<ConditionRow>,
}

impl<'a> JointPlan<'a> {
    /// Each row's condition distances to every key, the nearest sorted; `conditions` holds rows
    /// of the atlas's condition width.
    pub(crate) fn new(geometry: &'a ProxyGeometry, conditions: &[f64]) -> Result<Self, GeometryError> {
        let atlas = &geometry.atlas;
        let width = atlas.cond_dim();
        if width == 0 || !conditions.len().is_multiple_of(width) {
            return Err(GeometryError::Shape { what: "query conditions", expected: width, got: conditions.len() });
        }
        let rows = conditions.par_chunks(width).map(|c| ConditionRow::new(atlas, c)).collect();
        Ok(Self { geometry, rows })
    }

    /// The active proxy of each row of `points`.
    pub(crate) fn select(&self, points: &[f64]) -> Result<Vec<usize>, GeometryError> {
        let atlas = &self.geometry.atlas;
        let n = atlas.dim();
        if points.len() != self.rows.len() * n {
            return Err(GeometryError::Shape { what: "query points", expected: self.rows.len() * n, got: points.len() });
        }
        let nearest = |(point, row): (&[f64], &ConditionRow)| {
            let best = match row.search_sorted(atlas, point) {
                (best, true) => best,
                (best, false) => row.scan_all(atlas, point, best),
            };
            row.previous.store(best.key, Ordering::Relaxed);
            best.key
        };
        // On a one-thread pool the rows gain nothing from it and each call would cost a wake-up.
        let active: Vec<usize> = if rayon::current_num_threads() == 1 {
            points.chunks(n).zip(&self.rows).map(nearest).collect()
        } else {
            points.par_chunks(n).zip(&self.rows).map(nearest).collect()
        };
        // Only a state with a NaN coordinate compares with no key at all.
        if active.contains(&usize::MAX) {
            return Err(GeometryError::NonFinite { what: "plan states" });
        }
        Ok(active)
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
        let anchors: Vec<f64> = (0..count * 6).map(|_| rng.random_range(-1.0..1.0)).collect();
        // Few distinct conditions, so that many keys tie in the condition term.
        let conditions: Vec<f64> = (0..count * 2).map(|_| f64::from(rng.random_range(0..3u8))).collect();
        let config = AtlasConfig { neighbours: 8, rank: RankRule::Fixed(2), action_weight };
        let atlas = AffineProxyAtlas::build(anchors, 6, Some((conditions, 2)), &config).unwrap();
        ProxyGeometry { atlas: Arc::new(atlas), selector: Selector::Joint }
    }

    fn brute_force(atlas: &AffineProxyAtlas, point: &[f64], condition: &[f64]) -> usize {
        let d =
            |i: usize| squared_distance(condition, atlas.condition(i)) + atlas.action_weight() * squared_distance(point, atlas.anchor(i));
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
        // More keys than the sorted head, and a heavy action term, so that far from the data the
        // winner often lies beyond the head and the scan of the rest is exercised too.
        let geometry = geometry(3 * SORTED_KEYS, 5, 10.0);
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

    #[test]
    fn the_sketch_bounds_every_distance_from_below_and_is_tight_far_away() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let dim = 9;
        // Anchors near a 3-d subspace, as demonstrations are, plus a little of every direction.
        let basis: Vec<f64> = (0..3 * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let anchors: Vec<f64> = (0..400)
            .flat_map(|_| {
                let z: [f64; 3] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
                let noise: Vec<f64> = (0..dim).map(|_| rng.random_range(-0.05..0.05)).collect();
                (0..dim).map(|k| (0..3).map(|j| z[j] * basis[j * dim + k]).sum::<f64>() + noise[k]).collect::<Vec<_>>()
            })
            .collect();
        let sketch = ActionSketch::new(&anchors, dim);
        for scale in [0.5, 10.0] {
            let x: Vec<f64> = (0..dim).map(|_| rng.random_range(-scale..scale)).collect();
            let (p, rho) = sketch.project(&x);
            for (i, anchor) in anchors.chunks(dim).enumerate() {
                let (pi, rho_i) = sketch.key(i);
                let bound = squared_distance(&p, pi) + (rho - rho_i).powi(2);
                let exact = squared_distance(&x, anchor);
                assert!(bound <= exact * (1.0 + 1e-12) + 1e-12, "{bound} > {exact}");
                if scale > 1.0 {
                    assert!(bound >= 0.9 * exact, "far away the bound is nearly the distance: {bound} against {exact}");
                }
            }
        }
    }
}
