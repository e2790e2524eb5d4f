//! The active-proxy search of the training step.
//!
//! MSFM evaluates the geometry at every `x_t` of every batch (Algorithm 2). For Push-T that is
//! 256 queries against 19,232 joint keys per step; on the host in f64 this took longer than the
//! network's forward and backward pass. Both searches here rank keys by `‖k‖² − 2q·k` in f32.
//! On a GPU that is one matrix product and a device reduction. On a CPU the product's
//! `[rows, N]` output cost more than the search itself (written once, read again by the
//! argmin), so a fused kernel keeps each row's running minimum instead, in registers while a
//! cached tile of keys passes and in a small array between tiles. Sampling
//! keeps the host search in f64: its result decides the terminal off-proxy error, which must
//! not depend on f32 ties.

use burn::tensor::{Device, Int, Tensor};
use msfm_flow::FlowError;
use msfm_flow::tensor::matrix;
use msfm_geometry::{ProxyGeometry, Selector};
use rayon::prelude::*;

use crate::error::TrainError;

/// The atlas keys of a nearest-key selector, laid out for the search on the training device.
pub struct TrainingSearch {
    keys: SearchKeys,
    width: usize,
    selector: Selector,
}

enum SearchKeys {
    /// `[width + 1, N]` on the device: the keys as columns with `‖k‖²` below each, so that one
    /// matrix product with the query rows `[−2q, 1]` gives `‖k‖² − 2q·k` with no pass spent
    /// scaling or shifting the `[rows, N]` distances.
    Device(Box<Tensor<2>>),
    /// The same columns on the host in blocks of [`LANES`] keys (see [`KeyBlocks`]).
    Host(KeyBlocks),
}

impl TrainingSearch {
    /// The selector's keys for `device`; `None` for the minimum-residual selector.
    pub fn new(geometry: &ProxyGeometry, device: &Device) -> Option<Self> {
        let (keys, width) = geometry.atlas.selection_keys(geometry.selector)?;
        let keys = if crate::is_cpu(device) {
            SearchKeys::Host(KeyBlocks::new(&keys, width))
        } else {
            SearchKeys::Device(Box::new(device_keys(&keys, width, device)))
        };
        Some(Self { keys, width, selector: geometry.selector })
    }

    /// The active proxy of each row of `points` (with its observed condition): the lowest
    /// index among the keys nearest to the row's query key.
    pub fn select(&self, geometry: &ProxyGeometry, points: &[f64], conditions: &[f64], device: &Device) -> Result<Vec<usize>, TrainError> {
        let queries = geometry.atlas.query_keys(points, conditions, self.selector);
        match &self.keys {
            SearchKeys::Host(blocks) => Ok(blocks.nearest(&queries)),
            SearchKeys::Device(keys_t) => {
                let rows = queries.len() / self.width;
                let augmented: Vec<f64> = queries.chunks(self.width).flat_map(|q| q.iter().map(|v| -2.0 * v).chain([1.0])).collect();
                let distances = matrix(&augmented, rows, self.width + 1, device).matmul(keys_t.as_ref().clone());
                let nearest: Tensor<2, Int> = distances.argmin(1);
                let values =
                    nearest.into_data().convert::<i64>().try_into_vec::<i64>().map_err(|e| FlowError::Readback(format!("{e:?}")))?;
                Ok(values.into_iter().map(|i| i as usize).collect())
            }
        }
    }
}

/// The `[width + 1, N]` device keys of [`SearchKeys::Device`] from row-major keys.
fn device_keys(keys: &[f64], width: usize, device: &Device) -> Tensor<2> {
    let count = keys.len() / width;
    let norms = keys.chunks(width).map(squared_norm);
    // Transposed on the host, so the device holds it contiguous and no step copies it.
    let augmented: Vec<f64> = (0..width).flat_map(|c| keys.iter().skip(c).step_by(width).copied()).chain(norms).collect();
    matrix(&augmented, width + 1, count, device)
}

fn squared_norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum()
}

/// Keys per block: one AVX-512 register of f32, two AVX2 ones.
const LANES: usize = 16;

/// Query rows that share one pass over a block of keys, so each block is loaded once per
/// group rather than once per row.
const ROWS_PER_GROUP: usize = 8;

/// Groups searched together, tile by tile. Without tiling every group streamed all the keys
/// (1.8 MB at Push-T scale, more than a core's L2) from memory; Push-T's 256 rows are four
/// panels, two per core.
const GROUPS_PER_PANEL: usize = 16;

/// Blocks of keys in one tile: 1,024 keys, about 100 KB at Push-T's width, which stay in L2
/// while every group of a panel passes over them.
const BLOCKS_PER_TILE: usize = 64;

/// Keys in blocks of [`LANES`]: block `b` holds coordinate `d` of keys `16b..16b + 16` at
/// `[b][d][..16]`, then their `‖k‖²`. The last block is padded with keys at infinite norm,
/// which no finite query selects.
struct KeyBlocks {
    values: Vec<f32>,
    width: usize,
    count: usize,
}

