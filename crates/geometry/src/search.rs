//! The exact nearest-key search of the distance selectors.
//!
//! The joint selector picks the anchor minimizing `D_i = ‖c − c_i‖² + w‖x − x_i*‖²`, the
//! nearest-anchor selector the one minimizing `‖x − x_i*‖²`. Both run at every `x_t` of every
//! training batch and at every field evaluation of a plan, against every key of the training
//! set. Each key `k_i = [c_i, √w x_i*]` gets a short feature vector `f_i = [p_i, ρ_i]` (its
//! coordinates in the [`KeySketch`] frame) with `‖f(c, x) − f_i‖² ≤ D_i`, and the keys are
//! grouped into the leaves of a k-d tree over the features, the leaves into groups. A search
//! bounds every group's box, then the leaf boxes of the groups whose bound does not exceed the
//! best `D` found, scans only the leaves whose own bound does not, and in them measures only
//! the keys whose feature bound survives. The answer is the exact argmin of `D` (ties to the
//! lowest index), the one a scan of every key returns.
//!
//! Why it prunes: near the data the query's leaf holds the winner and its `D` is small. Far
//! from it (Gaussian `x₀`) the state's component outside the keys' principal directions
//! dominates `‖x − x_i*‖²` alike for every key, and `ρ(x)` carries it into every bound. On the
//! Push-T training set a query measures about 15 of 19,232 keys, in 4 (near the data) to 58
//! (at `t` near 0) of 601 leaves.

use nalgebra::DMatrix;
use pulp::Simd;

use crate::pca::leading_directions;

/// Keys per leaf: a leaf's feature bounds are a few vector operations per feature, and a
/// training set of 20,000 keys has a few hundred leaves in a few dozen groups.
const LEAF_KEYS: usize = 32;
const _: () = assert!(LEAF_KEYS <= 64, "a leaf's survivors are a 64-bit mask");

/// The widest vector of f32 lanes pulp may pick (AVX-512): the leaf boxes are stored in whole
/// vectors of it.
const BOX_LANES: usize = 16;
const _: () = assert!(LEAF_KEYS.is_multiple_of(BOX_LANES), "a leaf's slots are whole vectors");

/// Leaves per group: a group's box bounds all of its leaves' boxes, and its leaves' boxes are
/// one vector of [`BOX_LANES`] per feature.
const GROUP_LEAVES: usize = BOX_LANES;

/// Principal directions of the keys kept by the sketch beyond the condition width (fewer
/// when the key is shorter).
const SKETCH_RANK: usize = 8;

/// Relative slack of every bound, far above its rounding error in f64 (about 1e-15) and far
/// below any distance gap that decides a proxy.
const BOUND_MARGIN: f64 = 1e-9;

/// The f32 features' further slack, per unit of `1 + ‖f(c, x)‖² + D`: a feature rounds by a
/// relative 6e-8, which moves the squared distance of a key within `D` of the query by at
/// most about `1e-7 (‖f‖² + D)`.
const F32_SLACK: f64 = 1e-5;

/// The largest query feature the f32 bounds take: the squared gaps of a sketch's features stay
/// far below `f32::MAX` (about 3.4e38). A query beyond it (a coordinate of about 1e18 or more,
/// NaN included) is answered by measuring every key.
const F32_QUERY_LIMIT: f64 = 1e18;

/// The keys `k_i = [c_i, √w x_i*]` in the frame of their leading principal directions `U`
/// (`r` orthonormal rows): `p_i = U(k_i − μ)` and the length `ρ_i = ‖(I − UᵀU)(k_i − μ)‖` of
/// the rest. Since `D_i = ‖k − k_i‖² = ‖p − p_i‖² + ‖r − r_i‖² ≥ ‖p − p_i‖² + (ρ − ρ_i)²`,
/// `r + 1` numbers per key bound the distance from below; far from the data, where the
/// state's own component outside the keys' span dominates, the bound is nearly tight. The
/// directions are those of the whole key, not of the action beside the raw condition: an
/// action follows its condition (a Push-T action is where the agent goes next), and boxes in
/// the joint frame are tighter.
#[derive(Clone, Debug, Default)]
struct KeySketch {
    mean: Vec<f64>,
    /// `r` rows of the key width: the principal directions.
    directions: Vec<f64>,
    /// `√w`, the scale of the action part of a key.
    scale: f64,
}

impl KeySketch {
    /// The sketch of `distance`'s keys.
    fn new(distance: &KeyDistance<'_>) -> Self {
        let (c, n, count) = (distance.cond_dim, distance.dim, distance.len());
        let scale = distance.weight.sqrt();
        if count == 0 {
            return Self { scale, ..Self::default() };
        }
        let width = c + n;
        let mut mean = vec![0.0; width];
        let key = |i: usize, d: usize| {
            if d < c {
                distance.conditions[i * c + d]
            } else {
                scale * distance.anchors[i * n + d - c]
            }
        };
        for i in 0..count {
            mean.iter_mut().enumerate().for_each(|(d, m)| *m += key(i, d) / count as f64);
        }
        let centred = DMatrix::from_fn(width, count, |d, i| key(i, d) - mean[d]);
        let (_, mut directions) = leading_directions(&centred);
        directions.truncate((c + SKETCH_RANK).min(width) * width);
        Self { mean, directions, scale }
    }

    /// `r + 1`, the numbers [`KeySketch::project`] gives per key.
    fn width(&self) -> usize {
        self.directions.len() / self.mean.len().max(1) + 1
    }

    /// `[p, ρ]` of the key of `(condition, x)` into `out`, with `rest` for scratch. Each
    /// coordinate is taken from what the earlier directions left, and the rest is formed as a
    /// vector, not as `‖k − μ‖² − ‖p‖²`, which would lose its digits to cancellation when `ρ`
    /// is small.
    #[inline(always)]
    fn project(&self, condition: &[f64], x: &[f64], rest: &mut Vec<f64>, out: &mut Vec<f64>) {
        rest.clear();
        rest.extend(
            condition
                .iter()
                .copied()
                .chain(x.iter().map(|v| self.scale * v))
                .zip(&self.mean)
                .map(|(v, m)| v - m),
        );
        out.clear();
        for u in self.directions.chunks(self.mean.len()) {
            let p = dot(u, rest);
            rest.iter_mut().zip(u).for_each(|(r, u)| *r -= p * u);
            out.push(p);
        }
        out.push(dot(rest, rest).sqrt());
    }
}

