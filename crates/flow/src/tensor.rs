//! Moving batches between the host (f64 rows) and the device (tensors in the device's dtype).

use burn::tensor::{Device, Tensor, TensorData};

use crate::error::FlowError;

/// Uploads `rows × cols` host values as a `[rows, cols]` tensor.
pub fn matrix(values: &[f64], rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(values.to_vec(), [rows, cols]), device)
}

/// Uploads `rows × n × n` projectors as a `[rows, n, n]` tensor.
pub fn projectors(values: &[f64], rows: usize, n: usize, device: &Device) -> Tensor<3> {
    Tensor::from_data(TensorData::new(values.to_vec(), [rows, n, n]), device)
}

/// Reads a tensor back as f64 (one host sync).
pub fn to_host<const D: usize>(tensor: Tensor<D>) -> Result<Vec<f64>, FlowError> {
    tensor.try_into_vec_as::<f64>().map_err(|e| FlowError::Readback(format!("{e:?}")))
}
