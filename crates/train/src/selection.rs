//! The active-proxy search of the training step on the compute device.
//!
//! MSFM evaluates the geometry at every `x_t` of every batch (Algorithm 2). For Push-T that is
//! 256 queries against 19,232 joint keys per step; on the host in f64 this took longer than the
//! network's forward and backward pass. Here the distances `‖k‖² − 2q·k` are one matrix
//! product on the device and the argmin a device reduction. Sampling keeps the host search in
//! f64: its result decides the terminal off-proxy error, which must not depend on f32 ties.

use burn::tensor::{Device, Int, Tensor, TensorData};
use msfm_flow::FlowError;
use msfm_flow::tensor::matrix;
use msfm_geometry::{ProxyGeometry, Selector};

use crate::error::TrainError;

/// The atlas keys of a nearest-key selector, resident on a device.
pub struct DeviceSelection {
    /// `[width, N]`, so a query block multiplies it directly.
    keys_t: Tensor<2>,
    /// `‖k‖²` as `[1, N]`.
    norms: Tensor<2>,
    width: usize,
    selector: Selector,
}

impl DeviceSelection {
    /// The selector's keys on `device`; `None` for the minimum-residual selector.
    pub fn new(geometry: &ProxyGeometry, device: &Device) -> Option<Self> {
        let (keys, width) = geometry.atlas.selection_keys(geometry.selector)?;
        let count = keys.len() / width;
        let norms: Vec<f64> = keys.chunks(width).map(|k| k.iter().map(|v| v * v).sum()).collect();
        // Transposed on the host, so the device holds it contiguous and no step copies it.
        let transposed: Vec<f64> = (0..width).flat_map(|c| keys.iter().skip(c).step_by(width).copied()).collect();
        Some(Self {
            keys_t: matrix(&transposed, width, count, device),
            norms: Tensor::from_data(TensorData::new(norms, [1, count]), device),
            width,
            selector: geometry.selector,
        })
    }

    /// The active proxy of each row of `points` (with its observed condition).
    pub fn select(&self, geometry: &ProxyGeometry, points: &[f64], conditions: &[f64], device: &Device) -> Result<Vec<usize>, TrainError> {
        let queries = geometry.atlas.query_keys(points, conditions, self.selector);
        let rows = queries.len() / self.width;
        let distances = matrix(&queries, rows, self.width, device).matmul(self.keys_t.clone()) * -2.0 + self.norms.clone();
        let nearest: Tensor<2, Int> = distances.argmin(1);
        let values = nearest.into_data().convert::<i64>().try_into_vec::<i64>().map_err(|e| FlowError::Readback(format!("{e:?}")))?;
        Ok(values.into_iter().map(|i| i as usize).collect())
    }
}
