//! Local affine proxies for an unknown manifold (the paper's Section 4.2 and Algorithm 1).
//!
//! Each training point `x_i*` becomes an anchor with an orthonormal tangent basis `T_i` from the
//! SVD of its k nearest-neighbour differences; `P_i = T_iT_iᵀ`, `Q_i = I − P_i` and the proxy
//! `M̂_i = x_i* + range(T_i)`. Points may carry a condition vector `c_i` (an observation); then
//! neighbours and the joint selector use `‖c − c_i‖² + w‖x − x_i*‖²`.

use nalgebra::DMatrix;
use rayon::prelude::*;

use crate::error::GeometryError;
use crate::pca::leading_directions;
use crate::search::{Best, KeyDistance, KeyTree};

mod codec;
mod select;

pub(crate) use select::search_in_parallel;

/// How many tangent directions each proxy keeps.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RankRule {
    /// Always this many leading singular directions.
    Fixed(usize),
    /// The fewest leading directions whose squared singular values reach this share of the total.
    Energy(f64),
}

/// Which proxy is active at a state (`geometry.selector` in a config).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Selector {
    /// The anchor nearest to the state in action space.
    NearestAnchor,
    /// The proxy with the smallest normal residual `½‖Q_i(x − x_i*)‖²` (Theorem 3's selector).
    MinResidual,
    /// The anchor minimizing `‖c − c_i‖² + w‖x − x_i*‖²` with the observed condition `c`.
    Joint,
}

/// Parameters of Algorithm 1.
#[derive(Clone, Debug, PartialEq)]
pub struct AtlasConfig {
    /// Neighbours per anchor (the anchor itself excluded).
    pub neighbours: usize,
    /// Tangent dimension rule.
    pub rank: RankRule,
    /// Weight `w` of the action term in the joint distance; 1 when there are no conditions.
    pub action_weight: f64,
}

/// Summary statistics of the retained tangent dimensions.
#[derive(Clone, Debug, PartialEq)]
pub struct RankStatistics {
    /// Smallest retained dimension.
    pub min: usize,
    /// Median retained dimension (lower median).
    pub median: usize,
    /// Largest retained dimension.
    pub max: usize,
    /// Mean retained dimension.
    pub mean: f64,
    /// `histogram[d]` anchors kept `d` directions.
    pub histogram: Vec<usize>,
}

/// The atlas of affine proxies built from training data.
#[derive(Clone, Debug)]
pub struct AffineProxyAtlas {
    dim: usize,
    cond_dim: usize,
    action_weight: f64,
    anchors: Vec<f64>,
    conditions: Vec<f64>,
    ranks: Vec<usize>,
    /// Row `j` of anchor `i`'s block is the `j`-th tangent direction (`T_iᵀ`).
    bases: Vec<f64>,
    basis_offsets: Vec<usize>,
    /// The exact searches of the nearest-anchor and (with conditions) the joint selector.
    action_tree: KeyTree,
    joint_tree: KeyTree,
}

/// Keys (`N × width`, one key per row) with their squared norms, for `‖q‖² − 2q·k + ‖k‖²`:
/// Algorithm 1's neighbour search of every key among all keys, one matrix product per block.
struct KeyIndex {
    width: usize,
    keys: DMatrix<f64>,
    norms: Vec<f64>,
}

impl KeyIndex {
    fn new(keys: &[f64], width: usize) -> Self {
        let count = keys.len() / width;
        let norms = keys.chunks(width).map(|k| k.iter().map(|v| v * v).sum()).collect();
        Self { width, keys: DMatrix::from_row_slice(count, width, keys), norms }
    }

    /// `‖k‖² − 2q·k` for a block of query rows, one column per query so each query's distances
    /// are contiguous (nalgebra is column-major). `‖q‖²` is left out: it does not change an
    /// argmin or a neighbour order.
    fn distances(&self, block: &[f64]) -> DMatrix<f64> {
        let rows = block.len() / self.width;
        let q_t = DMatrix::from_column_slice(self.width, rows, block);
        let mut d = &self.keys * q_t * -2.0;
        for mut column in d.column_iter_mut() {
            for (v, kn) in column.iter_mut().zip(&self.norms) {
                *v += kn;
            }
        }
        d
    }
}

/// Query rows handled per distance block; bounds memory at `CHUNK × N` doubles.
const CHUNK: usize = 256;

