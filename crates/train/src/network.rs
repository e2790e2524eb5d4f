//! The velocity network of a run, whichever architecture the config names.

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use msfm_flow::FlowError;
use msfm_flow::tensor::{matrix, to_host};
use msfm_nn::{Mlp, TemporalUnet};

/// `w_θ(x, t, c)`.
#[derive(Module, Debug)]
pub enum VelocityNet {
    /// A multilayer perceptron on `[x, t, c]`.
    Mlp(Mlp),
    /// The temporal U-Net over the state read as a `[horizon, channels]` sequence.
    Unet(TemporalUnet),
}

impl VelocityNet {
    /// The condition as the network consumes it (the U-Net's encoder, if it has one); compute
    /// it once per batch of plans, not once per solver evaluation.
    ///
    /// # Shapes
    /// - `cond`: `[batch, c]` → `[batch, c']`
    pub fn encode_condition(&self, cond: Tensor<2>) -> Tensor<2> {
        match self {
            Self::Mlp(_) => cond,
            Self::Unet(u) => u.encode_condition(cond),
        }
    }

    /// `w_θ(x, t, c)` with `c` already passed through [`VelocityNet::encode_condition`].
    ///
    /// # Shapes
    /// - `x`: `[batch, n]`, `t`: `[batch, 1]`, `cond`: `[batch, c']` (if any)
    /// - output: `[batch, n]`
    pub fn forward(&self, x: Tensor<2>, t: Tensor<2>, cond: Option<Tensor<2>>) -> Tensor<2> {
        match self {
            Self::Mlp(m) => m.forward(x, t, cond),
            Self::Unet(u) => u.forward_rows(x, t, cond),
        }
    }

    /// `w_θ` on host rows at one flow time, as the solvers call it; `cond` is the encoded
    /// condition of each row.
    pub fn evaluate(
        &self,
        x: &[f64],
        t: f64,
        dim: usize,
        cond: Option<&Tensor<2>>,
        device: &Device,
    ) -> Result<Vec<f64>, FlowError> {
        let rows = x.len() / dim;
        let time = Tensor::<2>::full([rows, 1], t, device);
        to_host(self.forward(matrix(x, rows, dim, device), time, cond.cloned()))
    }
}
