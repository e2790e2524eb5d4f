//! Choosing the active proxy of each query row: nearest anchor, minimum residual, or the joint
//! condition/action distance, batched and split across the pool when that pays.

use super::*;

/// Fewest rows a search splits across the pool.
const PARALLEL_ROWS: usize = 32;

/// Whether a search of `rows` rows splits them across the pool. A closed loop's few rows (a
/// plan's batch, at each of its evaluations) cost less than waking the pool: on two threads,
/// splitting ten rows made a Push-T evaluation 1.6× slower than one thread. Fifty rows are
/// worth it: the planner already runs their network pass as two calls side by side, and a
/// serial search left the second core idle (`msfm --threads 2 bench methods`, plans of 50
/// rows: MSFM ÷ FM 1.27 with the split from 64 rows, 1.15 with it from 32).
pub(crate) fn search_in_parallel(rows: usize) -> bool {
    rayon::current_num_threads() > 1 && rows >= PARALLEL_ROWS
}

impl AffineProxyAtlas {
    /// Active proxy for each query row.
    ///
    /// `points` holds `B` rows of `n`; `conditions` `B` rows of the condition width, required by
    /// [`Selector::Joint`] and ignored otherwise.
    pub fn select(
        &self,
        points: &[f64],
        conditions: Option<&[f64]>,
        selector: Selector,
    ) -> Result<Vec<usize>, GeometryError> {
        if !points.len().is_multiple_of(self.dim) {
            return Err(GeometryError::Shape {
                what: "query points",
                expected: self.dim,
                got: points.len(),
            });
        }
        let batch = points.len() / self.dim;
        match selector {
            Selector::NearestAnchor => self.nearest_keys(selector, points, &[]),
            Selector::Joint => {
                let conditions = match conditions {
                    Some(c) if c.len() == batch * self.cond_dim => c,
                    other => {
                        return Err(GeometryError::Shape {
                            what: "query conditions",
                            expected: batch * self.cond_dim,
                            got: other.map_or(0, <[f64]>::len),
                        });
                    }
                };
                self.nearest_keys(selector, points, conditions)
            }
            Selector::MinResidual => Ok(self.argmin_residual(points)),
        }
    }

    /// The nearest key of each row of `points` (and `conditions`, rows of the condition width
    /// or empty) under a distance selector. Shapes are the caller's to check.
    fn nearest_keys(
        &self,
        selector: Selector,
        points: &[f64],
        conditions: &[f64],
    ) -> Result<Vec<usize>, GeometryError> {
        let distance = self.key_distance(selector);
        let tree = if distance.cond_dim > 0 { &self.joint_tree } else { &self.action_tree };
        let c = distance.cond_dim;
        let nearest = |(b, x): (usize, &[f64])| {
            tree.nearest(&conditions[b * c..(b + 1) * c], x, Best::NONE).key
        };
        let keys: Vec<usize> = if search_in_parallel(points.len() / self.dim) {
            points.par_chunks(self.dim).enumerate().map(nearest).collect()
        } else {
            points.chunks(self.dim).enumerate().map(nearest).collect()
        };
        // Only a state with a NaN coordinate compares with no key at all.
        if keys.contains(&usize::MAX) {
            return Err(GeometryError::NonFinite { what: "query points" });
        }
        Ok(keys)
    }

    /// The joint selector's nearest key to `(condition, x)`, the search started from `start`,
    /// with a lower bound on every other key's distance ([`KeyTree::nearest_with_others`]);
    /// `usize::MAX` for a state no key compares with (a NaN coordinate).
    pub(crate) fn joint_nearest_with_others(
        &self,
        condition: &[f64],
        x: &[f64],
        start: Option<usize>,
    ) -> (usize, f64) {
        let distance = self.key_distance(Selector::Joint);
        let mut best = Best::NONE;
        if let Some(key) = start {
            best.offer(distance.of_key(key, condition, x), key);
        }
        let (best, others) = self.joint_tree.nearest_with_others(condition, x, best);
        (best.key, others)
    }

    /// The keys a distance selector compares queries against, `N` rows of `width` (row-major),
    /// for callers that run the nearest-key search elsewhere (the trainer does it on a GPU);
    /// `None` for [`Selector::MinResidual`], which is not a nearest-key search.
    pub fn selection_keys(&self, selector: Selector) -> Option<(Vec<f64>, usize)> {
        match selector {
            Selector::NearestAnchor => Some((self.anchors.clone(), self.dim)),
            Selector::Joint => Some((self.joint_keys(), self.dim + self.cond_dim)),
            Selector::MinResidual => None,
        }
    }