/// What a selector ranks keys by: the joint distance, or (with no condition term and weight 1)
/// the distance to the anchor.
#[derive(Clone, Copy, Debug)]
pub(crate) struct KeyDistance<'a> {
    /// `N` rows of the condition width (empty for the action distance).
    pub conditions: &'a [f64],
    pub cond_dim: usize,
    /// `N` rows of `n`.
    pub anchors: &'a [f64],
    pub dim: usize,
    /// `w`.
    pub weight: f64,
}

impl KeyDistance<'_> {
    fn len(&self) -> usize {
        self.anchors.len() / self.dim
    }

    /// `D_i` of key `i` for the query `(c, x)`; every search and every test ranks by this one
    /// expression, so all agree to the bit.
    pub(crate) fn of_key(&self, i: usize, condition: &[f64], x: &[f64]) -> f64 {
        let (c, n) = (self.cond_dim, self.dim);
        joint_distance(
            condition,
            &self.conditions[i * c..(i + 1) * c],
            x,
            &self.anchors[i * n..(i + 1) * n],
            self.weight,
        )
    }
}

/// `‖c − c_i‖² + w‖x − x_i*‖²`.
#[inline(always)]
fn joint_distance(
    condition: &[f64],
    key_condition: &[f64],
    x: &[f64],
    anchor: &[f64],
    weight: f64,
) -> f64 {
    squared_distance(condition, key_condition) + weight * squared_distance(x, anchor)
}

/// The keys in leaves of a k-d tree over their lower-bounding features (see the module's
/// doc), stored flat, and the leaves in groups of [`GROUP_LEAVES`] consecutive ones: a search
/// bounds every group's box in one vectorised pass, then in tree order bounds the leaves of
/// the groups whose bound survives and scans the leaves whose own bound survives (neighbours
/// in memory are neighbours in feature space). On Push-T a tree walk visited fewer keys and
/// took longer than branch-free bounds of every leaf, those bounds were in turn a third of a
/// search near the data, and sorting the open leaves by bound saved no time.
///
/// Features and boxes are f32: the bounds only filter, so half the bytes and twice the lanes
/// cost nothing but a wider margin ([`F32_SLACK`]); every distance that decides is f64, from
/// a copy of the key kept in its leaf so that a scan reads one stretch of memory.
#[derive(Clone, Debug, Default)]
pub(crate) struct KeyTree {
    sketch: KeySketch,
    /// Feature width: the sketch's `r + 1`.
    width: usize,
    leaves: usize,
    /// The leaves' boxes, then their groups' (empty boxes after the last leaf).
    leaf_boxes: Boxes,
    group_boxes: Boxes,
    /// Features by leaf and feature: `features[(l · width + d) · LEAF_KEYS + k]`; padding slots
    /// hold infinity.
    features: Vec<f32>,
    /// The key of slot `l · LEAF_KEYS + k` (`u32::MAX` for padding).
    keys: Vec<u32>,
    /// `[c_i, x_i*]` of each slot's key (zeros for padding).
    slot_keys: Vec<f64>,
    cond_dim: usize,
    weight: f64,
}

impl KeyTree {
    /// The leaves of `distance`'s keys, with the sketch of its keys.
    pub(crate) fn new(distance: KeyDistance<'_>) -> Self {
        let (c, n) = (distance.cond_dim, distance.dim);
        let count = distance.len();
        let sketch = KeySketch::new(&distance);
        let width = sketch.width();
        let mut features = Vec::with_capacity(count * width);
        let (mut rest, mut key_features) = (Vec::new(), Vec::new());
        for i in 0..count {
            sketch.project(
                &distance.conditions[i * c..(i + 1) * c],
                &distance.anchors[i * n..(i + 1) * n],
                &mut rest,
                &mut key_features,
            );
            features.extend_from_slice(&key_features);
        }
        let mut order: Vec<u32> = (0..count as u32).collect();
        split(&mut order, &features, width);
        let leaves = count.div_ceil(LEAF_KEYS);
        let groups = leaves.div_ceil(GROUP_LEAVES);
        let mut tree = Self {
            sketch,
            width,
            leaves,
            leaf_boxes: Boxes::empty(groups * GROUP_LEAVES, width),
            group_boxes: Boxes::empty(groups, width),
            features: vec![f32::INFINITY; leaves * width * LEAF_KEYS],
            keys: vec![u32::MAX; leaves * LEAF_KEYS],
            slot_keys: vec![0.0; leaves * LEAF_KEYS * (c + n)],
            cond_dim: c,
            weight: distance.weight,
        };
        for (slot, &key) in order.iter().enumerate() {
            let (leaf, k, i) = (slot / LEAF_KEYS, slot % LEAF_KEYS, key as usize);
            tree.keys[slot] = key;
            let copy = &mut tree.slot_keys[slot * (c + n)..(slot + 1) * (c + n)];
            copy[..c].copy_from_slice(&distance.conditions[i * c..(i + 1) * c]);
            copy[c..].copy_from_slice(&distance.anchors[i * n..(i + 1) * n]);
            for d in 0..width {
                let v = features[i * width + d] as f32;
                tree.features[(leaf * width + d) * LEAF_KEYS + k] = v;
                tree.leaf_boxes.include(leaf, d, v);
                tree.group_boxes.include(leaf / GROUP_LEAVES, d, v);
            }
        }
        tree
    }

    /// The key nearest to `(condition, x)` under the distance the tree was built for, starting
    /// from `best`: a scan's argmin, lowest index on ties. `Best::NONE` comes back only
    /// for a query no key compares with (a NaN coordinate).
    pub(crate) fn nearest(&self, condition: &[f64], x: &[f64], best: Best) -> Best {
        pulp::Arch::new().dispatch(Nearest::<false> {
            tree: self,
            condition,
            x,
            best,
            others: &mut { Others::NONE },
        })
    }

    /// [`KeyTree::nearest`], and a lower bound on the distance `D` of every other key: the
    /// least of the distances measured and lost and of the bounds of the keys and leaves not
    /// measured, taken below their f32 margin (a plan's certificate, see `plan.rs`).
    pub(crate) fn nearest_with_others(
        &self,
        condition: &[f64],
        x: &[f64],
        best: Best,
    ) -> (Best, f64) {
        let mut others = Others::NONE;
        let best = pulp::Arch::new().dispatch(Nearest::<true> {
            tree: self,
            condition,
            x,
            best,
            others: &mut others,
        });
        // Every key's f32 bound is at most `D + BOUND_MARGIN (1 + D) + F32_SLACK (scale + D)`.
        let below = (f64::from(others.bound) - BOUND_MARGIN - F32_SLACK * others.scale)
            / (1.0 + BOUND_MARGIN + F32_SLACK);
        (best, others.measured.min(below * (1.0 - BOUND_MARGIN)))
    }

