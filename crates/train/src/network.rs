//! The velocity network of a run, whichever architecture the config names.

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use msfm_flow::tensor::{matrix, to_host};
use msfm_flow::{FlowError, Network};
use msfm_nn::{InferenceKernels, Mlp, TemporalUnet};

/// `w_θ(x, t, c)`.
// One network per run, so the U-Net's size costs nothing unboxed (and Burn's Module derive
// takes plain variants).
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum VelocityNet {
    /// A multilayer perceptron on `[x, t, c]`.
    Mlp(Mlp),
    /// The temporal U-Net over the state read as a `[horizon, channels]` sequence.
    Unet(TemporalUnet),
}

impl VelocityNet {
    /// The condition as the network consumes it (the U-Net's encoder, if it has one).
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

    /// The network as a solver sees it for one batch of plans: the raw condition `[rows, c]` is
    /// encoded once and the U-Net's kernels are prepared once, for every evaluation of the solve.
    /// Use it on weights that no longer change (`valid()`).
    pub fn planner(&self, dim: usize, cond: Option<Tensor<2>>, device: &Device) -> Planner<'_> {
        let kernels = match self {
            Self::Mlp(_) => None,
            Self::Unet(u) => Some(u.inference_kernels()),
        };
        Planner { net: self, kernels, cond: cond.map(|c| self.encode_condition(c)), dim, device: device.clone() }
    }
}

/// `w_θ(·, ·, c)` for fixed conditions, on host rows (see [`VelocityNet::planner`]).
pub struct Planner<'a> {
    net: &'a VelocityNet,
    kernels: Option<InferenceKernels>,
    cond: Option<Tensor<2>>,
    dim: usize,
    device: Device,
}

impl Network for Planner<'_> {
    fn evaluate(&self, x: &[f64], t: f64) -> Result<Vec<f64>, FlowError> {
        let rows = x.len() / self.dim;
        let x = matrix(x, rows, self.dim, &self.device);
        let time = Tensor::<2>::full([rows, 1], t, &self.device);
        let w = match (self.net, &self.kernels) {
            (VelocityNet::Unet(u), Some(k)) => u.forward_rows_prepared(x, time, self.cond.clone(), k),
            (net, _) => net.forward(x, time, self.cond.clone()),
        };
        to_host(w)
    }
}