impl AffineProxyAtlas {
    /// Builds the atlas (Algorithm 1) from `n`-dimensional anchors and optional conditions.
    ///
    /// `anchors` holds `N` rows of `dim` values; `conditions` (if any) `N` rows of `cond_dim`.
    pub fn build(
        anchors: Vec<f64>,
        dim: usize,
        conditions: Option<(Vec<f64>, usize)>,
        config: &AtlasConfig,
    ) -> Result<Self, GeometryError> {
        if dim == 0 || !anchors.len().is_multiple_of(dim) {
            return Err(GeometryError::Shape {
                what: "anchors",
                expected: dim,
                got: anchors.len(),
            });
        }
        let count = anchors.len() / dim;
        let (conditions, cond_dim) = conditions.unwrap_or((Vec::new(), 0));
        if conditions.len() != count * cond_dim {
            return Err(GeometryError::Shape {
                what: "conditions",
                expected: count * cond_dim,
                got: conditions.len(),
            });
        }
        if config.neighbours == 0 || config.neighbours >= count {
            return Err(GeometryError::Neighbours { neighbours: config.neighbours, points: count });
        }
        match config.rank {
            RankRule::Fixed(d) if d == 0 || d > dim => {
                return Err(GeometryError::Rank { rank: d, dim });
            }
            RankRule::Energy(e) if !(e > 0.0 && e <= 1.0) => {
                return Err(GeometryError::Energy { energy: e });
            }
            _ => {}
        }
        if !(config.action_weight > 0.0 && config.action_weight.is_finite()) {
            return Err(GeometryError::Weight { weight: config.action_weight });
        }
        if anchors.iter().chain(&conditions).any(|v| !v.is_finite()) {
            return Err(GeometryError::NonFinite { what: "atlas anchors or conditions" });
        }
        let mut atlas = Self {
            dim,
            cond_dim,
            action_weight: config.action_weight,
            anchors,
            conditions,
            ranks: Vec::new(),
            bases: Vec::new(),
            basis_offsets: Vec::new(),
            action_tree: KeyTree::default(),
            joint_tree: KeyTree::default(),
        };
        atlas.build_trees();
        let joint = atlas.joint_keys();
        let neighbours =
            nearest_neighbours(&KeyIndex::new(&joint, dim + cond_dim), &joint, config.neighbours);
        let local: Vec<(usize, Vec<f64>)> = (0..count)
            .into_par_iter()
            .map(|i| atlas.local_basis(i, &neighbours[i], config.rank))
            .collect();
        for (rank, basis) in local {
            atlas.ranks.push(rank);
            atlas.bases.extend(basis);
        }
        atlas.finish();
        Ok(atlas)
    }

    /// The keys of the joint distance, `[c_i, √w x_i*]` per anchor (the anchors themselves
    /// without conditions), which Algorithm 1's neighbour search also uses.
    fn joint_keys(&self) -> Vec<f64> {
        if self.cond_dim > 0 {
            joint_keys(&self.anchors, self.dim, &self.conditions, self.cond_dim, self.action_weight)
        } else {
            self.anchors.clone()
        }
    }

    fn build_trees(&mut self) {
        self.action_tree = KeyTree::new(self.key_distance(Selector::NearestAnchor));
        if self.cond_dim > 0 {
            self.joint_tree = KeyTree::new(self.key_distance(Selector::Joint));
        }
    }

