//! Local affine proxies for an unknown manifold (the paper's Section 4.2 and Algorithm 1).
//!
//! Each training point `x_i*` becomes an anchor with an orthonormal tangent basis `T_i` from the
//! SVD of its k nearest-neighbour differences; `P_i = T_iT_iᵀ`, `Q_i = I − P_i` and the proxy
//! `M̂_i = x_i* + range(T_i)`. Points may carry a condition vector `c_i` (an observation); then
//! neighbours and the joint selector use `‖c − c_i‖² + w‖x − x_i*‖²`.

use std::path::Path;

use nalgebra::DMatrix;
use rayon::prelude::*;

use crate::error::GeometryError;
use crate::pca::leading_directions;
use crate::search::{Best, KeyDistance, KeyTree};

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

/// First bytes of an atlas cache file (format version 1).
const CACHE_MAGIC: &[u8; 8] = b"MSFMATL1";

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

    /// FNV-1a over the inputs of [`AffineProxyAtlas::build`]: a cache written for other data or
    /// another config has another fingerprint.
    pub fn fingerprint(
        anchors: &[f64],
        dim: usize,
        conditions: &[f64],
        config: &AtlasConfig,
    ) -> u64 {
        let (rank_kind, rank_value) = match config.rank {
            RankRule::Fixed(d) => (1u64, d as f64),
            RankRule::Energy(e) => (2u64, e),
        };
        let header = [
            dim as u64,
            config.neighbours as u64,
            rank_kind,
            rank_value.to_bits(),
            config.action_weight.to_bits(),
        ];
        let words = header.into_iter().chain(anchors.iter().chain(conditions).map(|v| v.to_bits()));
        words.fold(0xcbf2_9ce4_8422_2325u64, |hash, word| {
            word.to_le_bytes()
                .iter()
                .fold(hash, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
        })
    }

    /// The atlas (anchors, conditions, ranks, bases) as bytes, headed by `fingerprint`.
    pub fn to_bytes(&self, fingerprint: u64) -> Vec<u8> {
        let mut bytes = Vec::with_capacity(
            8 * (8 + self.anchors.len() + self.conditions.len() + self.bases.len()),
        );
        bytes.extend_from_slice(CACHE_MAGIC);
        let header = [
            fingerprint,
            self.dim as u64,
            self.cond_dim as u64,
            self.action_weight.to_bits(),
            self.len() as u64,
        ];
        for word in header.into_iter().chain(self.ranks.iter().map(|&r| r as u64)) {
            bytes.extend_from_slice(&word.to_le_bytes());
        }
        for v in self.anchors.iter().chain(&self.conditions).chain(&self.bases) {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        bytes
    }

    /// Writes the atlas to `path` through a temporary file.
    pub fn save(&self, path: &Path, fingerprint: u64) -> Result<(), GeometryError> {
        let cache_error = |e: std::io::Error| GeometryError::Cache {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let tmp = path.with_extension("tmp");
        std::fs::write(&tmp, self.to_bytes(fingerprint)).map_err(cache_error)?;
        std::fs::rename(&tmp, path).map_err(cache_error)
    }

    /// Reads an atlas written by [`AffineProxyAtlas::save`]; `None` when the file is absent or was
    /// written for another fingerprint (the caller rebuilds).
    pub fn load(path: &Path, fingerprint: u64) -> Result<Option<Self>, GeometryError> {
        let Ok(bytes) = std::fs::read(path) else { return Ok(None) };
        let (atlas, written_for) = Self::from_bytes(&bytes, path)?;
        Ok((written_for == fingerprint).then_some(atlas))
    }

    /// Parses [`AffineProxyAtlas::to_bytes`]; returns the atlas and the fingerprint it was written
    /// with. `path` names the source in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<(Self, u64), GeometryError> {
        let corrupt = |what: &str| GeometryError::Cache {
            path: path.to_path_buf(),
            message: format!("corrupt: {what}"),
        };
        let body = bytes.strip_prefix(CACHE_MAGIC.as_slice()).ok_or_else(|| corrupt("magic"))?;
        if body.len() % 8 != 0 {
            return Err(corrupt("length"));
        }
        let mut words =
            body.chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")));
        let mut next = || words.next().ok_or_else(|| corrupt("truncated"));
        let fingerprint = next()?;
        let (dim, cond_dim) = (next()? as usize, next()? as usize);
        let action_weight = f64::from_bits(next()?);
        let count = next()? as usize;
        let ranks =
            (0..count).map(|_| next().map(|r| r as usize)).collect::<Result<Vec<_>, _>>()?;
        if ranks.iter().any(|&r| r > dim) {
            return Err(corrupt("rank above the dimension"));
        }
        let mut floats = |len: usize| {
            (0..len).map(|_| next().map(f64::from_bits)).collect::<Result<Vec<_>, _>>()
        };
        let size = |a: usize, b: usize| a.checked_mul(b).ok_or_else(|| corrupt("sizes"));
        let anchors = floats(size(count, dim)?)?;
        let conditions = floats(size(count, cond_dim)?)?;
        let bases = floats(size(ranks.iter().sum::<usize>(), dim)?)?;
        if next().is_ok() {
            return Err(corrupt("trailing bytes"));
        }
        let mut atlas = Self {
            dim,
            cond_dim,
            action_weight,
            anchors,
            conditions,
            ranks,
            bases,
            basis_offsets: Vec::new(),
            action_tree: KeyTree::default(),
            joint_tree: KeyTree::default(),
        };
        atlas.build_trees();
        atlas.finish();
        Ok((atlas, fingerprint))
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
    fn planar_points(count: usize, seed: u64) -> (Vec<f64>, [f64; 5], [[f64; 5]; 2]) {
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

    fn config(rank: RankRule) -> AtlasConfig {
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

    #[test]
    fn the_cache_round_trips_and_refuses_other_fingerprints() {
        let (points, _, _) = planar_points(120, 4);
        let conditions: Vec<f64> = points.chunks(5).map(|p| p[0] * 0.5).collect();
        let config = config(RankRule::Energy(0.9));
        let atlas =
            AffineProxyAtlas::build(points.clone(), 5, Some((conditions.clone(), 1)), &config)
                .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("atlas.bin");
        let print = AffineProxyAtlas::fingerprint(&points, 5, &conditions, &config);
        atlas.save(&path, print).unwrap();
        let loaded = AffineProxyAtlas::load(&path, print).unwrap().unwrap();
        assert_eq!(loaded.ranks, atlas.ranks);
        assert_eq!((&loaded.bases, &loaded.basis_offsets), (&atlas.bases, &atlas.basis_offsets));
        let query: Vec<f64> = points[..50].iter().map(|v| v + 0.01).collect();
        let query_conditions = &conditions[..10];
        let (keys, width) = atlas.selection_keys(Selector::Joint).unwrap();
        let queries = atlas.query_keys(&query, query_conditions, Selector::Joint);
        let nearest: Vec<usize> = queries
            .chunks(width)
            .map(|q| {
                let d = |k: &[f64]| k.iter().zip(q).map(|(a, b)| (a - b).powi(2)).sum::<f64>();
                (0..keys.len() / width)
                    .min_by(|&a, &b| {
                        d(&keys[a * width..][..width]).total_cmp(&d(&keys[b * width..][..width]))
                    })
                    .unwrap()
            })
            .collect();
        assert_eq!(nearest, atlas.select(&query, Some(query_conditions), Selector::Joint).unwrap());
        assert_eq!(
            loaded.select(&query, Some(query_conditions), Selector::Joint).unwrap(),
            atlas.select(&query, Some(query_conditions), Selector::Joint).unwrap()
        );
        let other = AffineProxyAtlas::fingerprint(
            &points,
            5,
            &conditions,
            &AtlasConfig { neighbours: 9, ..config },
        );
        assert_ne!(other, print);
        assert!(AffineProxyAtlas::load(&path, other).unwrap().is_none());
        assert!(AffineProxyAtlas::load(&dir.path().join("absent.bin"), print).unwrap().is_none());
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 12]).unwrap();
        assert!(
            AffineProxyAtlas::load(&path, print).unwrap_err().to_string().contains("atlas.bin")
        );
        let longer = [bytes.as_slice(), &[0; 8]].concat();
        assert!(
            AffineProxyAtlas::from_bytes(&longer, &path)
                .unwrap_err()
                .to_string()
                .contains("trailing")
        );
        assert_eq!(AffineProxyAtlas::from_bytes(&bytes, &path).unwrap().1, print);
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
