//! The velocity network of a run, whichever architecture the config names.

use std::ops::Range;

use burn::backend::DispatchDevice;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use msfm_flow::tensor::{matrix, to_host};
use msfm_flow::{FlowError, Network, Solver, VelocityField};
use msfm_nn::{HostGradients, HostPlan, HostTape, HostUnet, InferenceKernels, Mlp, TemporalUnet};
use rayon::prelude::*;

/// Whether `device` is one of the CPU backends (flex, ndarray), with or without autodiff, where
/// work on host buffers beats a chain of small tensor operations.
pub fn is_cpu(device: &Device) -> bool {
    matches!(
        device.as_dispatch().clone().inner(),
        DispatchDevice::Flex(_) | DispatchDevice::NdArray(_)
    )
}

/// `f(0), …, f(count − 1)`: in turn on a one-thread pool (where a parallel call gains nothing
/// and each task would cost a hand-off and a wake-up), on the thread pool otherwise.
fn map_calls<T: Send>(count: usize, f: impl Fn(usize) -> T + Sync + Send) -> Vec<T> {
    if rayon::current_num_threads() == 1 {
        (0..count).map(f).collect()
    } else {
        (0..count).into_par_iter().map(f).collect()
    }
}

/// Rows per call of the U-Net's host training pass. Calls run side by side on the thread pool
/// and their gradients are summed in row order; fixed, not derived from the thread count, so
/// that a batch gives the same gradients however many threads run it.
const ROWS_PER_TRAINING_CALL: usize = 64;

/// One regression batch as the trainer draws it, host side, row-major.
pub struct RegressionInputs<'a> {
    /// `x_t`, `[rows, n]`.
    pub xt: &'a [f64],
    /// `t`, `[rows]`.
    pub t: &'a [f64],
    /// The raw conditions, `[rows, c]` (empty without).
    pub conditions: &'a [f64],
}

impl RegressionInputs<'_> {
    /// `(rows, n, c)`.
    fn shape(&self) -> (usize, usize, usize) {
        let rows = self.t.len();
        (rows, self.xt.len() / rows.max(1), self.conditions.len() / rows.max(1))
    }
}

/// [`RegressionInputs`] in `f32`, split into the host pass's calls of
/// [`ROWS_PER_TRAINING_CALL`] rows.
struct HostCalls {
    xt: Vec<f32>,
    t: Vec<f32>,
    cond: Vec<f32>,
    n: usize,
    cond_dim: usize,
}

impl HostCalls {
    fn new(inputs: &RegressionInputs<'_>) -> Self {
        let (_, n, cond_dim) = inputs.shape();
        let narrow = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        Self {
            xt: narrow(inputs.xt),
            t: narrow(inputs.t),
            cond: narrow(inputs.conditions),
            n,
            cond_dim,
        }
    }

    fn count(&self) -> usize {
        self.t.len().div_ceil(ROWS_PER_TRAINING_CALL)
    }

    fn rows(&self, call: usize) -> std::ops::Range<usize> {
        call * ROWS_PER_TRAINING_CALL..((call + 1) * ROWS_PER_TRAINING_CALL).min(self.t.len())
    }

    fn forward_tape(&self, net: &HostUnet, call: usize) -> HostTape {
        let r = self.rows(call);
        let cond =
            (self.cond_dim > 0).then(|| &self.cond[r.start * self.cond_dim..r.end * self.cond_dim]);
        net.forward_tape(&self.xt[r.start * self.n..r.end * self.n], &self.t[r], cond)
    }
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