    /// Query keys matching [`AffineProxyAtlas::selection_keys`]: the points, or for
    /// [`Selector::Joint`] `[c, √w·x]` per row.
    pub fn query_keys(&self, points: &[f64], conditions: &[f64], selector: Selector) -> Vec<f64> {
        match selector {
            Selector::Joint => {
                joint_keys(points, self.dim, conditions, self.cond_dim, self.action_weight)
            }
            Selector::NearestAnchor | Selector::MinResidual => points.to_vec(),
        }
    }

    /// `‖Q_i(x − x_i*)‖² = ‖x − x_i*‖² − ‖T_iᵀx − T_iᵀx_i*‖²`, minimized over `i` with two matrix
    /// products per block of queries.
    fn argmin_residual(&self, points: &[f64]) -> Vec<usize> {
        let n = self.dim;
        let count = self.len();
        let anchors = DMatrix::from_row_slice(count, n, &self.anchors);
        let total_rank = self.bases.len() / n;
        let stacked = DMatrix::from_row_slice(total_rank, n, &self.bases);
        let projected_anchors: Vec<f64> = (0..count)
            .flat_map(|i| {
                let a = self.anchor(i);
                self.basis(i).chunks(n).map(move |t| t.iter().zip(a).map(|(x, y)| x * y).sum())
            })
            .collect();
        let anchor_norms: Vec<f64> =
            (0..count).map(|i| self.anchor(i).iter().map(|v| v * v).sum()).collect();
        points
            .par_chunks(CHUNK * n)
            .flat_map_iter(|block| {
                let rows = block.len() / n;
                let q = DMatrix::from_row_slice(rows, n, block);
                let cross = &q * anchors.transpose();
                let along = &q * stacked.transpose();
                (0..rows)
                    .map(|b| {
                        let qn: f64 = q.row(b).iter().map(|v| v * v).sum();
                        let mut best = (f64::INFINITY, 0);
                        for i in 0..count {
                            let mut res = qn - 2.0 * cross[(b, i)] + anchor_norms[i];
                            for j in self.basis_offsets[i] / n..self.basis_offsets[i + 1] / n {
                                let c = along[(b, j)] - projected_anchors[j];
                                res -= c * c;
                            }
                            if res < best.0 {
                                best = (res, i);
                            }
                        }
                        best.1
                    })
                    .collect::<Vec<_>>()
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::planar_points;
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn batched_selectors_match_brute_force() {
        let (pts, _, _) = planar_points(300, 3);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let conditions: Vec<f64> = (0..300 * 3).map(|_| rng.random_range(-1.0..1.0)).collect();
        let cfg = AtlasConfig { neighbours: 10, rank: RankRule::Fixed(1), action_weight: 0.1 };
        let atlas = AffineProxyAtlas::build(pts, 5, Some((conditions.clone(), 3)), &cfg).unwrap();
        let queries: Vec<f64> = (0..600 * 5).map(|_| rng.random_range(-1.5..1.5)).collect();
        let qc: Vec<f64> = (0..600 * 3).map(|_| rng.random_range(-1.0..1.0)).collect();
        let norm2 = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>();
        let sub = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x - y).collect::<Vec<f64>>();
        let brute = |f: &dyn Fn(usize, usize) -> f64| -> Vec<usize> {
            (0..600)
                .map(|q| (0..300).min_by(|&a, &b| f(q, a).total_cmp(&f(q, b))).unwrap())
                .collect()
        };
        let q = |b: usize| &queries[b * 5..b * 5 + 5];
        let c = |b: usize| &qc[b * 3..b * 3 + 3];
        let nearest = brute(&|b, i| norm2(&sub(q(b), atlas.anchor(i))));
        let joint = brute(&|b, i| {
            norm2(&sub(c(b), &conditions[i * 3..i * 3 + 3]))
                + 0.1 * norm2(&sub(q(b), atlas.anchor(i)))
        });
        let residual = brute(&|b, i| norm2(&atlas.residual(i, q(b))));
        assert_eq!(atlas.select(&queries, None, Selector::NearestAnchor).unwrap(), nearest);
        assert_eq!(atlas.select(&queries, Some(&qc), Selector::Joint).unwrap(), joint);
        assert_eq!(atlas.select(&queries, None, Selector::MinResidual).unwrap(), residual);
    }
}