    /// [`KeyTree::nearest`], compiled into each vector extension's copy of [`Nearest`].
    /// With `TRACK`, `others` learns what [`KeyTree::nearest_with_others`] reports; without, the
    /// bookkeeping compiles away.
    #[inline(always)]
    fn search<S: Simd, const TRACK: bool>(
        &self,
        simd: S,
        condition: &[f64],
        x: &[f64],
        best: Best,
        others: &mut Others,
    ) -> Best {
        if self.leaves == 0 {
            return best;
        }
        // Taken out and put back rather than borrowed in a closure, which would compile the
        // search without the vector extension.
        let mut scratch = SCRATCH.take();
        let best = self.search_with::<S, TRACK>(simd, &mut scratch, condition, x, best, others);
        SCRATCH.set(scratch);
        best
    }

    /// [`KeyTree::search`] in `scratch`'s buffers.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn search_with<S: Simd, const TRACK: bool>(
        &self,
        simd: S,
        scratch: &mut Scratch,
        condition: &[f64],
        x: &[f64],
        mut best: Best,
        others: &mut Others,
    ) -> Best {
        let Scratch { rest, features, query, group_bounds, pending, leaf_bounds, bounded } =
            scratch;
        self.sketch.project(condition, x, rest, features);
        let scale = 1.0 + features.iter().map(|v| v * v).sum::<f64>();
        if !features.iter().all(|v| v.abs() <= F32_QUERY_LIMIT) {
            // Its f32 bounds would overflow into infinities and NaNs that rule out nothing, or
            // the wrong leaves (padding among them): every key is measured in f64 instead.
            if TRACK {
                others.scale = scale;
            }
            for slot in 0..self.keys.len() {
                self.measure::<TRACK>(slot, condition, x, &mut best, others);
            }
            return best;
        }
        query.clear();
        query.extend(features.iter().map(|&v| v as f32));
        let query = query.as_slice();
        let groups = self.leaves.div_ceil(GROUP_LEAVES);
        group_bounds.resize(self.group_boxes.len(), 0.0);
        for (block, out) in group_bounds.as_chunks_mut::<BOX_LANES>().0.iter_mut().enumerate() {
            self.group_boxes.bounds(simd, query, block, out);
        }
        // Leaf bounds, a group's at a time when first needed.
        leaf_bounds.resize(groups * GROUP_LEAVES, 0.0);
        bounded.clear();
        bounded.resize(groups, false);
        if best.key == usize::MAX {
            // No start key: the query's own leaf (the least leaf bound, found group by group
            // from the least group bound) gives a tight first `best`.
            pending.clear();
            pending.extend_from_slice(group_bounds);
            let (mut own, mut least) = (0, f32::INFINITY);
            loop {
                let g = least_position(simd, pending);
                // No leaf of a group bounded at or above the least leaf bound (or by NaN) is
                // below it.
                if pending[g].partial_cmp(&least) != Some(std::cmp::Ordering::Less) {
                    break;
                }
                self.bound_group(simd, query, g, bounded, leaf_bounds);
                pending[g] = f32::INFINITY;
                let j =
                    least_position(simd, &leaf_bounds[g * GROUP_LEAVES..(g + 1) * GROUP_LEAVES]);
                if leaf_bounds[g * GROUP_LEAVES + j] < least {
                    (own, least) = (g * GROUP_LEAVES + j, leaf_bounds[g * GROUP_LEAVES + j]);
                }
            }
            self.scan_leaf::<S, TRACK>(
                simd,
                own,
                query,
                scale,
                best.threshold_f32(scale),
                condition,
                x,
                &mut best,
                others,
            );
            // Its keys spoke for themselves.
            leaf_bounds[own] = f32::INFINITY;
        }
        // The groups and then the leaves the best so far leaves open, as bit masks (one
        // compare each, no branch), visited in tree order; each is checked again against the
        // best by then (its threshold changes only with a scan).
        let mut threshold = best.threshold_f32(scale);
        for (chunk, bounds) in group_bounds.chunks_mut(64).enumerate() {
            let mut open = at_most(simd, bounds, threshold);
            while open != 0 {
                let k = open.trailing_zeros() as usize;
                open &= open - 1;
                let g = chunk * 64 + k;
                if bounds[k] > threshold {
                    continue;
                }
                self.bound_group(simd, query, g, bounded, leaf_bounds);
                let leaves = &mut leaf_bounds[g * GROUP_LEAVES..(g + 1) * GROUP_LEAVES];
                let mut open_leaves = at_most(simd, leaves, threshold);
                while open_leaves != 0 {
                    let j = open_leaves.trailing_zeros() as usize;
                    open_leaves &= open_leaves - 1;
                    if leaves[j] <= threshold {
                        self.scan_leaf::<S, TRACK>(
                            simd,
                            g * GROUP_LEAVES + j,
                            query,
                            scale,
                            threshold,
                            condition,
                            x,
                            &mut best,
                            others,
                        );
                        threshold = best.threshold_f32(scale);
                        leaves[j] = f32::INFINITY;
                    }
                }
                if TRACK {
                    others.bound = leaves.iter().fold(others.bound, |least, &b| least.min(b));
                    // Its leaves are accounted for.
                    bounds[k] = f32::INFINITY;
                }
            }
        }
        if TRACK {
            others.scale = scale;
            // A group left closed lowers the bound only through leaves below it.
            for (g, &bound) in group_bounds.iter().enumerate() {
                if bound < others.bound {
                    self.bound_group(simd, query, g, bounded, leaf_bounds);
                    others.bound = leaf_bounds[g * GROUP_LEAVES..(g + 1) * GROUP_LEAVES]
                        .iter()
                        .fold(others.bound, |least, &b| least.min(b));
                }
            }
        }
        best
    }

    /// The bounds of group `g`'s leaves into their places in `leaf_bounds`, unless `bounded`
    /// says they are there already (a method, not a closure, so that it compiles with the
    /// search's vector extension).
    #[inline(always)]
    fn bound_group<S: Simd>(
        &self,
        simd: S,
        query: &[f32],
        g: usize,
        bounded: &mut [bool],
        leaf_bounds: &mut [f32],
    ) {
        if !std::mem::replace(&mut bounded[g], true) {
            self.leaf_boxes.bounds(
                simd,
                query,
                g,
                &mut leaf_bounds.as_chunks_mut::<GROUP_LEAVES>().0[g],
            );
        }
    }

    /// Offers every key of `leaf` whose feature bound does not rule it out, `threshold` being
    /// the best's [`Best::threshold_f32`]; `others` learns the distances that lose and the
    /// bounds of the keys not measured.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn scan_leaf<S: Simd, const TRACK: bool>(
        &self,
        simd: S,
        leaf: usize,
        query: &[f32],
        scale: f64,
        threshold: f32,
        condition: &[f64],
        x: &[f64],
        best: &mut Best,
        others: &mut Others,
    ) {
        let (mut bounds, mut odd_rows) = ([0.0f32; LEAF_KEYS], [0.0f32; LEAF_KEYS]);
        let block =
            &self.features[leaf * self.width * LEAF_KEYS..(leaf + 1) * self.width * LEAF_KEYS];
        let (sums, _) = S::as_mut_simd_f32s(&mut bounds);
        let (odd_sums, _) = S::as_mut_simd_f32s(&mut odd_rows);
        // Every row at once: stopping after the leading rows (the directions of most variance)
        // when they alone ruled out every key paid for its extra compare less often than it
        // saved the rest (a leaf is opened by a bound its keys' bounds mostly share), and
        // searches on Push-T took 0.95 × the time without it.
        add_squared_gaps(simd, sums, odd_sums, block, query);
        // The keys to measure, as a bit mask, so the loop below runs only over them (a few
        // per leaf) rather than branching on every slot. The threshold of the leaf's start is
        // looser than the running one, never tighter.
        let mut measured = 0u64;
        let mut threshold = threshold;
        if best.key == usize::MAX {
            // Nothing to beat yet (a search's first leaf): the key of least bound first, whose
            // distance then rules out most of the others before they are measured.
            let k = least_position(simd, &bounds);
            self.measure::<TRACK>(leaf * LEAF_KEYS + k, condition, x, best, others);
            measured = 1 << k;
            threshold = best.threshold_f32(scale);
        }
        let mut survivors = !measured & at_most(simd, &bounds, threshold);
        if TRACK {
            let unmeasured = bounds
                .iter()
                .enumerate()
                .filter(|&(k, _)| (survivors | measured) & (1 << k) == 0)
                .fold(f32::INFINITY, |least, (_, &b)| least.min(b));
            others.bound = others.bound.min(unmeasured);
        }
        while survivors != 0 {
            let k = survivors.trailing_zeros() as usize;
            survivors &= survivors - 1;
            self.measure::<TRACK>(leaf * LEAF_KEYS + k, condition, x, best, others);
        }
    }

    /// Offers the key of `slot` (none for padding), its distance measured in f64.
    #[inline(always)]
    fn measure<const TRACK: bool>(
        &self,
        slot: usize,
        condition: &[f64],
        x: &[f64],
        best: &mut Best,
        others: &mut Others,
    ) {
        let key = self.keys[slot] as usize;
        // A start key met again in its leaf is the best already (at the same distance), not
        // another key.
        if key == u32::MAX as usize || (TRACK && key == best.key) {
            return;
        }
        let key_len = self.cond_dim + x.len();
        let (c, a) = self.slot_keys[slot * key_len..(slot + 1) * key_len].split_at(self.cond_dim);
        let (before, distance) = (*best, joint_distance(condition, c, x, a, self.weight));
        best.offer(distance, key);
        if TRACK {
            others.measured =
                others.measured.min(if best.key == key { before.distance } else { distance });
        }
    }
}