impl KeyBlocks {
    fn new(keys: &[f64], width: usize) -> Self {
        let count = keys.len() / width;
        let blocks = count.div_ceil(LANES);
        let mut values = vec![0.0f32; blocks * (width + 1) * LANES];
        for (i, key) in keys.chunks(width).enumerate() {
            let block = &mut values[(i / LANES) * (width + 1) * LANES..];
            for (d, &v) in key.iter().enumerate() {
                block[d * LANES + i % LANES] = v as f32;
            }
            block[width * LANES + i % LANES] = squared_norm(key) as f32;
        }
        for i in count..blocks * LANES {
            values[(i / LANES) * (width + 1) * LANES + width * LANES + i % LANES] = f32::INFINITY;
        }
        Self { values, width, count }
    }

    /// For each query row, the index of the key minimising `‖k‖² − 2q·k`, ties to the lowest.
    fn nearest(&self, queries: &[f64]) -> Vec<usize> {
        let rows = queries.len() / self.width;
        // Whole groups only, so every loop of the kernel has a fixed trip count and its
        // accumulators stay in registers; the padding rows' answers are dropped.
        let mut scaled = vec![0.0f32; rows.div_ceil(ROWS_PER_GROUP) * ROWS_PER_GROUP * self.width];
        for (s, &q) in scaled.iter_mut().zip(queries) {
            *s = (-2.0 * q) as f32;
        }
        let arch = pulp::Arch::new();
        let mut nearest: Vec<usize> = scaled
            .par_chunks(GROUPS_PER_PANEL * ROWS_PER_GROUP * self.width)
            .flat_map_iter(|panel| arch.dispatch(PanelSearch { keys: self, panel }))
            .collect();
        nearest.truncate(rows);
        nearest
    }
}

/// A group's running minima: per row and lane, the least distance so far and its block.
#[derive(Clone)]
struct RunningMinima {
    distance: [[f32; LANES]; ROWS_PER_GROUP],
    block: [[u32; LANES]; ROWS_PER_GROUP],
}

impl RunningMinima {
    /// The lowest index among each row's minima: lanes are merged by distance, then index.
    fn nearest(&self, count: usize) -> [usize; ROWS_PER_GROUP] {
        std::array::from_fn(|r| {
            (0..LANES)
                .map(|lane| (self.distance[r][lane], self.block[r][lane] as usize * LANES + lane))
                .filter(|&(_, index)| index < count)
                .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
                .map_or(0, |(_, index)| index)
        })
    }
}

/// One panel's search: up to [`GROUPS_PER_PANEL`] groups of rows of `−2q` against every
/// block of keys, as a [`pulp::WithSimd`] operation, which pulp compiles once per vector
/// extension and picks at run time (a closure would stay compiled for the baseline CPU). Each
/// lane keeps its own minimum with a strict comparison in block order, so the first block
/// wins a tie and [`RunningMinima::nearest`] finds the lowest index whatever the vector
/// width. The products are fused multiply-adds in coordinate order on every width, so every
/// CPU finds the same keys.
struct PanelSearch<'a> {
    keys: &'a KeyBlocks,
    panel: &'a [f32],
}

impl pulp::WithSimd for PanelSearch<'_> {
    type Output = Vec<usize>;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, simd: S) -> Vec<usize> {
        let width = self.keys.width;
        let groups: Vec<&[f32]> = self.panel.chunks_exact(ROWS_PER_GROUP * width).collect();
        let start = RunningMinima { distance: [[f32::INFINITY; LANES]; ROWS_PER_GROUP], block: [[0; LANES]; ROWS_PER_GROUP] };
        let mut minima = vec![start; groups.len()];
        let block_len = (width + 1) * LANES;
        for (t, tile) in self.keys.values.chunks(BLOCKS_PER_TILE * block_len).enumerate() {
            for (group, running) in groups.iter().zip(&mut minima) {
                search_tile(simd, tile, t * BLOCKS_PER_TILE, width, group, running);
            }
        }
        minima.iter().flat_map(|m| m.nearest(self.keys.count)).collect()
    }
}