    /// A batch's loss `loss(w_θ(x_t, t, c))` (detached) and the gradients of every parameter,
    /// for the optimizer; the weights must live on the autodiff `device`.
    ///
    /// On a CPU device the U-Net takes its host training pass (`msfm_nn::HostTape`): `loss`
    /// gets `w` as a leaf tensor, Burn differentiates the loss to `∂/∂w`, and the host pass
    /// takes it back through the network. Elsewhere Burn's autodiff runs the whole step.
    pub fn loss_and_gradients(
        &self,
        inputs: &RegressionInputs<'_>,
        device: &Device,
        loss: impl FnOnce(Tensor<2>) -> Tensor<1>,
    ) -> Result<(Tensor<1>, GradientsParams), FlowError> {
        let rows = inputs.t.len();
        let unet = match self {
            Self::Unet(unet) if is_cpu(device) && rows > 0 => unet,
            _ => return Ok(self.burn_loss_and_gradients(inputs, device, loss)),
        };
        let net = HostUnet::new(unet);
        let calls = HostCalls::new(inputs);
        let tapes: Vec<HostTape> = map_calls(calls.count(), |i| calls.forward_tape(&net, i));
        let output: Vec<f32> =
            tapes.iter().flat_map(|tape| tape.output().iter().copied()).collect();
        let width = output.len() / rows.max(1);
        let w =
            Tensor::<2>::from_data(TensorData::new(output, [rows, width]), device).require_grad();
        let loss = loss(w.clone());
        let value = loss.clone().detach().inner();
        let d_w = w
            .grad(&loss.backward())
            .ok_or_else(|| FlowError::Readback("the loss does not depend on w".into()))?;
        let inner = d_w.device();
        let d_w =
            d_w.try_into_vec_as::<f32>().map_err(|e| FlowError::Readback(format!("{e:?}")))?;
        let parts: Vec<HostGradients> = map_calls(calls.count(), |i| {
            let r = calls.rows(i);
            tapes[i].backward(&net, &d_w[r.start * width..r.end * width])
        });
        let mut parts = parts.into_iter();
        let mut total = parts.next().expect("a batch of at least one row makes one call");
        parts.for_each(|part| total.add(part));
        let mut grads = GradientsParams::new();
        total.for_each(unet, &mut |id, data| match data.rank() {
            1 => grads.register(id, Tensor::<1>::from_data(data, &inner)),
            2 => grads.register(id, Tensor::<2>::from_data(data, &inner)),
            _ => grads.register(id, Tensor::<3>::from_data(data, &inner)),
        });
        Ok((value, grads))
    }

    /// `w_θ(x_t, t, c)` of a batch of host rows (raw conditions), `[rows, n]` on `device`
    /// (validation): on a CPU device the U-Net's host pass, one call's tape at a time, elsewhere
    /// Burn's forward pass.
    pub fn predict(&self, inputs: &RegressionInputs<'_>, device: &Device) -> Tensor<2> {
        let rows = inputs.t.len();
        match self {
            Self::Unet(unet) if is_cpu(device) && rows > 0 => {
                let net = HostUnet::new(unet);
                let calls = HostCalls::new(inputs);
                let outputs =
                    map_calls(calls.count(), |i| calls.forward_tape(&net, i).output().to_vec());
                let output = outputs.concat();
                let width = output.len() / rows;
                Tensor::from_data(TensorData::new(output, [rows, width]), device)
            }
            _ => self.burn_forward(inputs, device),
        }
    }

    /// `w_θ(x_t, t, c)` of host rows through Burn's forward pass (tracked on an autodiff device).
    fn burn_forward(&self, inputs: &RegressionInputs<'_>, device: &Device) -> Tensor<2> {
        let (rows, n, cond_dim) = inputs.shape();
        let cond = (cond_dim > 0)
            .then(|| self.encode_condition(matrix(inputs.conditions, rows, cond_dim, device)));
        self.forward(matrix(inputs.xt, rows, n, device), matrix(inputs.t, rows, 1, device), cond)
    }

    /// [`Self::loss_and_gradients`] through Burn's autodiff on any device: on a CPU, the
    /// baseline the host pass is measured against (`msfm bench unet`).
    pub fn burn_loss_and_gradients(
        &self,
        inputs: &RegressionInputs<'_>,
        device: &Device,
        loss: impl FnOnce(Tensor<2>) -> Tensor<1>,
    ) -> (Tensor<1>, GradientsParams) {
        let loss = loss(self.burn_forward(inputs, device));
        let value = loss.clone().detach().inner();
        (value, GradientsParams::from_grads(loss.backward(), self))
    }

    /// The U-Net's weights on the host, for planning on a CPU device ([`HostUnet`]); `None` for
    /// the MLP or another device, which plan through Burn. Copying them takes about a sixth of
    /// a one-row Push-T plan's time, so whoever plans many times with the same weights (a
    /// policy) makes one and hands it to every [`Self::planner`].
    pub fn host_copy(&self, device: &Device) -> Option<HostUnet> {
        match self {
            Self::Unet(u) if is_cpu(device) => Some(HostUnet::new(u)),
            _ => None,
        }
    }