/// A search's buffers, kept by each thread between its searches, so that a search allocates
/// nothing.
#[derive(Debug, Default)]
struct Scratch {
    rest: Vec<f64>,
    features: Vec<f64>,
    query: Vec<f32>,
    group_bounds: Vec<f32>,
    pending: Vec<f32>,
    leaf_bounds: Vec<f32>,
    bounded: Vec<bool>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::default();
}

/// Axis-aligned boxes in feature space, in blocks of [`BOX_LANES`] boxes (empty boxes, bounded
/// by infinity, after the last): a block's lows and highs of each feature side by side,
/// `values[((block · width + d) · 2 + h) · BOX_LANES + lane]` (`h` 0 for the lows, 1 for the
/// highs), so that bounding a block reads one stretch of memory.
#[derive(Clone, Debug, Default)]
struct Boxes {
    values: Vec<f32>,
    width: usize,
}

impl Boxes {
    /// `count` empty boxes of `width` features.
    fn empty(count: usize, width: usize) -> Self {
        let block = [[f32::INFINITY; BOX_LANES], [f32::NEG_INFINITY; BOX_LANES]].concat();
        Self { values: block.repeat(count.div_ceil(BOX_LANES) * width), width }
    }

    /// The number of boxes, empty ones included: whole blocks.
    fn len(&self) -> usize {
        self.values.len() / (2 * self.width.max(1))
    }

    /// Grows box `b` to hold `v` in feature `d`.
    fn include(&mut self, b: usize, d: usize, v: f32) {
        let at = ((b / BOX_LANES * self.width + d) * 2) * BOX_LANES + b % BOX_LANES;
        self.values[at] = self.values[at].min(v);
        self.values[at + BOX_LANES] = self.values[at + BOX_LANES].max(v);
    }

    /// `‖f − box‖²` of the boxes of `block` into `out`: no point of a box has a smaller feature
    /// distance from `query`. The sums run feature by feature in the same order for every
    /// box, so a box inside another never gets the larger bound; they are kept in a local
    /// array that stays in registers (sums kept in memory made every feature's multiply-add
    /// wait on a store and a load).
    #[inline(always)]
    fn bounds<S: Simd>(&self, simd: S, query: &[f32], block: usize, out: &mut [f32; BOX_LANES]) {
        let zero = simd.splat_f32s(0.0);
        let mut sums = [0.0f32; BOX_LANES];
        let (vectors, _) = S::as_mut_simd_f32s(&mut sums);
        let size = 2 * BOX_LANES * self.width;
        for (sides, &q) in
            self.values[block * size..(block + 1) * size].chunks_exact(2 * BOX_LANES).zip(query)
        {
            let (lows, highs) = sides.split_at(BOX_LANES);
            let q = simd.splat_f32s(q);
            for ((sum, &low), &high) in
                vectors.iter_mut().zip(S::as_simd_f32s(lows).0).zip(S::as_simd_f32s(highs).0)
            {
                let gap = simd
                    .max_f32s(simd.max_f32s(simd.sub_f32s(low, q), simd.sub_f32s(q, high)), zero);
                *sum = simd.mul_add_f32s(gap, gap, *sum);
            }
        }
        *out = sums;
    }
}

