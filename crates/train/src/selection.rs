//! The active-proxy search of the training step on the compute device.
//!
//! MSFM evaluates the geometry at every `x_t` of every batch (Algorithm 2). For Push-T that is
//! 256 queries against 19,232 joint keys per step; on the host in f64 this took longer than the
//! network's forward and backward pass. Here the distances `‖k‖² − 2q·k` are one matrix
//! product on the device and the argmin a device reduction. Sampling keeps the host search in
//! f64: its result decides the terminal off-proxy error, which must not depend on f32 ties.

use burn::tensor::{Device, Int, Tensor};
use msfm_flow::FlowError;
use msfm_flow::tensor::matrix;
use msfm_geometry::{ProxyGeometry, Selector};

use crate::error::TrainError;

/// The atlas keys of a nearest-key selector, resident on a device.
pub struct DeviceSelection {
    /// `[width + 1, N]`: the keys as columns with `‖k‖²` below each, so that one matrix product
    /// with the query rows `[−2q, 1]` gives `‖k‖² − 2q·k` and no pass over the `[rows, N]`
    /// distances is spent scaling or shifting them.
    keys_t: Tensor<2>,
    width: usize,
    selector: Selector,
}

impl DeviceSelection {
    /// The selector's keys on `device`; `None` for the minimum-residual selector.
    pub fn new(geometry: &ProxyGeometry, device: &Device) -> Option<Self> {
        let (keys, width) = geometry.atlas.selection_keys(geometry.selector)?;
        let count = keys.len() / width;
        let norms = keys.chunks(width).map(|k| k.iter().map(|v| v * v).sum::<f64>());
        // Transposed on the host, so the device holds it contiguous and no step copies it.
        let augmented: Vec<f64> = (0..width).flat_map(|c| keys.iter().skip(c).step_by(width).copied()).chain(norms).collect();
        Some(Self { keys_t: matrix(&augmented, width + 1, count, device), width, selector: geometry.selector })
    }

    /// The active proxy of each row of `points` (with its observed condition).
    pub fn select(&self, geometry: &ProxyGeometry, points: &[f64], conditions: &[f64], device: &Device) -> Result<Vec<usize>, TrainError> {
        let queries = geometry.atlas.query_keys(points, conditions, self.selector);
        let rows = queries.len() / self.width;
        let augmented: Vec<f64> = queries.chunks(self.width).flat_map(|q| q.iter().map(|v| -2.0 * v).chain([1.0])).collect();
        let distances = matrix(&augmented, rows, self.width + 1, device).matmul(self.keys_t.clone());
        let nearest: Tensor<2, Int> = distances.argmin(1);
        let values = nearest.into_data().convert::<i64>().try_into_vec::<i64>().map_err(|e| FlowError::Readback(format!("{e:?}")))?;
        Ok(values.into_iter().map(|i| i as usize).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use msfm_geometry::{AffineProxyAtlas, AtlasConfig, RankRule};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn the_device_search_finds_the_host_argmin() {
        let device = crate::test_device();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (count, dim, cond_dim) = (500, 6, 3);
        let anchors: Vec<f64> = (0..count * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let conditions: Vec<f64> = (0..count * cond_dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let config = AtlasConfig { neighbours: 10, rank: RankRule::Fixed(2), action_weight: 0.3 };
        let atlas = AffineProxyAtlas::build(anchors, dim, Some((conditions, cond_dim)), &config).unwrap();
        let points: Vec<f64> = (0..64 * dim).map(|_| rng.random_range(-1.5..1.5)).collect();
        let query_conditions: Vec<f64> = (0..64 * cond_dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        for selector in [Selector::Joint, Selector::NearestAnchor] {
            let geometry = ProxyGeometry { atlas: std::sync::Arc::new(atlas.clone()), selector };
            let search = DeviceSelection::new(&geometry, &device).unwrap();
            let on_device = search.select(&geometry, &points, &query_conditions, &device).unwrap();
            assert_eq!(on_device, atlas.select(&points, Some(&query_conditions), selector).unwrap(), "{selector:?}");
        }
        let residual = ProxyGeometry { atlas: std::sync::Arc::new(atlas), selector: Selector::MinResidual };
        assert!(DeviceSelection::new(&residual, &device).is_none());
    }
}