    /// The network as a solver sees it for one batch of plans: the raw condition `[rows, c]` is
    /// encoded once and the U-Net's kernels are prepared once, for every evaluation of the solve.
    /// With `host`, this network's [`Self::host_copy`], the U-Net plans on the host; without,
    /// through Burn (on a CPU, the baseline the host pass is measured against in `msfm bench
    /// unet`). Use it on weights that no longer change (`valid()`).
    pub fn planner<'a>(
        &'a self,
        dim: usize,
        cond: Option<Tensor<2>>,
        device: &Device,
        host: Option<&'a HostUnet>,
    ) -> Result<Planner<'a>, FlowError> {
        let cond = cond.map(|c| self.encode_condition(c));
        let engine = match (self, host) {
            (Self::Unet(_), Some(host)) => {
                let host_cond = cond
                    .map(|c| {
                        c.try_into_vec_as::<f32>()
                            .map_err(|e| FlowError::Readback(format!("{e:?}")))
                    })
                    .transpose()?;
                Engine::Host(host.plan(host_cond.as_deref()))
            }
            (Self::Unet(u), None) => Engine::Burn { kernels: Some(u.inference_kernels()), cond },
            (Self::Mlp(_), _) => Engine::Burn { kernels: None, cond },
        };
        Ok(Planner { net: self, engine, dim, device: device.clone() })
    }
}

/// How a [`Planner`] evaluates the network.
// One per plan, so its size does not matter; which variant is the larger depends on the
// backends compiled in (the host plan without wgpu, Burn's tensors with it).
#[allow(clippy::large_enum_variant)]
enum Engine<'a> {
    /// Burn's pass with the condition encoded once (and the U-Net's kernels prepared).
    Burn { kernels: Option<InferenceKernels>, cond: Option<Tensor<2>> },
    /// The U-Net's host pass with the plan's conditions applied.
    Host(HostPlan<'a>),
}

/// `w_θ(·, ·, c)` for fixed conditions, on host rows (see [`VelocityNet::planner`]).
pub struct Planner<'a> {
    net: &'a VelocityNet,
    engine: Engine<'a>,
    dim: usize,
    device: Device,
}

/// Rows per network call when a plan's batch is split across threads. Fixed, not derived from
/// the thread count, so that the same batch gives the same bits however many threads run it.
const ROWS_PER_CALL: usize = 25;

