//! The active-proxy search of the training step on a GPU.
//!
//! MSFM evaluates the geometry at every `x_t` of every batch (Algorithm 2): for Push-T, 256
//! queries against 19,232 joint keys per step. On a CPU device the geometry's own exact search
//! (a pruned tree, in f64) does it. On a GPU the host search would stall the device, so there
//! it is one matrix product `‖k‖² − 2q·k` in f32 and a device reduction; f32 ties may pick
//! another key than the host would, which decides one training row's projector, not the
//! sampler's terminal error (sampling always searches on the host).

use burn::tensor::{Device, Int, Tensor};
use msfm_flow::FlowError;
use msfm_flow::tensor::matrix;
use msfm_geometry::{ProxyGeometry, Selector};

use crate::error::TrainError;

/// The atlas keys of a nearest-key selector on a GPU: `[width + 1, N]`, the keys as columns
/// with `‖k‖²` below each, so that one matrix product with the query rows `[−2q, 1]` gives
/// `‖k‖² − 2q·k` with no pass spent scaling or shifting the `[rows, N]` distances.
pub struct TrainingSearch {
    keys_t: Tensor<2>,
    width: usize,
    selector: Selector,
}

impl TrainingSearch {
    /// The selector's keys on `device`; `None` on a CPU device (the host search is faster there)
    /// and for the minimum-residual selector.
    pub fn new(geometry: &ProxyGeometry, device: &Device) -> Option<Self> {
        if crate::is_cpu(device) {
            return None;
        }
        Self::on_device(geometry, device)
    }

    fn on_device(geometry: &ProxyGeometry, device: &Device) -> Option<Self> {
        let (keys, width) = geometry.atlas.selection_keys(geometry.selector)?;
        Some(Self { keys_t: device_keys(&keys, width, device), width, selector: geometry.selector })
    }

    /// The active proxy of each row of `points` (with its observed condition): the lowest
    /// index among the keys nearest to the row's query key.
    pub fn select(
        &self,
        geometry: &ProxyGeometry,
        points: &[f64],
        conditions: &[f64],
        device: &Device,
    ) -> Result<Vec<usize>, TrainError> {
        let queries = geometry.atlas.query_keys(points, conditions, self.selector);
        let rows = queries.len() / self.width;
        let augmented: Vec<f64> = queries
            .chunks(self.width)
            .flat_map(|q| q.iter().map(|v| -2.0 * v).chain([1.0]))
            .collect();
        let distances =
            matrix(&augmented, rows, self.width + 1, device).matmul(self.keys_t.clone());
        let nearest: Tensor<2, Int> = distances.argmin(1);
        let values = nearest
            .into_data()
            .convert::<i64>()
            .try_into_vec::<i64>()
            .map_err(|e| FlowError::Readback(format!("{e:?}")))?;
        Ok(values.into_iter().map(|i| i as usize).collect())
    }
}

/// The `[width + 1, N]` device keys from row-major keys.
fn device_keys(keys: &[f64], width: usize, device: &Device) -> Tensor<2> {
    let count = keys.len() / width;
    let norms = keys.chunks(width).map(|k| k.iter().map(|x| x * x).sum::<f64>());
    // Transposed on the host, so the device holds it contiguous and no step copies it.
    let augmented: Vec<f64> =
        (0..width).flat_map(|c| keys.iter().skip(c).step_by(width).copied()).chain(norms).collect();
    matrix(&augmented, width + 1, count, device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use msfm_geometry::{AffineProxyAtlas, AtlasConfig, RankRule};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn the_device_search_finds_the_host_argmin() {
        let device = msfm_testkit::device();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (count, dim, cond_dim) = (501, 6, 3);
        let anchors: Vec<f64> = (0..count * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let conditions: Vec<f64> =
            (0..count * cond_dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let config = AtlasConfig { neighbours: 10, rank: RankRule::Fixed(2), action_weight: 0.3 };
        let atlas = std::sync::Arc::new(
            AffineProxyAtlas::build(anchors, dim, Some((conditions, cond_dim)), &config).unwrap(),
        );
        let points: Vec<f64> = (0..63 * dim).map(|_| rng.random_range(-1.5..1.5)).collect();
        let query_conditions: Vec<f64> =
            (0..63 * cond_dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        for selector in [Selector::Joint, Selector::NearestAnchor] {
            let geometry = ProxyGeometry { atlas: atlas.clone(), selector };
            assert!(
                TrainingSearch::new(&geometry, &device).is_none(),
                "a CPU device searches on the host"
            );
            let expected = atlas.select(&points, Some(&query_conditions), selector).unwrap();
            // The GPU path, run on the CPU device.
            let on_device = TrainingSearch::on_device(&geometry, &device).unwrap();
            assert_eq!(
                on_device.select(&geometry, &points, &query_conditions, &device).unwrap(),
                expected,
                "{selector:?}"
            );
        }
        let residual = ProxyGeometry { atlas, selector: Selector::MinResidual };
        assert!(TrainingSearch::on_device(&residual, &device).is_none());
    }
}