/// `Σ_d (v_d − q_d)²` over rows of [`LEAF_KEYS`] values (`rows` holds one row per value of
/// `query`) added into `sums`: two rows per step, even rows into `sums` and odd ones into
/// `odd` (left zero), so that a step's loop overhead is shared and two chains of
/// multiply-adds run side by side.
#[inline(always)]
fn add_squared_gaps<S: Simd>(
    simd: S,
    sums: &mut [S::f32s],
    odd: &mut [S::f32s],
    rows: &[f32],
    query: &[f32],
) {
    debug_assert_eq!(rows.len(), query.len() * LEAF_KEYS);
    #[inline(always)]
    fn add_row<S: Simd>(simd: S, sums: &mut [S::f32s], values: &[f32], q: f32) {
        let q = simd.splat_f32s(q);
        for (sum, &v) in sums.iter_mut().zip(S::as_simd_f32s(values).0) {
            let d = simd.sub_f32s(v, q);
            *sum = simd.mul_add_f32s(d, d, *sum);
        }
    }
    let (pairs, last) = rows.as_chunks::<{ 2 * LEAF_KEYS }>();
    let (query_pairs, query_last) = query.as_chunks::<2>();
    for (values, q) in pairs.iter().zip(query_pairs) {
        let (even_row, odd_row) = values.split_at(LEAF_KEYS);
        add_row(simd, sums, even_row, q[0]);
        add_row(simd, odd, odd_row, q[1]);
    }
    // An odd row count leaves one row and its query value.
    if let Some(&q) = query_last.first() {
        add_row(simd, sums, last, q);
    }
    for (sum, odd) in sums.iter_mut().zip(odd.iter_mut()) {
        *sum = simd.add_f32s(*sum, *odd);
        *odd = simd.splat_f32s(0.0);
    }
}

/// Powers of two, one per vector lane.
const LANE_BITS: [f32; 16] = [
    1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0, 1024.0, 2048.0, 4096.0, 8192.0,
    16384.0, 32768.0,
];
const _: () = assert!(BOX_LANES <= LANE_BITS.len(), "a lane's bit is a power of two below 2^16");

/// Bit `k` set where lane `k` of `mask` is set. AVX-512 masks are such bits already, AVX2's
/// give theirs up in one instruction; any other mask held as a vector of lanes has its lanes
/// summed as distinct powers of two (exact in f32), where a fold over the lanes compiled to a
/// sequence of shifts and inserts per lane.
#[inline(always)]
fn mask_bits<S: Simd>(simd: S, mask: S::m32s) -> u64 {
    if const { size_of::<S::m32s>() == size_of::<u16>() } {
        u64::from(pulp::bytemuck::cast::<S::m32s, u16>(mask))
    } else if const { size_of::<S::m32s>() == size_of::<u8>() } {
        u64::from(pulp::bytemuck::cast::<S::m32s, u8>(mask))
    } else {
        #[cfg(target_arch = "x86_64")]
        if let Some(v3) = (&simd as &dyn std::any::Any).downcast_ref::<pulp::x86::V3>() {
            // AVX2's masks are vectors of lanes, read by one instruction that the generic
            // vector operations do not offer.
            let mask: std::arch::x86_64::__m256 = pulp::bytemuck::cast(mask);
            return u64::from(v3.avx._mm256_movemask_ps(mask) as u32);
        }
        let lanes = size_of::<S::f32s>() / size_of::<f32>();
        let bits = S::as_simd_f32s(&LANE_BITS[..lanes]).0[0];
        simd.reduce_sum_f32s(simd.select_f32s(mask, bits, simd.splat_f32s(0.0))) as u64
    }
}

/// Bit `k` set where `values[k] <= threshold`, for at most 64 values in whole vectors: one
/// compare per vector.
#[inline(always)]
fn at_most<S: Simd>(simd: S, values: &[f32], threshold: f32) -> u64 {
    let lanes = size_of::<S::f32s>() / size_of::<f32>();
    let (vectors, tail) = S::as_simd_f32s(values);
    debug_assert!(tail.is_empty() && values.len() <= 64);
    let threshold = simd.splat_f32s(threshold);
    vectors.iter().enumerate().fold(0u64, |mask, (v, &value)| {
        mask | (mask_bits(simd, simd.less_than_or_equal_f32s(value, threshold)) << (v * lanes))
    })
}

/// The position of the first least value of `values` (0 when every value is NaN): the
/// minimum in vector lanes, then the first vector holding it, by one compare per vector.
#[inline(always)]
fn least_position<S: Simd>(simd: S, values: &[f32]) -> usize {
    let lanes = size_of::<S::f32s>() / size_of::<f32>();
    let (head, tail) = S::as_simd_f32s(values);
    let least_lanes =
        head.iter().fold(simd.splat_f32s(f32::INFINITY), |least, &v| simd.min_f32s(least, v));
    let least = tail.iter().fold(simd.reduce_min_f32s(least_lanes), |least, &v| least.min(v));
    let wanted = simd.splat_f32s(least);
    for (v, &value) in head.iter().enumerate() {
        let equal = mask_bits(simd, simd.equal_f32s(value, wanted));
        if equal != 0 {
            return v * lanes + equal.trailing_zeros() as usize;
        }
    }
    tail.iter().position(|&v| v == least).map_or(0, |k| head.len() * lanes + k)
}

/// One search as a [`pulp::WithSimd`] operation: pulp compiles it once per vector extension
/// and picks the widest at run time, so the bound loops run in AVX2 or AVX-512 lanes where
/// the CPU has them (a closure would stay compiled for the baseline), written with pulp's
/// vectors rather than left to the compiler, which split the 32 slots of a leaf into odd
/// pieces (0.84 × the time per search). The f32 bounds fuse their multiply-adds where the
/// extension can, which moves them within [`F32_SLACK`]; the f64 distances that decide are the
/// same operations in the same order on every extension (no fused multiply-adds), so every
/// CPU returns the same key.
struct Nearest<'a, const TRACK: bool> {
    tree: &'a KeyTree,
    condition: &'a [f64],
    x: &'a [f64],
    best: Best,
    others: &'a mut Others,
}