impl<'a> Planner<'a> {
    /// Integrates the plan's rows from `x0` (`[rows, dim]`) with the field `field_of` builds
    /// over some of its rows (a network of rows `rows`, with those rows' part of whatever else
    /// the field needs); `observe` sees every solver state of all rows.
    ///
    /// On a CPU device plans of more than [`ROWS_PER_CALL`] rows integrate as blocks of that
    /// many rows side by side on the thread pool, each a plan of its own, their states put
    /// back in row order: rows are independent, so these are the same network calls and the
    /// same bits as the whole batch, without the fork-joins of splitting every field
    /// evaluation (the network's calls, then the proxy search of all rows). A GPU engine
    /// integrates the whole batch.
    pub fn integrate<'p>(
        &'p self,
        solver: &Solver,
        x0: Vec<f64>,
        field_of: impl Fn(
            PlanRows<'p, 'a>,
            Range<usize>,
        ) -> Result<Box<dyn VelocityField + 'p>, FlowError>
        + Sync
        + Send,
        mut observe: impl FnMut(usize, f64, &[f64]),
    ) -> Result<Vec<f64>, FlowError> {
        let (dim, rows) = (self.dim, x0.len() / self.dim);
        if rows <= ROWS_PER_CALL || !matches!(self.engine, Engine::Host(_)) {
            let field = field_of(PlanRows { planner: self, start: 0 }, 0..rows)?;
            return solver.integrate(field.as_ref(), x0, observe);
        }
        let blocks = map_calls(rows.div_ceil(ROWS_PER_CALL), |b| {
            let block = b * ROWS_PER_CALL..((b + 1) * ROWS_PER_CALL).min(rows);
            let field = field_of(PlanRows { planner: self, start: block.start }, block.clone())?;
            let mut states = Vec::new();
            let x = solver.integrate(
                field.as_ref(),
                x0[block.start * dim..block.end * dim].to_vec(),
                |step, s, x| {
                    states.push((step, s, x.to_vec()));
                },
            )?;
            Ok::<_, FlowError>((x, states))
        });
        let blocks = blocks.into_iter().collect::<Result<Vec<_>, _>>()?;
        for (k, &(step, s, _)) in blocks[0].1.iter().enumerate() {
            observe(
                step,
                s,
                &blocks
                    .iter()
                    .flat_map(|(_, states)| states[k].2.iter().copied())
                    .collect::<Vec<f64>>(),
            );
        }
        Ok(blocks.into_iter().flat_map(|(x, _)| x).collect())
    }

    /// `w_θ` of the plan's rows from `start` on. Burn's engine runs more than
    /// [`ROWS_PER_CALL`] rows as calls of that many side by side on the thread pool: a batch-50
    /// plan's small operations leave Flex's own threads mostly idle, whole calls side by side
    /// do not (the host engine gets blocks of at most that many rows from
    /// [`Planner::integrate`]).
    fn evaluate_from(&self, x: &[f64], t: f64, start: usize) -> Result<Vec<f64>, FlowError> {
        let rows = x.len() / self.dim;
        if rows <= ROWS_PER_CALL {
            return self.evaluate_rows(x, t, start, rows);
        }
        let chunks: Vec<&[f64]> = x.chunks(ROWS_PER_CALL * self.dim).collect();
        let parts = map_calls(chunks.len(), |i| {
            self.evaluate_rows(chunks[i], t, start + i * ROWS_PER_CALL, chunks[i].len() / self.dim)
        });
        Ok(parts.into_iter().collect::<Result<Vec<_>, _>>()?.concat())
    }

    /// `w_θ` for the rows `start..start + rows` of the plan, in one call.
    fn evaluate_rows(
        &self,
        x: &[f64],
        t: f64,
        start: usize,
        rows: usize,
    ) -> Result<Vec<f64>, FlowError> {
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

/// The rows of a plan from `start` on, as a network of their own: the whole plan, or one of
/// the row blocks of [`Planner::integrate`].
#[derive(Clone, Copy)]
pub struct PlanRows<'p, 'a> {
    planner: &'p Planner<'a>,
    start: usize,
}

impl Network for PlanRows<'_, '_> {
    fn evaluate(&self, x: &[f64], t: f64) -> Result<Vec<f64>, FlowError> {
        self.planner.evaluate_from(x, t, self.start)
    }
}

#[cfg(test)]
mod tests {
    use burn::module::{ModuleVisitor, Param};

    use super::*;
    use msfm_nn::{TemporalUnetConfig, init_seeded};

    /// Every parameter's gradient, in the module's visiting order.
    struct Collect<'a> {
        grads: &'a GradientsParams,
        found: Vec<Vec<f32>>,
    }

    impl ModuleVisitor for Collect<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let grad = self.grads.get::<D>(param.id).expect("every parameter has a gradient");
            self.found.push(grad.try_into_vec_as::<f32>().unwrap());
        }
    }

    fn collect(net: &VelocityNet, grads: &GradientsParams) -> Vec<Vec<f32>> {
        let mut visitor = Collect { grads, found: Vec::new() };
        net.visit(&mut visitor);
        visitor.found
    }

    #[test]
    fn the_host_training_step_and_forward_pass_match_burns_and_ignore_the_thread_count() {
        let device = msfm_testkit::device().autodiff();
        let config = TemporalUnetConfig::square();
        let net = VelocityNet::Unet(init_seeded(&device, 6, |d| config.init(d)).unwrap());
        let (rows, n, c) =
            (ROWS_PER_TRAINING_CALL + 5, config.input_channels * config.horizon, config.cond_dim);
        let wave = |count: usize, salt: usize| {
            (0..count).map(|i| ((i * 37 + salt) % 101) as f64 / 50.0 - 1.0).collect::<Vec<f64>>()
        };
        let (xt, conditions, u) = (wave(rows * n, 1), wave(rows * c, 2), wave(rows * n, 3));
        let t: Vec<f64> = (0..rows).map(|i| i as f64 / rows as f64).collect();
        let inputs = RegressionInputs { xt: &xt, t: &t, conditions: &conditions };
        let loss = |w: Tensor<2>| (w - matrix(&u, rows, n, &device)).powi_scalar(2).mean();
        let (host_loss, host) = net.loss_and_gradients(&inputs, &device, loss).unwrap();
        let (burn_loss, burn) = net.burn_loss_and_gradients(&inputs, &device, loss);
        let (host_loss, burn_loss) =
            (host_loss.into_scalar::<f64>(), burn_loss.into_scalar::<f64>());
        assert!(
            (host_loss - burn_loss).abs() <= 1e-5 * burn_loss,
            "loss {host_loss} against Burn's {burn_loss}"
        );
        let (ours, theirs) = (collect(&net, &host), collect(&net, &burn));
        assert_eq!(ours.len(), theirs.len());
        for (a, b) in ours.iter().zip(&theirs) {
            let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-6);
            assert!(
                a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-3 * scale),
                "a gradient differs from Burn's beyond 1e-3 of its largest entry"
            );
        }
        // Validation's forward pass: the host calls' outputs against Burn's.
        let predicted = net.predict(&inputs, &device).try_into_vec_as::<f32>().unwrap();
        let cond = net.encode_condition(matrix(&conditions, rows, c, &device));
        let burn_w = net
            .forward(matrix(&xt, rows, n, &device), matrix(&t, rows, 1, &device), Some(cond))
            .try_into_vec_as::<f32>()
            .unwrap();
        assert_eq!(predicted.len(), burn_w.len());
        let scale = burn_w.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        assert!(
            predicted.iter().zip(&burn_w).all(|(a, b)| (a - b).abs() <= 1e-5 * scale),
            "the host forward pass differs from Burn's"
        );
        // The calls in turn on one thread, in parallel on more: the same bits.
        let (_, alone) = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| net.loss_and_gradients(&inputs, &device, loss).unwrap());
        assert_eq!(collect(&net, &alone), ours);
    }

    #[test]
    fn a_split_batch_plans_what_the_whole_batch_does() {
        let device = msfm_testkit::device();
        let config = TemporalUnetConfig::pusht();
        let net = VelocityNet::Unet(init_seeded(&device, 4, |d| config.init(d)).unwrap());
        let (rows, n, c) =
            (2 * ROWS_PER_CALL + 3, config.input_channels * config.horizon, config.cond_dim);
        let x: Vec<f64> = (0..rows * n).map(|i| ((i * 37 % 101) as f64 / 50.0) - 1.0).collect();
        let cond: Vec<f64> = (0..rows * c).map(|i| ((i * 13 % 29) as f64 / 14.0) - 1.0).collect();
        let whole = to_host(net.forward(
            matrix(&x, rows, n, &device),
            Tensor::<2>::full([rows, 1], 0.3, &device),
            Some(net.encode_condition(matrix(&cond, rows, c, &device))),
        ))
        .unwrap();
        // The host pass (a CPU device's host copy) and Burn's.
        let copy = net.host_copy(&device);
        assert!(copy.is_some(), "a CPU device plans on the host");
        let host =
            net.planner(n, Some(matrix(&cond, rows, c, &device)), &device, copy.as_ref()).unwrap();
        assert!(matches!(host.engine, Engine::Host(_)));
        let burn = net.planner(n, Some(matrix(&cond, rows, c, &device)), &device, None).unwrap();
        for planner in [host, burn] {
            // The calls in turn on one thread, in parallel on more: the same bits.
            let rows = PlanRows { planner: &planner, start: 0 };
            let alone = rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .build()
                .unwrap()
                .install(|| rows.evaluate(&x, 0.3).unwrap());
            let split = rows.evaluate(&x, 0.3).unwrap();
            assert_eq!(alone, split);
            assert_eq!(split.len(), whole.len());
            for (a, b) in split.iter().zip(&whole) {
                assert!((a - b).abs() < 1e-4 * (1.0 + b.abs()), "{a} against {b}");
            }
        }
    }

    #[test]
    fn a_row_plans_the_same_bits_alone_as_in_a_batch() {
        // Square: its narrow levels are where gemm's blocking used to depend on the row count.
        let device = msfm_testkit::device();
        let config = TemporalUnetConfig::square();
        let net = VelocityNet::Unet(init_seeded(&device, 8, |d| config.init(d)).unwrap());
        let (rows, n, c) = (7, config.input_channels * config.horizon, config.cond_dim);
        let x: Vec<f64> = (0..rows * n).map(|i| ((i * 41 % 103) as f64 / 51.0) - 1.0).collect();
        let cond: Vec<f64> = (0..rows * c).map(|i| ((i * 17 % 31) as f64 / 15.0) - 1.0).collect();
        let copy = net.host_copy(&device);
        let evaluate = |x: &[f64], cond: &[f64]| {
            let rows = cond.len() / c;
            let planner = net
                .planner(n, Some(matrix(cond, rows, c, &device)), &device, copy.as_ref())
                .unwrap();
            PlanRows { planner: &planner, start: 0 }.evaluate(x, 0.45).unwrap()
        };
        let batch = evaluate(&x, &cond);
        for row in 0..rows {
            let alone = evaluate(&x[row * n..][..n], &cond[row * c..][..c]);
            assert_eq!(alone, batch[row * n..][..n], "row {row}");
        }
    }
}
