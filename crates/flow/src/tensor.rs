//! Moving batches between the host (f64 rows) and the device (tensors in the device's dtype).

use burn::tensor::{Device, FloatDType, Tensor, TensorData};

use crate::error::FlowError;

/// Uploads `rows × cols` host values as a `[rows, cols]` tensor.
pub fn matrix(values: &[f64], rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    upload(values, [rows, cols], device)
}

/// Uploads `rows × n × n` projectors as a `[rows, n, n]` tensor.
pub fn projectors(values: &[f64], rows: usize, n: usize, device: &Device) -> Tensor<3> {
    upload(values, [rows, n, n], device)
}

/// `values` as a tensor of `shape` in the device's float dtype. For an f32 device they are
/// rounded here, in one pass, as Burn's own cast rounds them (`as f32`): handed over as f64,
/// they were copied and then cast in a second pass, which cost a training batch's parallel
/// loss (its 256 dense projectors) about 0.05 ms.
fn upload<const D: usize>(values: &[f64], shape: [usize; D], device: &Device) -> Tensor<D> {
    let data = if device.settings().float_dtype == FloatDType::F32 {
        TensorData::new(values.iter().map(|&v| v as f32).collect::<Vec<f32>>(), shape)
    } else {
        TensorData::new(values.to_vec(), shape)
    };
    Tensor::from_data(data, device)
}

/// Reads a tensor back as f64 (one host sync).
pub fn to_host<const D: usize>(tensor: Tensor<D>) -> Result<Vec<f64>, FlowError> {
    tensor.try_into_vec_as::<f64>().map_err(|e| FlowError::Readback(format!("{e:?}")))
}