/// What a search learns of the keys other than its answer.
#[derive(Clone, Copy, Debug)]
struct Others {
    /// The least distance measured of a key that is not the answer.
    measured: f64,
    /// The least f32 bound of a key or leaf not measured.
    bound: f32,
    /// `1 + ‖f‖²` of the query, which sets the bounds' f32 margin.
    scale: f64,
}

impl Others {
    /// Nothing learnt yet.
    const NONE: Self = Self { measured: f64::INFINITY, bound: f32::INFINITY, scale: 1.0 };
}

impl<const TRACK: bool> pulp::WithSimd for Nearest<'_, TRACK> {
    type Output = Best;

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) -> Best {
        self.tree.search::<S, TRACK>(simd, self.condition, self.x, self.best, self.others)
    }
}

/// Orders `keys` so that every run of [`LEAF_KEYS`] is a leaf of a k-d tree: split at the
/// median of the feature of largest variance (ties by key, so the order is a pure function of
/// the keys), with the left part a whole number of leaves. The variance, not the range: a few
/// outlying keys widen a feature's range without making its boxes loose for the rest (on
/// Push-T the range's tree left 8 % more leaves to scan per search).
fn split(keys: &mut [u32], features: &[f64], width: usize) {
    if keys.len() <= LEAF_KEYS {
        return;
    }
    let feature = |key: u32, d: usize| features[key as usize * width + d];
    let variance = |d: usize| {
        let mean = keys.iter().map(|&k| feature(k, d)).sum::<f64>() / keys.len() as f64;
        keys.iter().map(|&k| (feature(k, d) - mean).powi(2)).sum::<f64>()
    };
    let widest = (0..width).max_by(|&a, &b| variance(a).total_cmp(&variance(b))).unwrap_or(0);
    let middle = keys.len().div_ceil(LEAF_KEYS).div_ceil(2) * LEAF_KEYS;
    keys.select_nth_unstable_by(middle, |&a, &b| {
        feature(a, widest).total_cmp(&feature(b, widest)).then(a.cmp(&b))
    });
    let (left, right) = keys.split_at_mut(middle);
    split(left, features, width);
    split(right, features, width);
}

/// The smallest distance seen so far and its key; ties go to the lower index, as in a
/// brute-force scan.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Best {
    pub distance: f64,
    pub key: usize,
}

impl Best {
    pub(crate) const NONE: Self = Self { distance: f64::INFINITY, key: usize::MAX };

    pub(crate) fn offer(&mut self, distance: f64, key: usize) {
        if distance < self.distance || (distance == self.distance && key < self.key) {
            *self = Self { distance, key };
        }
    }

    /// The largest f32 lower bound, computed for a query of `scale = 1 + ‖f‖²`, that leaves a
    /// key able to beat (or tie) the best; the margins keep every key that rounding could
    /// misjudge, and the threshold rounds up.
    fn threshold_f32(&self, scale: f64) -> f32 {
        let threshold = self.distance
            + BOUND_MARGIN * (1.0 + self.distance)
            + F32_SLACK * (scale + self.distance);
        (threshold as f32).next_up()
    }
}

/// `‖a − b‖²`, summed as [`lane_sum`] sums.
#[inline(always)]
pub(crate) fn squared_distance(a: &[f64], b: &[f64]) -> f64 {
    lane_sum(a, b, |x, y| (x - y) * (x - y))
}

/// `a · b`, summed as [`lane_sum`] sums: a sum taken in order is a chain of dependent adds
/// that kept a query's projection onto the sketch (14 directions of 22 coordinates on
/// Push-T) at a tenth of a search.
#[inline(always)]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    lane_sum(a, b, |x, y| x * y)
}