/// Folds one tile of blocks (the first is block `first_block`) into a group's running minima.
#[inline(always)]
fn search_tile<S: pulp::Simd>(simd: S, tile: &[f32], first_block: usize, width: usize, group: &[f32], running: &mut RunningMinima) {
    // Vectors per block row; the arrays are sized for the narrowest (scalar) case and the
    // unused tail is optimised away.
    let per_row = LANES / S::F32_LANES;
    let mut best = [[simd.splat_f32s(0.0); LANES]; ROWS_PER_GROUP];
    let mut best_block = [[simd.splat_u32s(0); LANES]; ROWS_PER_GROUP];
    for r in 0..ROWS_PER_GROUP {
        best[r][..per_row].copy_from_slice(S::as_simd_f32s(&running.distance[r]).0);
        best_block[r][..per_row].copy_from_slice(S::as_simd_u32s(&running.block[r]).0);
    }
    let (vectors, _) = S::as_simd_f32s(tile);
    for (b, block) in vectors.chunks_exact((width + 1) * per_row).enumerate() {
        let (coordinates, norms) = block.split_at(width * per_row);
        let mut distance = [[simd.splat_f32s(0.0); LANES]; ROWS_PER_GROUP];
        for row in &mut distance {
            row[..per_row].copy_from_slice(norms);
        }
        for (d, key) in coordinates.chunks_exact(per_row).enumerate() {
            for (r, row) in distance.iter_mut().enumerate() {
                let q = simd.splat_f32s(group[r * width + d]);
                for (value, &k) in row[..per_row].iter_mut().zip(key) {
                    *value = simd.mul_add_f32s(q, k, *value);
                }
            }
        }
        let block_index = simd.splat_u32s((first_block + b) as u32);
        for r in 0..ROWS_PER_GROUP {
            for j in 0..per_row {
                let closer = simd.less_than_f32s(distance[r][j], best[r][j]);
                best[r][j] = simd.select_f32s(closer, distance[r][j], best[r][j]);
                best_block[r][j] = simd.select_u32s(closer, block_index, best_block[r][j]);
            }
        }
    }
    for r in 0..ROWS_PER_GROUP {
        S::as_mut_simd_f32s(&mut running.distance[r]).0.copy_from_slice(&best[r][..per_row]);
        S::as_mut_simd_u32s(&mut running.block[r]).0.copy_from_slice(&best_block[r][..per_row]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use msfm_geometry::{AffineProxyAtlas, AtlasConfig, RankRule};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn the_training_search_finds_the_host_argmin() {
        let device = crate::test_device();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        // 501 keys: the last block is partly padding.
        let (count, dim, cond_dim) = (501, 6, 3);
        let anchors: Vec<f64> = (0..count * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let conditions: Vec<f64> = (0..count * cond_dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let config = AtlasConfig { neighbours: 10, rank: RankRule::Fixed(2), action_weight: 0.3 };
        let atlas = AffineProxyAtlas::build(anchors, dim, Some((conditions, cond_dim)), &config).unwrap();
        // 63 rows: the last group is partial.
        let points: Vec<f64> = (0..63 * dim).map(|_| rng.random_range(-1.5..1.5)).collect();
        let query_conditions: Vec<f64> = (0..63 * cond_dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        for selector in [Selector::Joint, Selector::NearestAnchor] {
            let geometry = ProxyGeometry { atlas: std::sync::Arc::new(atlas.clone()), selector };
            let expected = atlas.select(&points, Some(&query_conditions), selector).unwrap();
            let host = TrainingSearch::new(&geometry, &device).unwrap();
            assert!(matches!(host.keys, SearchKeys::Host(_)), "a CPU device searches on the host");
            assert_eq!(host.select(&geometry, &points, &query_conditions, &device).unwrap(), expected, "host, {selector:?}");
            // The GPU path, run on the CPU device.
            let (keys, width) = atlas.selection_keys(selector).unwrap();
            let on_device = TrainingSearch { keys: SearchKeys::Device(Box::new(device_keys(&keys, width, &device))), width, selector };
            assert_eq!(on_device.select(&geometry, &points, &query_conditions, &device).unwrap(), expected, "device, {selector:?}");
        }
        let residual = ProxyGeometry { atlas: std::sync::Arc::new(atlas), selector: Selector::MinResidual };
        assert!(TrainingSearch::new(&residual, &device).is_none());
    }

    #[test]
    fn blocked_keys_break_ties_to_the_lowest_index() {
        // 40 keys in 3 blocks; keys 5, 19, 21 and 35 are the same point, so ties occur within a
        // lane across blocks (5 and 21, 19 and 35) and across lanes (5 and 19).
        let width = 2;
        let spread = |i: usize| [i as f64 + 10.0, -(i as f64)];
        let mut keys: Vec<f64> = (0..40).flat_map(spread).collect();
        for i in [5, 19, 21, 35] {
            keys[i * width..(i + 1) * width].copy_from_slice(&[0.5, 0.25]);
        }
        let blocks = KeyBlocks::new(&keys, width);
        assert_eq!(blocks.nearest(&[0.5, 0.25, 0.4, 0.3, 49.0, -39.0]), vec![5, 5, 39]);
        // A query past every key lands on the last real key.
        assert_eq!(blocks.nearest(&[1e3, -1e3]), vec![39]);
        // Where every real key ranks above zero the padding must still rank last: key 12 (a
        // lane the last block pads) is nearest to the origin.
        let mut keys: Vec<f64> = (0..40).flat_map(spread).collect();
        keys[24..26].copy_from_slice(&[0.5, 0.5]);
        assert_eq!(KeyBlocks::new(&keys, width).nearest(&[0.0, 0.0]), vec![12]);
    }
}