    /// What a distance selector ranks keys by; the joint distance without conditions is the
    /// action distance.
    pub(crate) fn key_distance(&self, selector: Selector) -> KeyDistance<'_> {
        if selector == Selector::Joint && self.cond_dim > 0 {
            KeyDistance {
                conditions: &self.conditions,
                cond_dim: self.cond_dim,
                anchors: &self.anchors,
                dim: self.dim,
                weight: self.action_weight,
            }
        } else {
            KeyDistance {
                conditions: &[],
                cond_dim: 0,
                anchors: &self.anchors,
                dim: self.dim,
                weight: 1.0,
            }
        }
    }

    /// Derives the basis offsets from `ranks`.
    fn finish(&mut self) {
        self.basis_offsets = std::iter::once(0)
            .chain(self.ranks.iter().scan(0, |offset, &r| {
                *offset += r * self.dim;
                Some(*offset)
            }))
            .collect();
    }

    /// Action dimension `n`.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Condition dimension (0 without conditions).
    pub fn cond_dim(&self) -> usize {
        self.cond_dim
    }

    /// Number of anchors `N`.
    pub fn len(&self) -> usize {
        self.ranks.len()
    }

    /// Whether the atlas has no anchors (never true for a built atlas).
    pub fn is_empty(&self) -> bool {
        self.ranks.is_empty()
    }

    /// Anchor `i`, `x_i*`.
    pub fn anchor(&self, i: usize) -> &[f64] {
        &self.anchors[i * self.dim..(i + 1) * self.dim]
    }

    /// The retained tangent dimension of every anchor.
    pub fn ranks(&self) -> &[usize] {
        &self.ranks
    }

    /// `P_i = T_iT_iᵀ` as a row-major `n × n` matrix.
    pub fn tangent_projector(&self, i: usize) -> Vec<f64> {
        let mut p = Vec::with_capacity(self.dim * self.dim);
        self.push_projector(i, &mut p);
        p
    }

    /// Statistics of the retained dimensions.
    pub fn rank_statistics(&self) -> RankStatistics {
        let mut sorted = self.ranks.clone();
        sorted.sort_unstable();
        let mut histogram = vec![0; self.dim + 1];
        for &r in &self.ranks {
            histogram[r] += 1;
        }
        RankStatistics {
            min: sorted[0],
            median: sorted[(sorted.len() - 1) / 2],
            max: sorted[sorted.len() - 1],
            mean: sorted.iter().sum::<usize>() as f64 / sorted.len() as f64,
            histogram,
        }
    }

    /// Normal residual `r_i(x) = Q_i(x − x_i*)`.
    pub fn residual(&self, i: usize, x: &[f64]) -> Vec<f64> {
        let diff: Vec<f64> = x.iter().zip(self.anchor(i)).map(|(a, b)| a - b).collect();
        let mut out = diff.clone();
        for direction in self.basis(i).chunks(self.dim) {
            let coeff: f64 = direction.iter().zip(&diff).map(|(a, b)| a * b).sum();
            for (o, d) in out.iter_mut().zip(direction) {
                *o -= coeff * d;
            }
        }
        out
    }

    /// `v = c·P_i w − a·r_i(x)` (eq. proxy_vector_field) appended to `out`, as
    /// `−a(x − x_i*) + T_iT_iᵀ(c w + a(x − x_i*))` through the `r_i` rows of the basis `T_i`:
    /// `r_i n` values read and `2 r_i n` multiply-adds per row, against the dense projector's `n²`
    /// (Push-T's proxies have rank 3.25 on average in `R^16`).
    pub(crate) fn proxy_velocity(
        &self,
        i: usize,
        x: &[f64],
        w: &[f64],
        c: f64,
        a: f64,
        out: &mut Vec<f64>,
    ) {
        let (start, anchor) = (out.len(), self.anchor(i));
        out.extend(x.iter().zip(anchor).map(|(v, p)| -a * (v - p)));
        let row = &mut out[start..];
        for direction in self.basis(i).chunks(self.dim) {
            let coeff: f64 = direction
                .iter()
                .zip(x)
                .zip(anchor)
                .zip(w)
                .map(|(((t, v), p), w)| t * (c * w + a * (v - p)))
                .sum();
            row.iter_mut().zip(direction).for_each(|(o, t)| *o += coeff * t);
        }
    }

    fn basis(&self, i: usize) -> &[f64] {
        &self.bases[self.basis_offsets[i]..self.basis_offsets[i + 1]]
    }

    /// Appends `P_i` to `out`, formed from the basis when asked for: stored for every anchor,
    /// the projectors took 39 MB at Push-T scale, and gathering a training batch's 256 of
    /// them from it read 2 KB per row where the basis is 0.4 KB.
    pub(crate) fn push_projector(&self, i: usize, out: &mut Vec<f64>) {
        let n = self.dim;
        let start = out.len();
        out.resize(start + n * n, 0.0);
        let p = &mut out[start..];
        for t in self.basis(i).chunks(n) {
            for (row, &tr) in p.chunks_exact_mut(n).zip(t) {
                row.iter_mut().zip(t).for_each(|(entry, &tc)| *entry += tr * tc);
            }
        }
    }

    /// Leading left singular vectors of `Y_i = [x_j − x_i]_j` via the eigenvectors of `Y_iY_iᵀ`.
    fn local_basis(&self, i: usize, neighbours: &[usize], rank: RankRule) -> (usize, Vec<f64>) {
        let n = self.dim;
        let anchor = self.anchor(i);
        let diffs =
            DMatrix::from_fn(n, neighbours.len(), |r, c| self.anchor(neighbours[c])[r] - anchor[r]);
        let (energies, directions) = leading_directions(&diffs);
        let kept = match rank {
            RankRule::Fixed(d) => d,
            RankRule::Energy(share) => {
                let total: f64 = energies.iter().sum();
                let mut acc = 0.0;
                let mut d = 0;
                // The tolerance lets a share of 1.0 stop at the numerical rank.
                while total > 0.0 && d < n && acc < share * total * (1.0 - 1e-12) {
                    acc += energies[d];
                    d += 1;
                }
                d
            }
        };
        (kept, directions[..kept * n].to_vec())
    }

    /// The field `v = c·P w − a·r` of `points` (rows of `n`, `w` alike) under the proxies
    /// `indices`, without forming their projectors ([`Self::proxy_velocity`]).
    pub(crate) fn velocity_at(
        &self,
        points: &[f64],
        indices: &[usize],
        w: &[f64],
        c: f64,
        a: f64,
    ) -> Result<Vec<f64>, GeometryError> {
        let n = self.dim();
        if w.len() != points.len() || points.len() != indices.len() * n {
            return Err(GeometryError::Shape {
                what: "w",
                expected: indices.len() * n,
                got: w.len(),
            });
        }
        let mut v = Vec::with_capacity(w.len());
        for ((x, wr), &i) in points.chunks(n).zip(w.chunks(n)).zip(indices) {
            self.proxy_velocity(i, x, wr, c, a, &mut v);
        }
        Ok(v)
    }
}