/// `Σ_k term(a_k, b_k)`, summed in four interleaved lanes so the compiler can keep them in
/// one vector register, in the same order on every CPU.
#[inline(always)]
fn lane_sum(a: &[f64], b: &[f64], term: impl Fn(f64, f64) -> f64) -> f64 {
    let mut lanes = [0.0f64; 4];
    let (a4, b4) = (a.chunks_exact(4), b.chunks_exact(4));
    let tail: f64 = a4.remainder().iter().zip(b4.remainder()).map(|(&x, &y)| term(x, y)).sum();
    for (x, y) in a4.zip(b4) {
        for lane in 0..4 {
            lanes[lane] += term(x[lane], y[lane]);
        }
    }
    (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]) + tail
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Anchors near a 3-d subspace of `dim`, as demonstrations are, plus a little of every
    /// direction; conditions on a coarse grid, so that many keys tie in the condition term.
    fn keys(count: usize, dim: usize, cond_dim: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let basis: Vec<f64> = (0..3 * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let anchors = (0..count)
            .flat_map(|_| {
                let z: [f64; 3] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
                (0..dim)
                    .map(|k| {
                        (0..3).map(|j| z[j] * basis[j * dim + k]).sum::<f64>()
                            + rng.random_range(-0.05..0.05)
                    })
                    .collect::<Vec<_>>()
            })
            .collect();
        let conditions =
            (0..count * cond_dim).map(|_| f64::from(rng.random_range(0..4u8)) * 0.5).collect();
        (anchors, conditions)
    }

    fn brute_force(distance: &KeyDistance<'_>, condition: &[f64], x: &[f64]) -> usize {
        let d = |i: usize| distance.of_key(i, condition, x);
        (0..distance.len()).min_by(|&a, &b| d(a).total_cmp(&d(b)).then(a.cmp(&b))).unwrap()
    }

    #[test]
    fn the_tree_finds_the_brute_force_argmin_near_and_far_from_the_data() {
        let (dim, cond_dim) = (9, 3);
        let (anchors, conditions) = keys(2000, dim, cond_dim, 1);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for (cond_dim, conditions, weight) in [
            (cond_dim, conditions.as_slice(), 0.1),
            (cond_dim, &conditions, 10.0),
            (0, &[][..], 1.0),
        ] {
            let distance = KeyDistance { conditions, cond_dim, anchors: &anchors, dim, weight };
            let tree = KeyTree::new(distance);
            for scale in [0.0, 0.01, 0.3, 3.0, 30.0] {
                for _ in 0..40 {
                    // Around an anchor, moved by `scale` in every direction.
                    let i = rng.random_range(0..distance.len());
                    let x: Vec<f64> = anchors[i * dim..(i + 1) * dim]
                        .iter()
                        .map(|v| v + scale * rng.random_range(-1.0..1.0))
                        .collect();
                    let c: Vec<f64> = (0..cond_dim).map(|_| rng.random_range(-0.2..1.7)).collect();
                    let found = tree.nearest(&c, &x, Best::NONE);
                    assert_eq!(
                        found.key,
                        brute_force(&distance, &c, &x),
                        "scale {scale}, weight {weight}"
                    );
                    assert_eq!(found.distance, distance.of_key(found.key, &c, &x));
                }
            }
        }
    }

    #[test]
    fn the_bound_on_the_other_keys_is_below_the_second_distance() {
        let (dim, cond_dim) = (9, 3);
        let (anchors, conditions) = keys(2000, dim, cond_dim, 21);
        let distance =
            KeyDistance { conditions: &conditions, cond_dim, anchors: &anchors, dim, weight: 0.2 };
        let tree = KeyTree::new(distance);
        let mut rng = ChaCha8Rng::seed_from_u64(22);
        let mut tight = 0;
        for scale in [0.0, 0.01, 0.3, 3.0] {
            for _ in 0..40 {
                let i = rng.random_range(0..distance.len());
                let x: Vec<f64> = anchors[i * dim..(i + 1) * dim]
                    .iter()
                    .map(|v| v + scale * rng.random_range(-1.0..1.0))
                    .collect();
                let c: Vec<f64> = conditions[i * cond_dim..(i + 1) * cond_dim].to_vec();
                let (best, others) = tree.nearest_with_others(&c, &x, Best::NONE);
                assert_eq!(best.key, brute_force(&distance, &c, &x));
                let second = (0..distance.len())
                    .filter(|&k| k != best.key)
                    .map(|k| distance.of_key(k, &c, &x))
                    .fold(f64::INFINITY, f64::min);
                assert!(others <= second, "{others} above the second distance {second}");
                tight += usize::from(others > 0.5 * second);
            }
        }
        assert!(tight > 80, "the bound is near the second distance in {tight} of 160 queries");
        // With another key at the answer's distance, no bound can exceed it.
        let mut copy = anchors.clone();
        copy.copy_within(5 * dim..6 * dim, 7 * dim);
        let mut tied = conditions.clone();
        tied.copy_within(5 * cond_dim..6 * cond_dim, 7 * cond_dim);
        let tree = KeyTree::new(KeyDistance {
            conditions: &tied,
            cond_dim,
            anchors: &copy,
            dim,
            weight: 0.2,
        });
        let (best, others) = tree.nearest_with_others(
            &tied[5 * cond_dim..6 * cond_dim],
            &copy[5 * dim..6 * dim],
            Best::NONE,
        );
        assert_eq!((best.key, best.distance), (5, 0.0));
        assert!(others <= 0.0, "{others}");
    }

    #[test]
    fn ties_go_to_the_lowest_index_and_a_start_key_is_only_a_bound() {
        let dim = 4;
        let (mut anchors, conditions) = keys(300, dim, 2, 3);
        // Keys 250, 17 and 140 are the same point with the same condition.
        let copy = anchors[250 * dim..251 * dim].to_vec();
        let mut conditions = conditions;
        let c = conditions[500..502].to_vec();
        for i in [17, 140] {
            anchors[i * dim..(i + 1) * dim].copy_from_slice(&copy);
            conditions[i * 2..i * 2 + 2].copy_from_slice(&c);
        }
        let distance = KeyDistance {
            conditions: &conditions,
            cond_dim: 2,
            anchors: &anchors,
            dim,
            weight: 0.5,
        };
        let tree = KeyTree::new(distance);
        assert_eq!(tree.nearest(&c, &copy, Best::NONE).key, 17);
        // Started from a tied key of higher index, or from a far one, the answer is the same.
        for start in [250, 140, 3] {
            let mut best = Best::NONE;
            best.offer(distance.of_key(start, &c, &copy), start);
            assert_eq!(tree.nearest(&c, &copy, best).key, 17);
        }
        let nan = vec![f64::NAN; dim];
        assert_eq!(tree.nearest(&c, &nan, Best::NONE).key, usize::MAX);
    }

    #[test]
    fn every_finite_query_finds_a_key_however_large_tiny_or_subnormal() {
        let (dim, cond_dim) = (5, 2);
        let (anchors, conditions) = keys(700, dim, cond_dim, 51);
        let distance =
            KeyDistance { conditions: &conditions, cond_dim, anchors: &anchors, dim, weight: 0.1 };
        let tree = KeyTree::new(distance);
        let extremes = [
            1e25,
            -1e32,
            1e200,
            f64::MAX,
            -f64::MAX,
            1e-300,
            f64::MIN_POSITIVE / 4.0,
            -5e-324,
            0.0,
        ];
        for (k, &v) in extremes.iter().enumerate() {
            for coordinate in 0..dim + cond_dim {
                let mut query: Vec<f64> = anchors[(3 * k) * dim..(3 * k + 1) * dim].to_vec();
                let mut c = conditions[(3 * k) * cond_dim..(3 * k + 1) * cond_dim].to_vec();
                if coordinate < dim {
                    query[coordinate] = v
                } else {
                    c[coordinate - dim] = v
                }
                let want = brute_force(&distance, &c, &query);
                for (found, _) in [
                    (tree.nearest(&c, &query, Best::NONE), 0.0),
                    tree.nearest_with_others(&c, &query, Best::NONE),
                ] {
                    assert!(found.key < distance.len(), "{v:e} in coordinate {coordinate}: no key");
                    let (got, wanted) = (found.distance, distance.of_key(want, &c, &query));
                    assert_eq!(
                        got,
                        distance.of_key(found.key, &c, &query),
                        "{v:e} in coordinate {coordinate}"
                    );
                    // Where the distances overflow every key ties at infinity; otherwise the argmin.
                    if wanted.is_finite() {
                        assert_eq!(found.key, want, "{v:e} in coordinate {coordinate}");
                    } else {
                        assert_eq!(got, f64::INFINITY);
                    }
                }
            }
        }
    }

    #[test]
    fn a_tree_of_more_than_64_groups_finds_the_brute_force_argmin() {
        // 65 groups of 16 leaves: the groups' open masks take two 64-bit words.
        let (dim, cond_dim) = (3, 1);
        let count = 64 * GROUP_LEAVES * LEAF_KEYS + 1;
        let (anchors, conditions) = keys(count, dim, cond_dim, 31);
        let distance =
            KeyDistance { conditions: &conditions, cond_dim, anchors: &anchors, dim, weight: 0.5 };
        let tree = KeyTree::new(distance);
        assert_eq!(tree.leaves.div_ceil(GROUP_LEAVES), 65);
        let mut rng = ChaCha8Rng::seed_from_u64(32);
        for scale in [0.0, 0.05, 5.0] {
            for _ in 0..12 {
                let i = rng.random_range(0..count);
                let x: Vec<f64> = anchors[i * dim..(i + 1) * dim]
                    .iter()
                    .map(|v| v + scale * rng.random_range(-1.0..1.0))
                    .collect();
                let c = [rng.random_range(-0.2..1.7)];
                assert_eq!(tree.nearest(&c, &x, Best::NONE).key, brute_force(&distance, &c, &x));
                let (best, others) = tree.nearest_with_others(&c, &x, Best::NONE);
                let second = (0..count)
                    .filter(|&k| k != best.key)
                    .map(|k| distance.of_key(k, &c, &x))
                    .fold(f64::INFINITY, f64::min);
                assert!(others <= second, "{others} above the second distance {second}");
            }
        }
    }

    #[test]
    fn masks_and_least_positions_agree_with_a_plain_scan_on_every_vector_extension() {
        let mut rng = ChaCha8Rng::seed_from_u64(41);
        for _ in 0..50 {
            // Ties, infinities and values at the threshold.
            let values: Vec<f32> = (0..64)
                .map(|_| {
                    [0.5, 1.0, 2.0, f32::INFINITY, rng.random_range(0.0..3.0)]
                        [rng.random_range(0..5)]
                })
                .collect();
            let threshold = [1.0, 0.25, 2.5][rng.random_range(0..3)];
            for len in [16, 32, 64] {
                let values = &values[..len];
                let mask = values
                    .iter()
                    .enumerate()
                    .fold(0u64, |m, (k, &v)| m | (u64::from(v <= threshold) << k));
                let least = values.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1)).unwrap().0;
                struct Check<'a>(&'a [f32], f32);
                impl pulp::WithSimd for Check<'_> {
                    type Output = (u64, usize);
                    fn with_simd<S: Simd>(self, simd: S) -> (u64, usize) {
                        (at_most(simd, self.0, self.1), least_position(simd, self.0))
                    }
                }
                assert_eq!(pulp::Arch::new().dispatch(Check(values, threshold)), (mask, least));
                assert_eq!(
                    pulp::WithSimd::with_simd(Check(values, threshold), pulp::Scalar),
                    (mask, least)
                );
                // AVX2 and AVX-512 read their masks in different ways: each where the CPU has it.
                #[cfg(target_arch = "x86_64")]
                {
                    if let Some(v3) = pulp::x86::V3::try_new() {
                        assert_eq!(
                            v3.vectorize(|| pulp::WithSimd::with_simd(
                                Check(values, threshold),
                                v3
                            )),
                            (mask, least)
                        );
                    }
                    if let Some(v4) = pulp::x86::V4::try_new() {
                        assert_eq!(
                            v4.vectorize(|| pulp::WithSimd::with_simd(
                                Check(values, threshold),
                                v4
                            )),
                            (mask, least)
                        );
                    }
                }
            }
        }
        assert_eq!(least_position(pulp::Scalar, &[f32::NAN; 16]), 0);
    }

    #[test]
    fn the_features_bound_every_distance_from_below_and_are_tight_far_away() {
        let (dim, cond_dim) = (9, 2);
        let (anchors, conditions) = keys(400, dim, cond_dim, 11);
        let distance =
            KeyDistance { conditions: &conditions, cond_dim, anchors: &anchors, dim, weight: 0.3 };
        let tree = KeyTree::new(distance);
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        for scale in [0.5, 10.0] {
            let x: Vec<f64> = (0..dim).map(|_| rng.random_range(-scale..scale)).collect();
            let c = [0.25, 1.0];
            let mut features = Vec::new();
            tree.sketch.project(&c, &x, &mut Vec::new(), &mut features);
            let query: Vec<f32> = features.iter().map(|&v| v as f32).collect();
            for (slot, &key) in tree.keys.iter().enumerate().filter(|&(_, &key)| key != u32::MAX) {
                let bound = f64::from(squared_distance_f32(&query, &slot_features(&tree, slot)));
                let exact = distance.of_key(key as usize, &c, &x);
                assert!(bound <= exact * (1.0 + 1e-6) + 1e-6, "{bound} > {exact}");
                if scale > 1.0 {
                    assert!(
                        bound >= 0.9 * exact,
                        "far away the bound is nearly the distance: {bound} against {exact}"
                    );
                }
            }
        }
        // Every leaf's box holds its keys' features, and every key is in one leaf.
        for (slot, &key) in tree.keys.iter().enumerate().filter(|&(_, &key)| key != u32::MAX) {
            let (leaf, features) = (slot / LEAF_KEYS, slot_features(&tree, slot));
            let (group, mut bounds) = (leaf / GROUP_LEAVES, [1.0f32; BOX_LANES]);
            tree.leaf_boxes.bounds(pulp::Scalar, &features, group, &mut bounds);
            assert_eq!(bounds[leaf % GROUP_LEAVES], 0.0, "key {key}");
            tree.group_boxes.bounds(pulp::Scalar, &features, group / BOX_LANES, &mut bounds);
            assert_eq!(bounds[group % BOX_LANES], 0.0, "key {key}'s group");
        }
        let mut keys: Vec<u32> = tree.keys.iter().copied().filter(|&k| k != u32::MAX).collect();
        keys.sort_unstable();
        assert_eq!(keys, (0..400).collect::<Vec<u32>>());
    }

    fn squared_distance_f32(a: &[f32], b: &[f32]) -> f32 {
        a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
    }

    fn slot_features(tree: &KeyTree, slot: usize) -> Vec<f32> {
        let (leaf, k) = (slot / LEAF_KEYS, slot % LEAF_KEYS);
        (0..tree.width).map(|d| tree.features[(leaf * tree.width + d) * LEAF_KEYS + k]).collect()
    }
}
