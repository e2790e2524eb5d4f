//! The training metrics summed between two train records, saved with a paused run's checkpoint.

use burn::tensor::{Device, Tensor, TensorData};

use crate::checkpoint::WindowSums;
use crate::error::TrainError;

/// Training metrics summed since the last train record.
#[derive(Default)]
pub(super) struct Window {
    pub(super) loss: Option<Tensor<1>>,
    pub(super) normal: f64,
    pub(super) grad: f64,
    pub(super) steps: usize,
}

impl Window {
    /// A window a paused run left part-way, continued on `device`: the loss sum goes back
    /// into a tensor of the device's float type, which holds it exactly (it was read from one),
    /// so the next additions round as an unpaused run's do.
    pub(super) fn resumed(sums: Option<WindowSums>, device: &Device) -> Self {
        let Some(sums) = sums else { return Self::default() };
        Self {
            loss: Some(Tensor::from_data(TensorData::from([sums.loss]), device)),
            normal: sums.normal,
            grad: sums.grad,
            steps: sums.steps,
        }
    }

    /// The sums to save with a checkpoint; none when the window is empty. A sum that is not
    /// finite would not survive JSON, and the next record would stop the run for it anyway.
    pub(super) fn sums(&self, step: usize) -> Result<Option<WindowSums>, TrainError> {
        if self.steps == 0 {
            return Ok(None);
        }
        let loss = self.loss_sum();
        for (metric, value) in
            [("train loss", loss), ("normal residual", self.normal), ("gradient norm", self.grad)]
        {
            if !value.is_finite() {
                return Err(TrainError::Diverged { step, metric, value });
            }
        }
        Ok(Some(WindowSums { loss, normal: self.normal, grad: self.grad, steps: self.steps }))
    }

    /// The training losses summed on the device, read back (one sync).
    pub(super) fn loss_sum(&self) -> f64 {
        self.loss.clone().map_or(0.0, |w| w.into_scalar::<f64>())
    }
}