fn joint_keys(
    actions: &[f64],
    dim: usize,
    conditions: &[f64],
    cond_dim: usize,
    weight: f64,
) -> Vec<f64> {
    let scale = weight.sqrt();
    actions
        .chunks(dim)
        .zip(conditions.chunks(cond_dim))
        .flat_map(|(a, c)| c.iter().copied().chain(a.iter().map(move |v| v * scale)))
        .collect()
}

/// Brute-force k nearest neighbours of every key among all keys, itself excluded; ties broken by
/// index so the atlas is deterministic.
fn nearest_neighbours(index: &KeyIndex, anchors_as_keys: &[f64], k: usize) -> Vec<Vec<usize>> {
    let width = index.width;
    let count = index.norms.len();
    anchors_as_keys
        .par_chunks(CHUNK * width)
        .enumerate()
        .flat_map_iter(|(chunk, block)| {
            let d = index.distances(block);
            // One candidate buffer per block; each query keeps only its k neighbours (a
            // truncated buffer would keep all N slots of capacity: N² indices in all).
            let mut order: Vec<usize> = Vec::with_capacity(count);
            let mut lists = Vec::with_capacity(d.ncols());
            for b in 0..d.ncols() {
                let me = chunk * CHUNK + b;
                let column = d.column(b);
                order.clear();
                order.extend((0..count).filter(|&i| i != me));
                let cmp = |x: &usize, y: &usize| column[*x].total_cmp(&column[*y]).then(x.cmp(y));
                order.select_nth_unstable_by(k - 1, cmp);
                let mut nearest = order[..k].to_vec();
                nearest.sort_by(cmp);
                lists.push(nearest);
            }
            lists
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frames::Geometry;
    use crate::proxy::ProxyGeometry;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Points on a random 2-plane in R^5 through a random offset, plus tiny noise.
    pub(super) fn planar_points(count: usize, seed: u64) -> (Vec<f64>, [f64; 5], [[f64; 5]; 2]) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let offset: [f64; 5] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
        let e1 = [1.0, 1.0, 0.0, 0.0, 0.0].map(|v: f64| v / 2f64.sqrt());
        let e2 = [0.0, 0.0, 1.0, 0.0, 0.0];
        let mut pts = Vec::new();
        for _ in 0..count {
            let (a, b): (f64, f64) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            for k in 0..5 {
                pts.push(offset[k] + a * e1[k] + b * e2[k]);
            }
        }
        (pts, offset, [e1, e2])
    }

    pub(super) fn config(rank: RankRule) -> AtlasConfig {
        AtlasConfig { neighbours: 12, rank, action_weight: 1.0 }
    }

    #[test]
    fn energy_rule_recovers_plane_dimension() {
        let (pts, _, _) = planar_points(200, 1);
        let atlas = AffineProxyAtlas::build(pts, 5, None, &config(RankRule::Energy(0.95))).unwrap();
        assert_eq!(atlas.rank_statistics().median, 2);
        assert_eq!(atlas.rank_statistics().max, 2);
    }

    #[test]
    fn projectors_are_orthogonal_and_span_the_plane() {
        let (pts, offset, [e1, e2]) = planar_points(100, 2);
        let atlas = AffineProxyAtlas::build(pts, 5, None, &config(RankRule::Fixed(2))).unwrap();
        let n = 5;
        for i in [0, 17, 99] {
            let p = atlas.tangent_projector(i);
            for r in 0..n {
                for c in 0..n {
                    let p2: f64 = (0..n).map(|k| p[r * n + k] * p[k * n + c]).sum();
                    assert!((p2 - p[r * n + c]).abs() < 1e-10, "P² = P");
                    assert!((p[r * n + c] - p[c * n + r]).abs() < 1e-12, "P symmetric");
                }
            }
            for e in [e1, e2] {
                let pe: Vec<f64> =
                    (0..n).map(|r| (0..n).map(|c| p[r * n + c] * e[c]).sum()).collect();
                assert!(pe.iter().zip(&e).all(|(a, b)| (a - b).abs() < 1e-9));
            }
            // A point off the plane has residual equal to its normal offset.
            let x: Vec<f64> = offset
                .iter()
                .enumerate()
                .map(|(k, o)| o + if k == 4 { 0.3 } else { 0.0 })
                .collect();
            let r = atlas.residual(i, &x);
            assert!((r[4] - 0.3).abs() < 1e-9 && r[..4].iter().all(|v| v.abs() < 1e-9));
        }
    }

    #[test]
    fn the_field_and_normal_mismatch_through_the_basis_are_the_dense_projectors_ones() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        // Curved data, so that the energy rule keeps ranks that differ between anchors.
        let points: Vec<f64> = (0..150)
            .flat_map(|_| {
                let (u, v): (f64, f64) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
                [u, v, u * u - v, u * v, 0.3 * v * v + rng.random_range(-0.02..0.02)]
            })
            .collect();
        let atlas =
            AffineProxyAtlas::build(points, 5, None, &config(RankRule::Energy(0.9))).unwrap();
        assert!(
            atlas.rank_statistics().min < atlas.rank_statistics().max,
            "{:?}",
            atlas.rank_statistics()
        );
        let geometry =
            ProxyGeometry { atlas: std::sync::Arc::new(atlas), selector: Selector::NearestAnchor };
        let x: Vec<f64> = (0..40 * 5).map(|_| rng.random_range(-2.0..2.0)).collect();
        let w: Vec<f64> = (0..40 * 5).map(|_| rng.random_range(-3.0..3.0)).collect();
        let frames = geometry.frames(&x, None).unwrap();
        let alpha: Vec<f64> = (0..40).map(|_| rng.random_range(0.0..20.0)).collect();
        let close = |dense: &[f64], factored: &[f64]| {
            assert_eq!(dense.len(), factored.len());
            for (a, b) in dense.iter().zip(factored) {
                assert!((a - b).abs() < 1e-12 * (1.0 + a.abs()), "{a} against {b}");
            }
        };
        close(&frames.velocity(&w, 0.7, 2.5), &geometry.velocity(&x, None, &w, 0.7, 2.5).unwrap());
        close(
            &frames.normal_mismatch(&w, &alpha),
            &geometry.normal_mismatch(&x, None, &w, &alpha).unwrap(),
        );
        close(&frames.projectors, &geometry.projectors_at(&frames.proxies));
        assert!(
            geometry.velocity(&x, None, &w[..195], 0.7, 2.5).unwrap_err().to_string().contains('w')
        );
        assert!(
            geometry
                .normal_mismatch(&x, None, &w, &alpha[..39])
                .unwrap_err()
                .to_string()
                .contains("alpha")
        );
    }

    #[test]
    fn bad_parameters_are_rejected() {
        let (pts, _, _) = planar_points(20, 4);
        let bad = [
            AtlasConfig { neighbours: 20, ..config(RankRule::Fixed(1)) },
            config(RankRule::Fixed(0)),
            config(RankRule::Fixed(6)),
            config(RankRule::Energy(1.5)),
        ];
        for cfg in bad {
            assert!(AffineProxyAtlas::build(pts.clone(), 5, None, &cfg).is_err(), "{cfg:?}");
        }
    }
}
