//! The velocity network of a run, whichever architecture the config names.

use burn::backend::DispatchDevice;
use burn::module::Module;
use burn::tensor::{Device, Tensor};
use msfm_flow::tensor::{matrix, to_host};
use msfm_flow::{FlowError, Network};
use msfm_nn::{HostPlan, HostUnet, InferenceKernels, Mlp, TemporalUnet};
use rayon::prelude::*;

/// Whether `device` is one of the CPU backends (flex, ndarray), where work on host buffers
/// beats a chain of small tensor operations.
pub fn is_cpu(device: &Device) -> bool {
    matches!(device.as_dispatch(), DispatchDevice::Flex(_) | DispatchDevice::NdArray(_))
}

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
    /// On a CPU device the U-Net plans on the host ([`HostUnet`]), elsewhere through Burn.
    /// Use it on weights that no longer change (`valid()`).
    pub fn planner(&self, dim: usize, cond: Option<Tensor<2>>, device: &Device) -> Result<Planner<'_>, FlowError> {
        match self {
            Self::Unet(u) if is_cpu(device) => {
                let cond = cond.map(|c| self.encode_condition(c));
                let host_cond = cond.map(|c| c.try_into_vec_as::<f32>().map_err(|e| FlowError::Readback(format!("{e:?}")))).transpose()?;
                let engine = Engine::Host(HostUnet::new(u).plan(host_cond.as_deref()));
                Ok(Planner { net: self, engine, dim, device: device.clone() })
            }
            _ => Ok(self.burn_planner(dim, cond, device)),
        }
    }

    /// [`Self::planner`] through Burn's pass on any device: on a CPU, the baseline the host pass
    /// is measured against (`msfm bench unet`).
    pub fn burn_planner(&self, dim: usize, cond: Option<Tensor<2>>, device: &Device) -> Planner<'_> {
        let kernels = match self {
            Self::Unet(u) => Some(u.inference_kernels()),
            Self::Mlp(_) => None,
        };
        let engine = Engine::Burn { kernels, cond: cond.map(|c| self.encode_condition(c)) };
        Planner { net: self, engine, dim, device: device.clone() }
    }
}

/// How a [`Planner`] evaluates the network.
enum Engine {
    /// Burn's pass with the condition encoded once (and the U-Net's kernels prepared).
    Burn { kernels: Option<InferenceKernels>, cond: Option<Tensor<2>> },
    /// The U-Net's host pass with the plan's conditions applied.
    Host(HostPlan),
}

/// `w_θ(·, ·, c)` for fixed conditions, on host rows (see [`VelocityNet::planner`]).
pub struct Planner<'a> {
    net: &'a VelocityNet,
    engine: Engine,
    dim: usize,
    device: Device,
}

/// Rows per network call when a plan's batch is split across threads. Fixed, not derived from
/// the thread count, so that the same batch gives the same bits however many threads run it.
const ROWS_PER_CALL: usize = 25;

impl Planner<'_> {
    /// `w_θ` for the rows `start..start + rows` of the plan.
    fn evaluate_rows(&self, x: &[f64], t: f64, start: usize, rows: usize) -> Result<Vec<f64>, FlowError> {
        let (kernels, cond) = match &self.engine {
            Engine::Host(plan) => {
                let x: Vec<f32> = x.iter().map(|&v| v as f32).collect();
                return Ok(plan.forward(&x, t as f32, start).into_iter().map(f64::from).collect());
            }
            Engine::Burn { kernels, cond } => (kernels, cond),
        };
        let x = matrix(x, rows, self.dim, &self.device);
        let time = Tensor::<2>::full([rows, 1], t, &self.device);
        let total = cond.as_ref().map_or(rows, |c| c.dims()[0]);
        let cond = cond.clone().map(|c| if rows == total { c } else { c.narrow(0, start, rows) });
        let w = match (self.net, kernels) {
            (VelocityNet::Unet(u), Some(k)) => u.forward_rows_prepared(x, time, cond, k),
            (net, _) => net.forward(x, time, cond),
        };
        to_host(w)
    }
}

impl Network for Planner<'_> {
    /// Batches of more than [`ROWS_PER_CALL`] rows run as independent calls on the thread pool:
    /// a batch-50 plan's small operations leave Flex's own threads mostly idle (a closed-loop
    /// run keeps one core busy), whole calls side by side do not.
    fn evaluate(&self, x: &[f64], t: f64) -> Result<Vec<f64>, FlowError> {
        let rows = x.len() / self.dim;
        if rows <= ROWS_PER_CALL {
            return self.evaluate_rows(x, t, 0, rows);
        }
        let call = |(i, chunk): (usize, &[f64])| self.evaluate_rows(chunk, t, i * ROWS_PER_CALL, chunk.len() / self.dim);
        // On a one-thread pool the calls gain nothing from it and each would cost a wake-up.
        let parts: Vec<Vec<f64>> = if rayon::current_num_threads() == 1 {
            x.chunks(ROWS_PER_CALL * self.dim).enumerate().map(call).collect::<Result<_, _>>()?
        } else {
            x.par_chunks(ROWS_PER_CALL * self.dim).enumerate().map(call).collect::<Result<_, _>>()?
        };
        Ok(parts.concat())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use msfm_nn::{TemporalUnetConfig, init_seeded};

    #[test]
    fn a_split_batch_plans_what_the_whole_batch_does() {
        let device = crate::test_device();
        let config = TemporalUnetConfig::pusht();
        let net = VelocityNet::Unet(init_seeded(&device, 4, |d| config.init(d)).unwrap());
        let (rows, n, c) = (2 * ROWS_PER_CALL + 3, config.input_channels * config.horizon, config.cond_dim);
        let x: Vec<f64> = (0..rows * n).map(|i| ((i * 37 % 101) as f64 / 50.0) - 1.0).collect();
        let cond: Vec<f64> = (0..rows * c).map(|i| ((i * 13 % 29) as f64 / 14.0) - 1.0).collect();
        let whole = to_host(net.forward(
            matrix(&x, rows, n, &device),
            Tensor::<2>::full([rows, 1], 0.3, &device),
            Some(net.encode_condition(matrix(&cond, rows, c, &device))),
        ))
        .unwrap();
        // The host pass (`planner` on a CPU device) and Burn's.
        let host = net.planner(n, Some(matrix(&cond, rows, c, &device)), &device).unwrap();
        assert!(matches!(host.engine, Engine::Host(_)), "a CPU device plans on the host");
        let burn = net.burn_planner(n, Some(matrix(&cond, rows, c, &device)), &device);
        for planner in [host, burn] {
            // The calls in turn on one thread, in parallel on more: the same bits.
            let alone = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(|| planner.evaluate(&x, 0.3).unwrap());
            let split = planner.evaluate(&x, 0.3).unwrap();
            assert_eq!(alone, split);
            assert_eq!(split.len(), whole.len());
            for (a, b) in split.iter().zip(&whole) {
                assert!((a - b).abs() < 1e-4 * (1.0 + b.abs()), "{a} against {b}");
            }
        }
    }
}
